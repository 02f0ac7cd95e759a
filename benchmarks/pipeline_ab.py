"""Issue 16 A/B: the instance demo's training step and eval forward, old path vs new path, in one process.

The network, data and batches are the demo's (``presets.instance_cpu()``: Plain12, 256 points,
32^3 grid of 1 cm, MLP head, two stages steering levels 0 and 1, batch 16, dataflow "auto";
its augmentation, sensor noise and vote loss), capacities measured on the training clouds as
the demo does. "old" traces the same network with the previous implementations selected
(:data:`OLD_PATH`: each a documented switch of the op it changes), "new" with today's defaults.

Both variants get one Trainer each, the same initial state and the same batches
(``InstanceBatches(step)``). After a compiling warm-up, the train steps (``Trainer.step``:
forward, backward, Adam, host transfer of the batch) and the eval forwards are timed
interleaved (train ABBA..., eval ABAB...), ``--repeats`` times each, so that a changing machine
load hits both alike; the load average is recorded at start and end. Every timed train step of
both variants starts from a copy of the same state (the old variant's trajectory) with the
same batch and rng, so the outputs compare exactly: loss and metrics of every step, the
parameters after it (Adam's first moments normalise tiny gradients, so parameters whose
gradient is ~0 can differ by ~lr), and the eval forward's poses on the same variables (the new
eval forward reads its kernels from ``nn.precompute_kernels``, computed once, as a predictor
would; the old one rebuilds them from the basis at every call).

    python3 benchmarks/pipeline_ab.py --data /path/to/demo/data   # the demo's BOP dataset
    python3 benchmarks/pipeline_ab.py                             # plain12_table.py's data

Writes ``benchmarks/results/pipeline_ab.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
if __name__ == "__main__":  # before jax starts: benchmarks/README.md, "Huge pages"
    from ssconv_jax.common.host_memory import restart_with_hugepages

    restart_with_hugepages()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402


@contextlib.contextmanager
def old_path():
    """Trace inside this block to get the implementations before issue 16's pipeline work."""
    from ssconv_jax.core.pair_conv import chunking
    from ssconv_jax.core.point_voxel import interpolation_path
    from ssconv_jax.models.steering import steer_rotation

    with chunking("fixed"), interpolation_path(combine="gather", lookup="sorted"), \
            steer_rotation("einsum"):
        yield


#: What ``old_path`` selects (for the JSON). The eval forward of "new" also reads its kernels
#: from ``nn.precompute_kernels`` (computed once, as a predictor does); "old" rebuilds them.
OLD_PATH = {"core.pair_conv.chunking": "fixed: CHUNK_ROWS (4096) pairs per chunk for every list",
            "core.point_voxel.interpolation_path": "combine='gather', lookup='sorted'",
            "models.steering.steer_rotation": "einsum (rotate_features) in eval mode too",
            "eval kernels": "rebuilt from the basis at every call (new: nn.precompute_kernels)"}


