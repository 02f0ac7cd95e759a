"""Issue 6 benchmark: the paper's Table 1 with our code. Plain12 in four convolution variants
(models/variants.py: Dense-Conv, SP-Conv, ST-Conv, SS-Conv), trained with the same budget on
the same synthetic LineMOD-style data (single-stage network, MLP head), side by side in one
process. Reported per variant:

* ADD(S): mean over objects of the ADD(-S) < 0.1 d accuracy on the held-out test split (%);
* FPS: forward (eval mode, whole network incl. voxelisation and head) at batch 32, the median
  of ``--repeats`` calls after a compiling warm-up; the variants are timed round-robin;
* #Param: all parameters, and those of the backbone alone;
* memory of the batch-32 forward: on CPU XLA's ``compiled.memory_analysis()`` (temp + argument
  + output bytes: what the compiled forward allocates, not a measured peak); on GPU also the
  device's ``peak_bytes_in_use`` after the variant's forward (cumulative over the process: the
  variants run sparse first, so the sparse numbers are their own peaks);
* training: seconds, median step time, and the train step's compile count.

    python3 benchmarks/plain12_table.py --quick   # this 2-core CPU: 32^3 grid of 1 cm, 36 min at load 3.5-7
    python3 benchmarks/plain12_table.py --full    # a GPU: the paper's 64^3 grid of 5 mm, 1024 points

Writes ``benchmarks/results/plain12_table{,_full}.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shutil
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
if __name__ == "__main__":  # before jax starts: benchmarks/README.md, "Huge pages"
    from ssconv_jax.common.host_memory import restart_with_hugepages

    restart_with_hugepages()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from ssconv_jax.common.host_memory import host_memory_policy  # noqa: E402

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")
NAMES = {"dense": "Dense-Conv", "sp": "SP-Conv", "st": "ST-Conv", "ss": "SS-Conv"}
ORDER = ("ss", "sp", "st", "dense")  # sparse first (GPU peak memory is cumulative)

MODES = {
    # CPU: the demo preset's data and grid (PRESETS["cpu"]), a budget the dense variants can
    # afford on 2 shared cores (an ST-Conv step at batch 8 took 6-20 s there, against ~0.6 s for
    # SS-Conv): 256 samples, half an epoch. The dense cost grows as grid^3: 64^3 is 8x more.
    "quick": dict(synth=dict(objects=(2, 4, 8, 11), n_train=120, n_test=30),
                  model=dict(n_points=256, grid=32, voxel_size=0.01),
                  train=dict(steps=64, batch_size=4, lr=0.01, decay_steps=32)),
    "full": dict(synth=dict(objects=(2, 4, 8, 11), n_train=250, n_test=40),
                 model=dict(n_points=1024, grid=64, voxel_size=0.005),
                 train=dict(steps=3000, batch_size=32, lr=0.01, decay_steps=1000)),
}


def log(msg: str) -> None:
    print(msg, flush=True)


def recorded_path(path: str, work: str | None = None) -> str:
    """``path`` as a result file records it, without this machine's folders: relative to the
    repository if inside it, ``<work>/...`` if under the ``--work`` folder, else its name."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = os.path.abspath(path)
    if path.startswith(root + os.sep):
        return os.path.relpath(path, root)
    if work and path.startswith(os.path.abspath(work) + os.sep):
        return "<work>/" + os.path.relpath(path, os.path.abspath(work))
    return os.path.basename(path)


def count(tree) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))


def _step_time(rows) -> float | None:
    """Median seconds per step from the log's cumulative ``time`` (first window, which
    holds the compilation, left out)."""
    pts = [(r["step"], r["time"]) for r in rows if "time" in r and "step" in r]
    d = [(t1 - t0) / (s1 - s0) for (s0, t0), (s1, t1) in zip(pts[:-1], pts[1:], strict=True)
         if s1 > s0]
    return float(np.median(d)) if d else None


def machine_info() -> dict:
    """Where a benchmark ran: platform, CPUs, device, jax version, the host allocator's policy
    (``host_memory``: ``ssconv_jax.host_memory_policy``) and the load at its start."""
    return {"platform": platform.platform(), "cpus": os.cpu_count(),
            "device": jax.devices()[0].device_kind, "backend": jax.devices()[0].platform,
            "jax": jax.__version__, **host_memory_info(), "loadavg_start": list(os.getloadavg())}


def host_memory_info() -> dict:
    """How the process's malloc was set: our policy and any GLIBC_TUNABLES / LD_PRELOAD."""
    return {"host_memory": host_memory_policy(),
            **{k.lower(): os.environ[k] for k in ("GLIBC_TUNABLES", "LD_PRELOAD") if os.environ.get(k)}}


def memory_bytes(fn, *args) -> dict:
    """XLA's memory analysis of the compiled ``fn(*args)`` (bytes)."""
    return memory_of(fn.lower(*args).compile())


