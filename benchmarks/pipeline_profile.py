"""Issue 6 profile: where the time of the instance pipeline goes (inference and a training step).

The network is the demo's (presets.instance_cpu(): Plain12, 256 points, 32^3 grid of 1 cm, MLP head,
two stages, steering of levels 0 and 1; ``--full``: the GPU preset's 1024 points on 64^3) with
capacities measured on the synthetic LineMOD-style clouds (plain12_table.py's data). Every
component is its own jitted function at the real shapes, fed with the real intermediate values
of one eval forward (collected block by block), and timed as the median of ``--repeats`` calls
after a compiling warm-up:

  voxelise | rulebooks (submanifold per level + pooling) | kernels (basis x weights, all layers) |
  convolutions (all blocks) | norm + gate | pooling | Tensor-to-Point | head 1 |
  Feature-Steering (rotate, re-voxelise, its rulebooks, convs, interpolation) | head 2

and, as wholes: the eval forward, the train-mode forward + loss, value_and_grad, and the full
train step (Trainer.step: + Adam). Sum of the parts vs the whole forward shows what fusion
across components saves; grad - forward is the backward pass.

``--trace`` adds where the time of the compiled training step goes: a few ``Trainer.step`` calls
under ``jax.profiler``, each executed XLA op's self time (nested ops subtracted) attributed by
its HLO metadata to forward / backward (``transpose(...)`` in the op name), the network part
(backbone, encoder rest = voxelise + Tensor-to-Point, steering, heads, loss + optimiser) and the
op's kind (conv, kernel, rulebook, norm, gate, dropout, pool, other); also the host time of
building the next batch. ``--trace-eval`` does the same for the compiled eval forward
(inference: ``train=False``, ``--n-iter`` steering passes, default the config's), once with the
kernels rebuilt from the basis at every call and once with them precomputed
(``nn.precompute_kernels``), median forward times of both measured interleaved, poses compared.
``--skip-parts`` / ``--skip-wholes`` leave out the other sections.

    python3 benchmarks/pipeline_profile.py            # CPU preset, ~5 min
    python3 benchmarks/pipeline_profile.py --full     # GPU preset
    python3 benchmarks/pipeline_profile.py --trace --skip-parts --data DEMO_DATA  # the step only
    python3 benchmarks/pipeline_profile.py --trace-eval --skip-parts --skip-wholes  # inference only

Writes ``benchmarks/results/pipeline_profile{,_full}.json`` and ``.png``.
"""

from __future__ import annotations

import argparse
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
from plain12_table import MODES, RESULTS, ensure_data, log, machine_info  # noqa: E402