def _maxdiff(a, b) -> float:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return max((float(jnp.max(jnp.abs(jnp.asarray(x, jnp.float32) - jnp.asarray(y, jnp.float32))))
                for x, y in zip(la, lb, strict=True) if np.size(x)), default=0.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=None, help="a BOP dataset root (default: plain12_table.py's)")
    ap.add_argument("--repeats", type=int, default=10, help="timed train steps / forwards per variant")
    ap.add_argument("--work", default="/tmp/ssconv_plain12")
    ap.add_argument("--tag", default="")
    args = ap.parse_args()

    from ssconv_jax.models.instance import InstancePoseNet
    from ssconv_jax.pipelines.instance_run import load_split
    from ssconv_jax.pipelines.instance_task import MODEL_KEYS, InstanceBatches, instance_task
    from ssconv_jax.pipelines.presets import instance_cpu
    from ssconv_jax.pipelines.scaffold import fill_capacities
    from ssconv_jax.training.loop import Trainer

    run = instance_cpu().run
    objects = run.objects
    from plain12_table import MODES, ensure_data, machine_info, recorded_path

    if args.data is None:
        args.data = ensure_data(os.path.join(args.work, "data_quick"), MODES["quick"]["synth"])
    samples = load_split(args.data, run.train_split, objects, run.mask, progress=False)
    model = fill_capacities(dataclasses.replace(run.model, object_ids=objects), samples,
                            margin=run.capacity_margin)
    batches = InstanceBatches(samples, objects, run.train.batch_size, model.encoder.n_points,
                              run.n_model_points, seed=run.train.seed)
    net = InstancePoseNet(model)
    task = instance_task(net, run.augment_rot_deg, run.augment_trans_m, run.augment_so3,
                         run.vote_weight, noise=run.sensor_noise)
    R = args.repeats
    res = {"benchmark": "pipeline_ab", "date": datetime.datetime.now().isoformat(timespec="seconds"),
           "machine": machine_info(),
           "data": recorded_path(args.data, args.work), "batch": run.train.batch_size, "repeats": R,
           "old_path": OLD_PATH,
           "config": model.to_dict()}
    print(f"pipeline_ab: batch {run.train.batch_size}, {R} repeats, load {os.getloadavg()[0]:.1f}",
          flush=True)

    variants = {"old": old_path, "new": contextlib.nullcontext}
    b0 = batches(0)
    trainers, states, evals = {}, {}, {}
    eval_inputs = [jnp.asarray(b0[k]) for k in MODEL_KEYS]
    first = {}
    for name, ctx in variants.items():
        trainers[name] = Trainer(task, dataclasses.replace(run.train, out_dir=None, progress=False))
        states[name] = trainers[name].init_state(b0)
        fwd = jax.jit(lambda v, *a: net.apply(v, *a, train=False))
        with ctx():  # the policies are read while tracing: compile inside the block
            t0 = time.perf_counter()
            states[name], m = trainers[name].step(states[name], b0)
            jax.block_until_ready(m["loss"])
            t1 = time.perf_counter()
            v = {"params": states[name].params, "batch_stats": states[name].batch_stats}
            jax.block_until_ready(fwd(v, *eval_inputs))
            t2 = time.perf_counter()
        evals[name] = fwd
        first[name] = {"train_compile_s": t1 - t0, "eval_compile_s": t2 - t1, "metrics0": m}
        print(f"  {name}: first step {t1 - t0:.1f} s, first forward {t2 - t1:.1f} s", flush=True)
    diffs = {"step0_metrics": _maxdiff(first["old"]["metrics0"], first["new"]["metrics0"])}
    times = {n: {"train_s": [], "eval_s": []} for n in variants}
    metric_diff, loss_rel, param_diff = {}, 0.0, 0.0
    ref = states["old"]  # both variants step from copies of the same state every time
    for r in range(R):
        batch = batches(1 + r)
        ms, outs = {}, {}
        order = list(variants) if r % 2 == 0 else list(variants)[::-1]  # ABBA: fair to both
        for name in order:
            start = jax.tree.map(jnp.copy, ref)
            t0 = time.perf_counter()
            outs[name], m = trainers[name].step(start, batch)
            jax.block_until_ready(m["loss"])
            times[name]["train_s"].append(time.perf_counter() - t0)
            ms[name] = jax.device_get(m)
        for k in ms["old"]:
            metric_diff[k] = max(metric_diff.get(k, 0.0), _maxdiff(ms["old"][k], ms["new"][k]))
        loss_rel = max(loss_rel, abs(float(ms["old"]["loss"]) - float(ms["new"]["loss"]))
                       / abs(float(ms["old"]["loss"])))
        param_diff = max(param_diff, _maxdiff(outs["old"].params, outs["new"].params))
        ref = outs["old"]
    states["old"] = ref
    # eval: both variants on the same (old) variables, so the forwards must agree; "new" with
    # the kernels precomputed once (what a predictor does), "old" rebuilding them every call
    from ssconv_jax.nn.conv import precompute_kernels

    v = {"params": states["old"].params, "batch_stats": states["old"].batch_stats}
    t0 = time.perf_counter()
    ev_vars = {"old": v, "new": jax.block_until_ready(
        precompute_kernels(net, v, *eval_inputs, train=False))}
    res["precompute_kernels_s"] = time.perf_counter() - t0
    with variants["new"]():
        jax.block_until_ready(evals["new"](ev_vars["new"], *eval_inputs))  # compiles
    outs = {}
    for r in range(R):
        for name in (list(variants) if r % 2 == 0 else list(variants)[::-1]):
            t0 = time.perf_counter()
            outs[name] = jax.block_until_ready(evals[name](ev_vars[name], *eval_inputs))
            times[name]["eval_s"].append(time.perf_counter() - t0)
    diffs["train_metrics_max_abs"] = metric_diff
    diffs["train_loss_max_rel"] = loss_rel
    diffs["eval_R_max_abs"] = _maxdiff(outs["old"]["R"], outs["new"]["R"])
    diffs["eval_t_max_abs_m"] = _maxdiff(outs["old"]["t"], outs["new"]["t"])
    diffs["params_after_one_step_max_abs"] = param_diff
    res["machine"]["loadavg_end"] = list(os.getloadavg())
    B = run.train.batch_size
    summary = {}
    for name in variants:
        tr, ev = np.median(times[name]["train_s"]), np.median(times[name]["eval_s"])
        summary[name] = {"train_step_median_s": float(tr), "train_samples_per_s": B / float(tr),
                         "eval_forward_median_s": float(ev), "eval_samples_per_s": B / float(ev),
                         "train_step_min_s": float(np.min(times[name]["train_s"])),
                         "eval_forward_min_s": float(np.min(times[name]["eval_s"])),
                         "train_compile_s": first[name]["train_compile_s"],
                         "eval_compile_s": first[name]["eval_compile_s"]}
    old, new = summary["old"], summary["new"]
    summary["speedup_train"] = old["train_step_median_s"] / new["train_step_median_s"]
    summary["speedup_eval"] = old["eval_forward_median_s"] / new["eval_forward_median_s"]
    res.update(summary=summary, differences=diffs, times=times)
    os.makedirs(os.path.join(os.path.dirname(os.path.abspath(__file__)), "results"), exist_ok=True)
    out = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", f"pipeline_ab{args.tag}.json")
    with open(out, "w") as fh:
        json.dump(res, fh, indent=1, default=float)
    for name in variants:
        s = summary[name]
        print(f"  {name}: train {s['train_step_median_s']:.3f} s/step ({s['train_samples_per_s']:.1f} "
              f"samples/s), eval {s['eval_forward_median_s']:.3f} s "
              f"({s['eval_samples_per_s']:.1f} samples/s)")
    print(f"  speedup train {summary['speedup_train']:.2f}x, eval {summary['speedup_eval']:.2f}x; "
          f"differences {diffs}; load {res['machine']['loadavg_start'][0]:.1f} -> "
          f"{res['machine']['loadavg_end'][0]:.1f}; {out}")


if __name__ == "__main__":
    main()