def memory_of(compiled) -> dict:
    """XLA's memory analysis of a compiled executable (bytes)."""
    ma = compiled.memory_analysis()
    out = {k: int(getattr(ma, f"{k}_size_in_bytes", 0) or 0) for k in ("temp", "argument", "output")}
    out["total"] = out["temp"] + out["argument"] + out["output"]
    return out


def device_peak() -> int | None:
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def ensure_data(root: str, synth: dict) -> str:
    from ssconv_jax.data.synth.bop_scenes import SynthConfig, generate_bop_dataset

    if not os.path.exists(os.path.join(root, "models", "models_info.json")) or not os.path.exists(
            os.path.join(root, "test")):
        log(f"generating the dataset in {root} ...")
        info = generate_bop_dataset(root, synth["n_train"], synth["n_test"], synth["objects"], seed=0,
                                    config=SynthConfig(elevation_deg=(10.0, 80.0), inplane_deg=(-30.0, 30.0)),
                                    workers=2, progress=False)
        log(f"  {info['frames']} frames in {info['seconds']:.0f} s")
    return root


def run_config(variant: str, mode: dict, data: str, steps: int, batch: int):
    from ssconv_jax.pipelines.instance_run import InstanceRunConfig

    tr = dict(mode["train"], steps=steps, batch_size=batch, log_every=max(1, steps // 10),
              checkpoint_every=steps, eval_every=0)
    return InstanceRunConfig.from_dict({
        "dataset": data, "objects": mode["synth"]["objects"], "val_fraction": 0.0,
        "model": {"encoder": dict(mode["model"], variant=variant, bn_momentum=0.9),
                  "head": {"kind": "mlp"}, "steering": None},
        "train": tr})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="CPU size (default on a CPU)")
    g.add_argument("--full", action="store_true", help="GPU size (default on a GPU)")
    ap.add_argument("--steps", type=int, help="training steps per variant (mode default)")
    ap.add_argument("--batch", type=int, help="training batch (mode default)")
    ap.add_argument("--variants", default="ss,sp,st,dense")
    ap.add_argument("--fps-batch", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--work", default="/tmp/ssconv_plain12", help="data and run folders")
    ap.add_argument("--tag", default="", help="suffix of the result files")
    args = ap.parse_args()

    from ssconv_jax.data.batching import collate, make_example
    from ssconv_jax.pipelines.instance_run import (
        evaluate_instance,
        load_instance_model,
        load_split,
        train_instance,
    )
    from ssconv_jax.pipelines.instance_task import MODEL_KEYS, eval_apply
    from ssconv_jax.pipelines.scaffold import add_model_inputs
    from ssconv_jax.training.run_files import read_log

    gpu = jax.devices()[0].platform != "cpu"
    mode_name = "full" if args.full or (gpu and not args.quick) else "quick"
    mode = MODES[mode_name]
    steps = args.steps or mode["train"]["steps"]
    batch = args.batch or mode["train"]["batch_size"]
    variants = [v for v in ORDER if v in args.variants.split(",")]
    res = {"benchmark": "plain12_table", "mode": mode_name,
           "date": datetime.datetime.now().isoformat(timespec="seconds"),
           "machine": machine_info(),
           "config": {"mode": mode, "steps": steps, "batch": batch, "fps_batch": args.fps_batch,
                      "repeats": args.repeats, "head": "mlp", "two_stage": False},
           "variants": {}}
    log(f"plain12_table ({mode_name}) on {res['machine']['device']}, load "
        f"{os.getloadavg()[0]:.1f}; {steps} steps x batch {batch} per variant")
    tag = f"_{mode_name}" if mode_name != "quick" else ""
    tag += args.tag
    data = ensure_data(os.path.join(args.work, f"data_{mode_name}"), mode["synth"])
    objects = mode["synth"]["objects"]
    train_s = load_split(data, "train", objects, progress=False)
    test_s = load_split(data, "test", objects, progress=False)
    log(f"{len(train_s)} training and {len(test_s)} test clouds")

    # ---- train and evaluate each variant (same data, same budget, same seed)
    run_dirs = {}
    for v in variants:
        t0 = time.time()
        run_dir = os.path.join(args.work, f"run_{mode_name}_{v}")
        shutil.rmtree(run_dir, ignore_errors=True)  # a fresh run each time (our own work folder)
        cfg = run_config(v, mode, data, steps, batch)
        out = train_instance(cfg, run_dir, resume=False, progress=False, samples=train_s)
        summ = out["summary"]
        rows = read_log(os.path.join(run_dir, "log.jsonl"))
        t_train = time.time() - t0
        ev = evaluate_instance(run_dir, samples=test_s, which="latest", progress=False,
                               batch_size=16, out_dir=run_dir)
        losses = [r["loss"] for r in rows if "loss" in r]
        res["variants"][v] = {
            "name": NAMES[v], "add_s": 100 * ev.mean_accuracy,
            "per_object": {str(k): 100 * float(a["accuracy"])
                           for k, a in ev.per_object["per_object"].items()},
            "train_seconds": t_train, "compile_count": summ.get("compile_count"),
            "loss_first": losses[0] if losses else None, "loss_last": losses[-1] if losses else None,
            "train_loop_seconds": summ.get("seconds"),
            "step_median_s": _step_time(rows), "run_dir": recorded_path(run_dir, args.work)}
        run_dirs[v] = run_dir
        log(f"  {NAMES[v]:10s} ADD(S) {100 * ev.mean_accuracy:5.1f} %  trained in {t_train:.0f} s "
            f"(compiles {summ.get('compile_count')})")

    # ---- forward at the FPS batch: parameters, memory, then round-robin timing
    rng = np.random.default_rng(0)
    pick = [test_s[i % len(test_s)] for i in range(args.fps_batch)]
    fwd = {}
    for v in variants:
        net, variables, cfg = load_instance_model(run_dirs[v], "latest")
        b = add_model_inputs(collate([make_example(s, rng, cfg.model.encoder.n_points, 16) for s in pick]),
                             cfg.model.object_ids)
        inputs = [jnp.asarray(b[k]) for k in MODEL_KEYS]
        run = eval_apply(cfg.model)
        p = variables["params"]
        r = res["variants"][v]
        r["params_total"], r["params_backbone"] = count(p), count(p["encoder"]["backbone"])
        r["memory_forward_xla"] = memory_bytes(run, variables, *inputs)
        t0 = time.perf_counter()
        jax.block_until_ready(run(variables, *inputs))
        r["first_call_seconds"] = time.perf_counter() - t0
        r["device_peak_bytes"] = device_peak()
        fwd[v] = (run, variables, inputs)
        r["forward_seconds"] = []
    for _ in range(args.repeats):
        for v in variants:
            run, variables, inputs = fwd[v]
            t0 = time.perf_counter()
            jax.block_until_ready(run(variables, *inputs))
            res["variants"][v]["forward_seconds"].append(time.perf_counter() - t0)
    for v in variants:
        r = res["variants"][v]
        r["forward_median_s"] = float(np.median(r["forward_seconds"]))
        r["fps"] = args.fps_batch / r["forward_median_s"]
    res["machine"]["loadavg_end"] = list(os.getloadavg())
    if "ss" in variants and "st" in variants:
        a, b = res["variants"]["ss"], res["variants"]["st"]
        res["ratios_ss_vs_st"] = {
            "fps": a["fps"] / b["fps"],
            "memory_xla": b["memory_forward_xla"]["total"] / a["memory_forward_xla"]["total"],
            "add_s_points": a["add_s"] - b["add_s"]}
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, f"plain12_table{tag}.json"), "w") as fh:
        json.dump(res, fh, indent=1, default=float)
    md = table_md(res, variants)
    with open(os.path.join(RESULTS, f"plain12_table{tag}.md"), "w") as fh:
        fh.write(md)
    log(md)