def timeit(fn, *args, repeats: int = 5) -> dict:
    """Median seconds of ``fn(*args)`` (a jitted function) after a compiling warm-up."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return {"median_s": float(np.median(ts)), "first_s": first, "times": ts}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--full", action="store_true", help="the GPU preset's sizes")
    ap.add_argument("--batch", type=int, help="batch (default: the preset's training batch)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--dataflow", default=None, help="override the config's dataflow")
    ap.add_argument("--work", default="/tmp/ssconv_plain12")
    ap.add_argument("--data", default=None, help="a BOP dataset root (default: plain12_table.py's)")
    ap.add_argument("--trace", action="store_true", help="break the training step down (jax.profiler)")
    ap.add_argument("--trace-steps", type=int, default=4)
    ap.add_argument("--trace-eval", action="store_true",
                    help="break the eval forward (inference) down (jax.profiler)")
    ap.add_argument("--n-iter", type=int, default=None,
                    help="steering passes of the traced eval forward (default: the config's)")
    ap.add_argument("--skip-parts", action="store_true", help="skip the separately jitted components")
    ap.add_argument("--skip-wholes", action="store_true", help="skip the whole forward / step timings")
    ap.add_argument("--tag", default="")
    args = ap.parse_args()

    from ssconv_jax.data.batching import collate, make_example
    from ssconv_jax.models.instance import InstancePoseNet
    from ssconv_jax.pipelines.instance_run import load_split
    from ssconv_jax.pipelines.instance_task import MODEL_KEYS, instance_task
    from ssconv_jax.pipelines.presets import instance_cpu, instance_gpu
    from ssconv_jax.pipelines.scaffold import add_model_inputs, fill_capacities

    mode_name = "full" if args.full else "quick"
    preset = (instance_gpu if args.full else instance_cpu)().run
    batch_size = args.batch or preset.train.batch_size
    data = args.data or ensure_data(os.path.join(args.work, f"data_{mode_name}"), MODES[mode_name]["synth"])
    objects = MODES[mode_name]["synth"]["objects"]
    samples = load_split(data, "train", objects, progress=False)
    enc = dataclasses.replace(preset.model.encoder, **MODES[mode_name]["model"],
                              **({"dataflow": args.dataflow} if args.dataflow else {}))
    cfg = fill_capacities(dataclasses.replace(preset.model, object_ids=objects, encoder=enc), samples)
    enc = cfg.encoder
    rng = np.random.default_rng(0)
    b = add_model_inputs(collate([make_example(samples[i], rng, enc.n_points, 256)
                                  for i in range(batch_size)]), objects)
    inputs = [jnp.asarray(b[k]) for k in MODEL_KEYS]
    net = InstancePoseNet(cfg)
    variables = jax.jit(lambda k: net.init({"params": k, "dropout": k}, *inputs, train=False))(
        jax.random.PRNGKey(0))
    params = variables["params"]
    res = {"benchmark": "pipeline_profile", "mode": mode_name,
           "date": datetime.datetime.now().isoformat(timespec="seconds"),
           "machine": machine_info(),
           "config": {**cfg.to_dict(), "batch": batch_size}, "inference": {}, "whole": {}}
    log(f"pipeline_profile ({mode_name}) on {res['machine']['device']}, batch {batch_size}, "
        f"load {os.getloadavg()[0]:.1f}; capacities {enc.input_capacity} / {enc.level_capacities}")
    R = args.repeats
    parts = res["inference"]

    def record(name, fn, *a):
        t = timeit(fn, *a, repeats=R)
        if name in parts:
            parts[name]["median_s"] += t["median_s"]
            parts[name]["first_s"] += t["first_s"]
        else:
            parts[name] = {"median_s": t["median_s"], "first_s": t["first_s"]}
        return fn(*a)

    if not args.skip_parts:
        profile_parts(record, enc, cfg, net, variables, params, inputs, objects)
    # ---- wholes
    task = instance_task(net, vote_weight=1.0)
    bj = {k: jnp.asarray(v) for k, v in b.items() if not isinstance(v, np.ndarray) or v.dtype != object}
    if not args.skip_wholes:
        profile_wholes(res["whole"], net, task, variables, params, inputs, bj, batch_size, R)
    if args.trace:
        res["trace"] = trace_step(preset, cfg, samples, batch_size, args.trace_steps)
        log(trace_table(res["trace"]))
    if args.trace_eval:
        res["trace_eval"] = trace_eval(net, variables, inputs, args.n_iter, args.trace_steps,
                                       args.repeats)
        for name, tr in res["trace_eval"]["variants"].items():
            log(f"eval forward, kernels {name}:\n" + trace_table(tr, "eval forward"))
        log(f"eval forward median {1000 * res['trace_eval']['rebuilt_median_s']:.1f} ms (kernels "
            f"rebuilt) vs {1000 * res['trace_eval']['precomputed_median_s']:.1f} ms (precomputed), "
            f"max |dR| {res['trace_eval']['max_abs_dR']:.2g}, max |dt| "
            f"{res['trace_eval']['max_abs_dt_m']:.2g} m")
    res["machine"]["loadavg_end"] = list(os.getloadavg())
    total = sum(p["median_s"] for p in parts.values())
    res["sum_of_parts_s"] = total
    tag = ("" if mode_name == "quick" else "_full") + args.tag
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, f"pipeline_profile{tag}.json"), "w") as fh:
        json.dump(res, fh, indent=1, default=float)
    if parts and res["whole"]:
        plot(res, os.path.join(RESULTS, f"pipeline_profile{tag}.png"))
        log(table(res))


def profile_parts(record, enc, cfg, net, variables, params, inputs, objects) -> None:
    """Every inference component jitted alone on the real intermediate values of one forward."""
    from ssconv_jax.core.basis import steerable_kernel
    from ssconv_jax.core.conv import apply_rulebook
    from ssconv_jax.core.gate import gate, gate_irreps
    from ssconv_jax.core.norm import field_statistics, normalize_fields
    from ssconv_jax.core.point_voxel import point_features, tensor_to_point, voxelize
    from ssconv_jax.core.pool import _pool_features
    from ssconv_jax.core.rulebook import conv_rulebook, pool_rulebook
    from ssconv_jax.models.heads import HEADS
    from ssconv_jax.models.steering import FeatureSteering

    points, rgb, valid, obj_index = inputs
    # ---- voxelise
    vox = jax.jit(lambda p, c, m: jax.vmap(lambda p, f, v: voxelize(
        p, f, v, enc.voxel_size, (enc.grid,) * 3, capacity=enc.input_capacity))(p, point_features(c, m), m))
    vg = record("voxelise", vox, points, rgb, valid)
    # ---- backbone, component by component, on the real intermediate values
    spec = enc.spec
    bparams = params["encoder"]["backbone"]["net"]
    lv_caps = enc.level_caps()
    x, levels, n = vg.st, [], len(spec.stages)
    rb_fn = jax.jit(lambda st: conv_rulebook(st, 3, "submanifold"))
    for s, stage in enumerate(spec.stage_irreps()):
        rb = record("rulebooks", rb_fn, x)
        for bi, irr in enumerate(stage):
            p = bparams[f"stage{s}_block{bi}"]
            irr_in, irr_c = x.irreps, gate_irreps(irr)
            kfn = jax.jit(lambda w, a=irr_in, c=irr_c: steerable_kernel(w, a, c, 3))
            kern = record("kernels", kfn, p["conv"]["weights"])
            cfn = jax.jit(lambda f, rb, k: apply_rulebook(f, rb, k, enc.dataflow))
            y = record("convolutions", cfn, x.features, rb, kern)

            def norm_gate(y, mask, scale, bias, c=irr_c, o=irr):
                mean, msq = field_statistics(y, mask, c)
                return gate(normalize_fields(y, mask, c, mean, msq, scale, bias), o)
            f = record("norm + gate", jax.jit(norm_gate), y, x.mask, p["norm"]["scale"], p["norm"]["bias"])
            x = x.with_features(f, irr)
        if s < n - 1 or spec.pool_last:
            prb = record("rulebooks", jax.jit(lambda st, c=lv_caps[s]: pool_rulebook(st, out_capacity=c)), x)
            pf = record("pooling", jax.jit(lambda f, rb: _pool_features(f, rb, "window")), x.features, prb)
            x = prb.output_tensor(pf, x.irreps)
        levels.append(x)
    # ---- Tensor-to-Point, heads, steering (modules applied with the network's parameters)
    t2p = jax.jit(lambda lv, p, o, m: [jax.vmap(lambda st, p, o, v, vs=vs: tensor_to_point(
        [st], p, o, [vs], v, method=enc.interpolation))(st, p, o, m)
        for st, vs in zip(lv, enc.level_voxel_sizes, strict=True)])
    level_feats = record("tensor-to-point", t2p, levels, points, vg.origin, valid)
    irreps = [str(lv.irreps) for lv in levels]
    head = HEADS[cfg.head.kind]("+".join(irreps), n_objects=len(objects), **cfg.head.module_kwargs())
    center = jnp.sum(points * valid[..., None], 1) / jnp.sum(valid, 1)[:, None]
    rel = (points - center[:, None]) / enc.scale
    hfn = jax.jit(lambda hp, f, r, o, m: head.apply({"params": hp}, f, r, o, m))
    record("head 1", hfn, params["head1"], jnp.concatenate(level_feats, -1), rel, obj_index, valid)
    if cfg.two_stage:
        st_caps, dl_caps = cfg.steering.caps(enc, enc.level_shapes)
        steering = FeatureSteering(
            irreps, voxel_sizes=cfg.steer_voxel_sizes, grid_shapes=enc.level_shapes, capacities=st_caps,
            dilate_capacities=dl_caps, refine=cfg.steering.refine_mask(n), dropout=enc.dropout,
            dataflow=enc.dataflow, momentum=enc.bn_momentum, interpolation=enc.interpolation)
        out = jax.jit(lambda v, *a: net.apply(v, *a, train=False))(variables, *inputs)
        sv = {"params": params["steering"], "batch_stats": variables["batch_stats"]["steering"]}
        sfn = jax.jit(lambda v, lf, p, m, R_, t_: steering.apply(v, lf, p, m, R_, t_, train=False))
        q, f2, _, _ = record("feature steering", sfn, sv, level_feats, points, valid, out["R1"], out["t1"])
        cq = jnp.sum(q * valid[..., None], 1) / jnp.sum(valid, 1)[:, None]
        record("head 2", hfn, params["head2"], f2, (q - cq[:, None]) / enc.scale, obj_index, valid)


def profile_wholes(whole, net, task, variables, params, inputs, bj, batch_size, R) -> None:
    """The eval forward, train-mode forward + loss, value_and_grad and Trainer.step, timed whole."""
    from ssconv_jax.training.config import TrainConfig
    from ssconv_jax.training.loop import Trainer

    fwd = jax.jit(lambda v, *a: net.apply(v, *a, train=False)["R"])
    whole["eval forward"] = timeit(fwd, variables, *inputs, repeats=R)
    key = jax.random.PRNGKey(1)
    lfn = jax.jit(lambda p, bs, batch: task.loss(p, bs, batch, key, True)[0])
    whole["train forward + loss"] = timeit(lfn, params, variables["batch_stats"], bj, repeats=R)
    gfn = jax.jit(lambda p, bs, batch: jax.value_and_grad(
        lambda p_: task.loss(p_, bs, batch, key, True), has_aux=True)(p)[1])
    whole["value_and_grad"] = timeit(gfn, params, variables["batch_stats"], bj, repeats=R)
    trainer = Trainer(task, TrainConfig(steps=1000, batch_size=batch_size, out_dir=None, progress=False))
    state = trainer.init_state(bj)
    ts = []
    for _ in range(R + 1):
        t0 = time.perf_counter()
        state, m = trainer.step(state, bj)
        jax.block_until_ready(m["loss"])
        ts.append(time.perf_counter() - t0)
    whole["train step"] = {"median_s": float(np.median(ts[1:])), "first_s": ts[0], "times": ts[1:],
                           "compile_count": trainer.compile_count}


def _self_times(profile_dir: str) -> dict:
    """Self time (ns) of every XLA op name in the newest trace under ``profile_dir``: the ops
    of one thread line nest in time (a while loop holds its body's ops), children subtracted."""
    import collections
    import glob

    from jax.profiler import ProfileData

    path = max(glob.glob(os.path.join(profile_dir, "**", "*.xplane.pb"), recursive=True),
               key=os.path.getmtime)
    selfs = collections.Counter()
    for plane in ProfileData.from_file(path).planes:
        for line in plane.lines:
            if "XLAEigen" not in line.name and "Stream" not in line.name:
                continue  # XLA's compute threads (CPU) / streams (GPU)
            stack = []  # [end, name, self]
            for st, du, nm in sorted(((e.start_ns, e.duration_ns, e.name) for e in line.events),
                                     key=lambda e: (e[0], -e[1])):
                while stack and stack[-1][0] <= st:
                    _, n, v = stack.pop()
                    selfs[n] += v
                if stack:
                    stack[-1][2] -= du
                stack.append([st + du, nm, du])
            for _, n, v in stack:
                selfs[n] += v
    return selfs


#: op kinds, by the first of these fragments found in an op's name stack
_KINDS = (("apply_rulebook", "conv"), ("_kernel", "kernel"), ("_build", "rulebook"),
          ("rulebook", "rulebook"), ("/norm", "norm"), ("gate", "gate"), ("dropout", "dropout"),
          ("pool", "pool"))


def _category(op_name: str) -> tuple[str, str, str]:
    """(fwd / bwd, network part, op kind) of an HLO op's metadata name."""
    direction = "bwd" if "transpose(" in op_name else "fwd"
    if "/backbone/" in op_name:
        part = "backbone"
    elif "/encoder/" in op_name:
        part = "encoder rest (voxelise, Tensor-to-Point)"
    elif "/steering/" in op_name:
        part = "steering"
    elif "/head1/" in op_name or "/head2/" in op_name:
        part = "heads"
    else:
        part = "loss, optimiser, other"
    kind = next((k for frag, k in _KINDS if frag in op_name), "other")
    return direction, part, kind


def trace_step(preset, cfg, samples, batch_size: int, steps: int) -> dict:
    """Where a compiled ``Trainer.step`` of the demo's task spends its time (see the docstring)."""
    from ssconv_jax.models.instance import InstancePoseNet
    from ssconv_jax.pipelines.instance_task import InstanceBatches, instance_task
    from ssconv_jax.training.loop import Trainer
    from ssconv_jax.training.parallel import replicate, shard_batch

    net = InstancePoseNet(cfg)
    task = instance_task(net, preset.augment_rot_deg, preset.augment_trans_m, preset.augment_so3,
                         preset.vote_weight, noise=preset.sensor_noise)
    batches = InstanceBatches(samples, cfg.object_ids, batch_size, cfg.encoder.n_points,
                              preset.n_model_points, seed=preset.train.seed)
    trainer = Trainer(task, dataclasses.replace(preset.train, batch_size=batch_size, out_dir=None,
                                                progress=False))
    state = trainer.init_state(batches(0))
    names = _op_names(trainer._step.lower(replicate(state, trainer.mesh),
                                          shard_batch(batches(0), trainer.mesh)).compile().as_text())
    host, step_s = [], []
    for s in range(2):  # warm-up (compiles)
        state, m = trainer.step(state, batches(s))
        jax.block_until_ready(m["loss"])
    for s in range(2, 2 + steps):  # untraced: host batch time, step time
        t0 = time.perf_counter()
        batch = batches(s)
        host.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        state, m = trainer.step(state, batch)
        jax.block_until_ready(m["loss"])
        step_s.append(time.perf_counter() - t0)
    state_box = [state]

    def one_step(s):
        state_box[0], m = trainer.step(state_box[0], batches(s))
        jax.block_until_ready(m["loss"])

    cats = _traced_op_seconds(one_step, range(2 + steps, 2 + 2 * steps), names)
    return {"steps": steps, "step_median_s": float(np.median(step_s)),
            "host_batch_median_s": float(np.median(host)),
            "op_seconds_per_step": cats,
            "note": "op seconds are summed over XLA's threads (can exceed the step's wall time)"}


def _op_names(hlo_text: str) -> dict:
    """HLO instruction name -> its metadata op_name (the jax name stack), of compiled HLO text."""
    import re

    names = {}
    for line in hlo_text.splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = .*?op_name=\"([^\"]*)\"", line)
        if m:
            names[m.group(1)] = m.group(2)
    return names


