"""Issue 6 benchmark: forward FPS and memory vs batch size, ST-Conv vs SS-Conv (the paper's
Fig. 4), for Plain12, Plain24 (Plain24Lite in --quick) and a deeper residual network
(res24lite: Plain24Lite's plan with identity shortcuts).

Each point is the whole single-stage pose network (voxelisation, backbone, Tensor-to-Point,
MLP head) in eval mode with fresh parameters, on clouds of the synthetic LineMOD-style test
split (made by plain12_table.py's data step), capacities measured on them. Per batch size:
a compiling warm-up, then the median of ``--repeats`` calls; ST and SS are timed alternately.
A network stops growing its batch when one forward exceeds ``--time-cap`` seconds, when XLA's
estimate of its memory exceeds ``--mem-cap`` GiB, or when the device runs out of memory.

Memory: XLA's ``compiled.memory_analysis()`` (temp + argument + output bytes) on every
backend, plus ``peak_bytes_in_use`` on a GPU (cumulative over the process).

    python3 benchmarks/batch_scaling.py --quick   # this CPU: batches 1, 4, 16, 64
    python3 benchmarks/batch_scaling.py --full    # a GPU: 64^3 grid, batches 1, 2, 4, ..., 512

Writes ``benchmarks/results/batch_scaling{,_full}.json`` and ``.png``.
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
from plain12_table import MODES, RESULTS, device_peak, ensure_data, log, machine_info, memory_of  # noqa: E402

NETS = {"quick": ("plain12", "plain24lite", "res24lite"), "full": ("plain12", "plain24", "res24lite")}
BATCHES = {"quick": (1, 4, 16, 64), "full": tuple(2**k for k in range(10))}


def _is_oom(err: Exception) -> bool:
    msg = str(err)
    return "RESOURCE_EXHAUSTED" in msg or "out of memory" in msg.lower()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true")
    g.add_argument("--full", action="store_true")
    ap.add_argument("--nets", help="comma-separated backbones (mode default)")
    ap.add_argument("--batches", help="comma-separated batch sizes (mode default)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--time-cap", type=float, help="seconds per forward (default 8 CPU, 5 GPU)")
    ap.add_argument("--mem-cap", type=float, default=24.0, help="GiB (XLA estimate)")
    ap.add_argument("--work", default="/tmp/ssconv_plain12")
    args = ap.parse_args()

    from ssconv_jax.data.batching import collate, make_example
    from ssconv_jax.models.configs import EncoderConfig, HeadConfig, InstancePoseConfig
    from ssconv_jax.models.instance import InstancePoseNet
    from ssconv_jax.pipelines.instance_run import load_split
    from ssconv_jax.pipelines.instance_task import MODEL_KEYS
    from ssconv_jax.pipelines.scaffold import add_model_inputs, fill_capacities

    gpu = jax.devices()[0].platform != "cpu"
    mode_name = "full" if args.full or (gpu and not args.quick) else "quick"
    mode = MODES[mode_name]
    nets = args.nets.split(",") if args.nets else NETS[mode_name]
    batches = [int(b) for b in args.batches.split(",")] if args.batches else BATCHES[mode_name]
    time_cap = args.time_cap or (5.0 if gpu else 8.0)
    data = ensure_data(os.path.join(args.work, f"data_{mode_name}"), mode["synth"])
    objects = mode["synth"]["objects"]
    test_s = load_split(data, "test", objects, progress=False)
    res = {"benchmark": "batch_scaling", "mode": mode_name,
           "date": datetime.datetime.now().isoformat(timespec="seconds"),
           "machine": machine_info(),
           "config": {"model": mode["model"], "batches": list(batches), "repeats": args.repeats,
                      "time_cap_s": time_cap, "mem_cap_gib": args.mem_cap},
           "curves": {}}
    log(f"batch_scaling ({mode_name}) on {res['machine']['device']}, load {os.getloadavg()[0]:.1f}")
    rng = np.random.default_rng(0)
    for name in nets:
        base = InstancePoseConfig(object_ids=objects, encoder=EncoderConfig(backbone=name, **mode["model"]),
                                  head=HeadConfig(kind="mlp"), steering=None)
        base = fill_capacities(base, test_s)
        alive = {"st": True, "ss": True}
        curves = {v: [] for v in alive}
        models = {}
        b2 = add_model_inputs(collate([make_example(s, rng, base.encoder.n_points, 16) for s in test_s[:2]]),
                              objects)
        for v in alive:
            net = InstancePoseNet(dataclasses.replace(base, encoder=dataclasses.replace(
                base.encoder, variant=v)))
            ex = [jnp.asarray(b2[k]) for k in MODEL_KEYS]
            variables = jax.jit(lambda k, net=net, ex=ex: net.init(
                {"params": k, "dropout": k}, *ex, train=False))(jax.random.PRNGKey(0))
            fn = jax.jit(lambda var, p, c, m, o, net=net: net.apply(var, p, c, m, o, train=False)["R"])
            models[v] = (fn, variables)
        for B in batches:
            n = base.encoder.n_points
            b = add_model_inputs(collate([make_example(test_s[i % len(test_s)], rng, n, 16)
                                          for i in range(B)]), objects)
            inputs = [jnp.asarray(b[k]) for k in MODEL_KEYS]
            runs = {}
            for v in [v for v in alive if alive[v]]:
                jitted, variables = models[v]
                fn = jitted.lower(variables, *inputs).compile()  # one compile: timing + memory
                mem = memory_of(fn)
                if mem["total"] > args.mem_cap * 2**30:
                    log(f"  {name} {v} B={B}: {mem['total'] / 2**30:.1f} GiB > mem cap, stop")
                    alive[v] = False
                    continue
                try:
                    t0 = time.perf_counter()
                    jax.block_until_ready(fn(variables, *inputs))
                    first = time.perf_counter() - t0
                except Exception as err:  # noqa: BLE001 - an OOM ends the curve, anything else raises
                    if not _is_oom(err):
                        raise
                    log(f"  {name} {v} B={B}: out of memory, stop")
                    alive[v] = False
                    continue
                runs[v] = (fn, variables, mem, first)
            times = {v: [] for v in runs}
            for _ in range(args.repeats):
                for v, (fn, variables, _, _) in runs.items():
                    t0 = time.perf_counter()
                    jax.block_until_ready(fn(variables, *inputs))
                    times[v].append(time.perf_counter() - t0)
            for v, (_, _, mem, first) in runs.items():
                med = float(np.median(times[v]))
                curves[v].append({"batch": B, "fps": B / med, "median_s": med, "times": times[v],
                                  "first_call_s": first, "memory_xla": mem,
                                  "device_peak_bytes": device_peak()})
                log(f"  {name:11s} {v} B={B:4d}: {B / med:8.1f} FPS  {1000 * med:8.1f} ms  "
                    f"mem {mem['total'] / 2**20:8.0f} MiB")
                if med > time_cap:
                    alive[v] = False
            if not any(alive.values()):
                break
        res["curves"][name] = {"capacities": {"input": base.input_capacity,
                                              "levels": list(base.level_capacities)}, **curves}
    res["machine"]["loadavg_end"] = list(os.getloadavg())
    tag = "" if mode_name == "quick" else f"_{mode_name}"
    os.makedirs(RESULTS, exist_ok=True)
    with open(os.path.join(RESULTS, f"batch_scaling{tag}.json"), "w") as fh:
        json.dump(res, fh, indent=1, default=float)
    plot(res, os.path.join(RESULTS, f"batch_scaling{tag}.png"))
    summary(res)


def summary(res: dict) -> None:
    for name, c in res["curves"].items():
        ss = {p["batch"]: p for p in c["ss"]}
        for p in c["st"]:
            q = ss.get(p["batch"])
            if q:
                log(f"{name:11s} B={p['batch']:4d}: SS/ST FPS {q['fps'] / p['fps']:6.1f}x, "
                    f"memory ST/SS {p['memory_xla']['total'] / q['memory_xla']['total']:6.1f}x")


def plot(res: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (name, c) in enumerate(res["curves"].items()):
        for v, ls, label in (("ss", "-", "SS-Conv"), ("st", "--", "ST-Conv")):
            pts = c[v]
            if not pts:
                continue
            x = [p["batch"] for p in pts]
            a.plot(x, [p["fps"] for p in pts], ls, marker="o", color=colors[i], label=f"{name} {label}")
            b.plot(x, [p["memory_xla"]["total"] / 2**20 for p in pts], ls, marker="o", color=colors[i],
                   label=f"{name} {label}")
    for ax, yl in ((a, "forward FPS"), (b, "forward memory, MiB (XLA estimate)")):
        ax.set_xscale("log", base=2)
        ax.set_yscale("log")
        ax.set_xlabel("batch size")
        ax.set_ylabel(yl)
        ax.grid(alpha=0.3, which="both")
    a.legend(fontsize=7)
    m = res["machine"]
    fig.suptitle(f"ST-Conv vs SS-Conv ({res['mode']}, {m['device']}, load "
                 f"{m['loadavg_start'][0]:.1f}-{m['loadavg_end'][0]:.1f})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