def table_md(res: dict, variants) -> str:
    c, m = res["config"], res["machine"]
    lines = [f"Plain12, {res['mode']} mode on {m['device']} ({m['backend']}), {res['date']}; "
             f"load {m['loadavg_start'][0]:.1f} -> {m['loadavg_end'][0]:.1f}. "
             f"Each variant: {c['steps']} steps x batch {c['batch']}, single stage, MLP head; "
             f"grid {c['mode']['model']['grid']}^3 of {1000 * c['mode']['model']['voxel_size']:g} mm, "
             f"{c['mode']['model']['n_points']} points. FPS: forward at batch {c['fps_batch']} "
             f"(median of {c['repeats']}).", "",
             "| Plain12 conv | ADD(S) % | FPS | fwd ms | #Param (backbone) | forward memory (XLA) "
             "| train s/step |",
             "|---|---|---|---|---|---|---|"]
    for v in ("dense", "sp", "st", "ss"):
        if v not in variants:
            continue
        r = res["variants"][v]
        step = r["step_median_s"] or float("nan")
        lines.append(f"| {r['name']} | {r['add_s']:.1f} | {r['fps']:.1f} | "
                     f"{1000 * r['forward_median_s']:.0f} | "
                     f"{r['params_total'] / 1e6:.3f} M ({r['params_backbone'] / 1e6:.3f} M) | "
                     f"{r['memory_forward_xla']['total'] / 2**20:.0f} MiB | {step:.2f} |")
    if "ratios_ss_vs_st" in res:
        q = res["ratios_ss_vs_st"]
        lines += ["", f"SS-Conv vs ST-Conv: {q['fps']:.1f}x the FPS, {q['memory_xla']:.1f}x less forward "
                  f"memory, ADD(S) {q['add_s_points']:+.1f} points."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