def _traced_op_seconds(run_once, calls, names: dict) -> dict:
    """Seconds per call of each (direction | part | kind) category: ``run_once(i)`` for every i
    of ``calls`` under ``jax.profiler``, the executed ops' self times attributed by ``names``
    (:func:`_op_names` of the compiled computation), sorted by time."""
    import tempfile

    calls = list(calls)
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d)
        for i in calls:
            run_once(i)
        jax.profiler.stop_trace()
        selfs = _self_times(d)
    cats: dict = {}
    for name, ns in selfs.items():
        if name in names:
            key = " | ".join(_category(names[name]))
        elif name.startswith("ThunkExecutor") or "Await" in name:
            key = "executor overhead"
        else:
            key = "unattributed ops"
        cats[key] = cats.get(key, 0.0) + ns / 1e9 / len(calls)
    return dict(sorted(cats.items(), key=lambda kv: -kv[1]))


def trace_eval(net, variables, inputs, n_iter, steps: int, repeats: int) -> dict:
    """Where the compiled eval forward (inference, ``n_iter`` steering passes) spends its time,
    with the SSConv kernels rebuilt from the basis at every call ("rebuilt", what a plain
    ``net.apply`` does) and precomputed once (``nn.precompute_kernels``); both forwards timed
    interleaved (``repeats`` each, median) and their poses compared."""
    from ssconv_jax.nn.conv import precompute_kernels

    kw = dict(train=False, n_iter=n_iter)
    fwd = jax.jit(lambda v, *a: net.apply(v, *a, **kw))
    t0 = time.perf_counter()
    pre = jax.block_until_ready(precompute_kernels(net, variables, *inputs, **kw))
    precompute_s = time.perf_counter() - t0
    out, res = {}, {"n_iter": n_iter, "steps": steps, "precompute_s": precompute_s, "variants": {}}
    times = {"rebuilt": [], "precomputed": []}
    for name, v in (("rebuilt", variables), ("precomputed", pre)):
        names = _op_names(fwd.lower(v, *inputs).compile().as_text())
        out[name] = jax.block_until_ready(fwd(v, *inputs))  # compiles
        cats = _traced_op_seconds(lambda _, v=v: jax.block_until_ready(fwd(v, *inputs)),
                                  range(steps), names)
        res["variants"][name] = {"op_seconds_per_step": cats}
    for r in range(repeats):
        order = [("rebuilt", variables), ("precomputed", pre)]
        for name, v in (order if r % 2 == 0 else order[::-1]):
            t0 = time.perf_counter()
            jax.block_until_ready(fwd(v, *inputs))
            times[name].append(time.perf_counter() - t0)
    for name in times:
        res["variants"][name]["step_median_s"] = float(np.median(times[name]))
        res[f"{name}_median_s"] = float(np.median(times[name]))
    res["max_abs_dR"] = float(jnp.max(jnp.abs(out["rebuilt"]["R"] - out["precomputed"]["R"])))
    res["max_abs_dt_m"] = float(jnp.max(jnp.abs(out["rebuilt"]["t"] - out["precomputed"]["t"])))
    return res


def trace_table(tr: dict, what: str = "train step") -> str:
    total = sum(tr["op_seconds_per_step"].values())
    host = (f", host batch {1000 * tr['host_batch_median_s']:.1f} ms"
            if "host_batch_median_s" in tr else "")
    lines = [f"{what} {1000 * tr['step_median_s']:.1f} ms (median){host}; op time summed over "
             f"threads {1000 * total:.1f} ms/call", "", "| direction / part / kind | ms per call | share |",
             "|---|---|---|"]
    for k, v in tr["op_seconds_per_step"].items():
        if v >= 0.002 * total:
            lines.append(f"| {k} | {1000 * v:.1f} | {100 * v / total:.1f} % |")
    return "\n".join(lines)


def table(res: dict) -> str:
    parts, whole = res["inference"], res["whole"]
    total = res["sum_of_parts_s"]
    lines = ["| inference component (separately jitted) | ms | share of the parts |", "|---|---|---|"]
    for k, v in sorted(parts.items(), key=lambda kv: -kv[1]["median_s"]):
        lines.append(f"| {k} | {1000 * v['median_s']:.1f} | {100 * v['median_s'] / total:.0f} % |")
    lines.append(f"| **sum of the parts** | {1000 * total:.1f} | |")
    lines += ["", "| whole | ms | |", "|---|---|---|"]
    fw = whole["eval forward"]["median_s"]
    for k, v in whole.items():
        lines.append(f"| {k} | {1000 * v['median_s']:.1f} | {v['median_s'] / fw:.2f}x the eval forward |")
    g, f = whole["value_and_grad"]["median_s"], whole["train forward + loss"]["median_s"]
    lines.append(f"| backward (value_and_grad - forward) | {1000 * (g - f):.1f} | |")
    lines.append(f"| optimiser + step overhead (step - value_and_grad) | "
                 f"{1000 * (whole['train step']['median_s'] - g):.1f} | |")
    return "\n".join(lines)


def plot(res: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parts = sorted(res["inference"].items(), key=lambda kv: kv[1]["median_s"])
    whole = res["whole"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [3, 2]})
    a.barh([k for k, _ in parts], [1000 * v["median_s"] for _, v in parts], color="tab:blue")
    a.set_xlabel("ms (separately jitted, median)")
    a.set_title("inference components", fontsize=9)
    b.bar(range(len(whole)), [1000 * v["median_s"] for v in whole.values()], color="tab:orange")
    b.set_xticks(range(len(whole)), list(whole), rotation=20, fontsize=7, ha="right")
    b.set_ylabel("ms")
    b.set_title("wholes", fontsize=9)
    m = res["machine"]
    fig.suptitle(f"pipeline profile ({res['mode']}, batch {res['config']['batch']}, {m['device']}, load "
                 f"{m['loadavg_start'][0]:.1f}-{m['loadavg_end'][0]:.1f})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
