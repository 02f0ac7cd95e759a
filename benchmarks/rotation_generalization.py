"""Issue 13 benchmark: does equivariance pay under rotations not seen in training?

Train on LineMOD-like views (camera above the object: elevation 10-80 deg, in-plane rotation
within +-30 deg, the demo preset's data) and test on

  (a) held-out views of the same distribution (the test split as rendered), and
  (b) the same test clouds, each rotated about its centroid by a uniformly random rotation of
      SO(3) (the labels rotate with it: R -> Q R, t -> Q (t - c) + c), seeded.

Rows: {SS-Conv, SP-Conv} backbone x {equivariant, MLP} head, one stage, and (``--heads``
``equivariant+mlp``, ``mlp+mlp``, ``equivariant+equivariant``) SS-Conv with two stages: stage 1's
head, then Feature-Steering (configured as the CPU instance demo: levels (0, 1), 2 refinement
passes in eval) and stage 2's head. Stage 2 sees steered, rotation-invariant points and features,
so an equivariant stage 1 keeps the whole network exactly equivariant whatever stage 2 is
(``equivariant+mlp``); ``mlp+mlp`` is the instance demo's design (not equivariant as a whole).
Only SS-Conv can feed Feature-Steering. The same data, budget and seed for every row, trained one
after the other in one process; the result files are rewritten after each row.
Columns: mean ADD(-S) accuracy (< 0.1 d) on (a) and on (b), the ratio (b) / (a), and the median
training seconds per step. The dense variants (ST-Conv, Dense-Conv) need a GPU to train in any
useful budget; they are not rows here (``--variants ss,sp,st`` adds them where one is present).

    python3 benchmarks/rotation_generalization.py            # this 2-core CPU (~30 min)
    python3 benchmarks/rotation_generalization.py --full     # a GPU: 64^3 grid of 5 mm, 1024 points
    python3 benchmarks/rotation_generalization.py --variants ss --heads equivariant+mlp,mlp+mlp --append

Writes ``benchmarks/results/rotation_generalization{,_full}.{json,md,png}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import shutil
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
if __name__ == "__main__":  # before jax starts: benchmarks/README.md, "Huge pages"
    from ssconv_jax.common.host_memory import restart_with_hugepages

    restart_with_hugepages()

import jax  # noqa: E402
import plain12_table  # noqa: E402
from plain12_table import RESULTS, _step_time, ensure_data, log, machine_info, recorded_path  # noqa: E402

NAMES = {"ss": "SS-Conv", "sp": "SP-Conv", "st": "ST-Conv", "dense": "Dense-Conv"}
HEADS = {"equivariant": "equivariant", "mlp": "MLP"}  # one stage
# two stages: "stage-1 head+stage-2 head", Feature-Steering between them (SS-Conv only)
TWO_STAGE = ("equivariant+mlp", "mlp+mlp", "equivariant+equivariant")
ALL_HEADS = (*HEADS, *TWO_STAGE)
# Feature-Steering as the CPU instance demo (ssconv_jax.pipelines.presets.instance_cpu)
STEERING = dict(levels=[0, 1], n_iter=2)


def stages(head: str) -> list[str]:
    """The head kind of each stage: "mlp" -> ["mlp"], "equivariant+mlp" -> ["equivariant", "mlp"]."""
    return head.split("+")


def row_name(variant: str, head: str) -> str:
    """The table's name of a row, saying how many stages it has."""
    hs = stages(head)
    if len(hs) == 1:
        return f"{NAMES[variant]} + {HEADS[hs[0]]} head (one stage)"
    return f"{NAMES[variant]} + {' -> '.join(HEADS[h] for h in hs)} (two stages)"

MODES = {
    # the CPU demo's data and grid, a budget the two sparse backbones afford on 2 cores
    "quick": dict(synth=dict(objects=(2, 4, 8, 11), n_train=250, n_test=40),
                  model=dict(n_points=256, grid=32, voxel_size=0.01),
                  train=dict(steps=500, batch_size=16, lr=0.01, decay_steps=200)),
    "full": plain12_table.MODES["full"],  # the paper's clouds, as the Table 1 benchmark
}


def random_rotations(n: int, seed: int) -> np.ndarray:
    """(n, 3, 3) rotations uniform on SO(3) (QR of Gaussian matrices, sign-fixed)."""
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q.astype(np.float32)


def rotate_samples(samples, seed: int = 0):
    """Each sample's cloud rotated about its centroid by its own uniform rotation; the label
    follows, so the object is still where the label says (only the view is new)."""
    out = []
    for s, Q in zip(samples, random_rotations(len(samples), seed), strict=True):
        c = s.points.mean(0)
        out.append(dataclasses.replace(
            s, points=((s.points - c) @ Q.T + c).astype(np.float32), R=(Q @ s.R).astype(np.float32),
            t=(Q @ (s.t - c) + c).astype(np.float32)))
    return out


def run_config(variant: str, head: str, mode: dict, data: str, steps: int, batch: int, seed: int,
               votes: str = "unit"):
    """The run config of one row; ``head`` is one stage's kind or "stage1+stage2" (two stages,
    Feature-Steering as :data:`STEERING` between them; SS-Conv only)."""
    from ssconv_jax.pipelines.instance_run import InstanceRunConfig

    hs = stages(head)
    if len(hs) == 2 and variant != "ss":
        raise ValueError(f"{head}: two stages need SS-Conv (Feature-Steering is built from SS-Convs), "
                         f"not {NAMES[variant]}")
    steering = None if len(hs) == 1 else dict(STEERING, head={"kind": hs[1], "votes": votes})
    tr = dict(mode["train"], steps=steps, batch_size=batch, log_every=max(1, steps // 20),
              checkpoint_every=steps, eval_every=0, seed=seed)
    return InstanceRunConfig.from_dict({
        "dataset": data, "objects": mode["synth"]["objects"], "val_fraction": 0.0,
        "model": {"encoder": dict(mode["model"], variant=variant, bn_momentum=0.9),
                  "head": {"kind": hs[0], "votes": votes}, "steering": steering},
        "train": tr})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="CPU size (default on a CPU)")
    g.add_argument("--full", action="store_true", help="GPU size (default on a GPU)")
    ap.add_argument("--steps", type=int, help="training steps per row (mode default)")
    ap.add_argument("--batch", type=int, help="training batch (mode default)")
    ap.add_argument("--variants", default="ss,sp", help="backbones, of ss,sp,st,dense")
    ap.add_argument("--heads", default="equivariant,mlp",
                    help=f"comma-separated, of {','.join(ALL_HEADS)} (one stage, or stage 1's "
                         f"head+stage 2's head with Feature-Steering between: SS-Conv only)")
    ap.add_argument("--seed", type=int, default=0, help="training seed (the same for every row)")
    ap.add_argument("--votes", default="unit", choices=("unit", "weighted"),
                    help="how the heads average their rotation votes (HeadConfig.votes)")
    ap.add_argument("--data", help="an existing BOP root of the mode's kind (default: generate "
                                   "one under --work)")
    ap.add_argument("--work", default="/tmp/ssconv_rotation", help="data and run folders")
    ap.add_argument("--tag", default="", help="suffix of the result files")
    ap.add_argument("--append", action="store_true",
                    help="keep the rows of other backbone/head pairs from the existing result "
                         "file (same mode and tag; each row records its own date and load)")
    args = ap.parse_args()

    from ssconv_jax.pipelines.instance_run import evaluate_instance, load_split, train_instance
    from ssconv_jax.training.run_files import read_log

    gpu = jax.devices()[0].platform != "cpu"
    mode_name = "full" if args.full or (gpu and not args.quick) else "quick"
    mode = MODES[mode_name]
    steps = args.steps or mode["train"]["steps"]
    batch = args.batch or mode["train"]["batch_size"]
    for what, given, known in (("--variants", args.variants, NAMES), ("--heads", args.heads, ALL_HEADS)):
        bad = [x for x in given.split(",") if x not in known]
        if bad:
            ap.error(f"{what}: unknown {', '.join(bad)}; choose of {', '.join(known)}")
    variants = [v for v in NAMES if v in args.variants.split(",")]
    heads = [h for h in ALL_HEADS if h in args.heads.split(",")]
    two = [h for h in heads if len(stages(h)) == 2]
    if two and variants != ["ss"]:
        ap.error(f"--heads {','.join(two)}: two stages need Feature-Steering, which is built from "
                 f"SS-Convs; run them with --variants ss (other backbones: one-stage heads "
                 f"{','.join(HEADS)} only)")
    res = {"benchmark": "rotation_generalization", "mode": mode_name,
           "date": datetime.datetime.now().isoformat(timespec="seconds"),
           "machine": machine_info(),
           "config": {"mode": mode, "steps": steps, "batch": batch, "seed": args.seed,
                      "votes": args.votes,
                      "steering": STEERING, "test_b": "uniform SO(3) about the centroid, seed 0"},
           "rows": []}
    log(f"rotation_generalization ({mode_name}) on {res['machine']['device']}, load "
        f"{os.getloadavg()[0]:.1f}; {steps} steps x batch {batch} per row")
    data = args.data or ensure_data(os.path.join(args.work, f"data_{mode_name}"), mode["synth"])
    objects = mode["synth"]["objects"]
    train_s = load_split(data, "train", objects, progress=False)
    test_a = load_split(data, "test", objects, progress=False)
    test_b = rotate_samples(test_a, seed=0)
    log(f"{len(train_s)} training clouds; {len(test_a)} test clouds, (b) = the same rotated")

    tag = (f"_{mode_name}" if mode_name != "quick" else "") + args.tag
    base = os.path.join(RESULTS, f"rotation_generalization{tag}")
    if args.append and os.path.exists(base + ".json"):
        with open(base + ".json") as fh:
            old = json.load(fh)
        oc = old["config"]
        if (oc["steps"], oc["batch"], oc.get("seed", 0)) != (steps, batch, args.seed):
            raise SystemExit(f"--append: {base}.json has another budget ({oc['steps']} x "
                             f"{oc['batch']}, seed {oc.get('seed', 0)}); rows must share one")
        if oc.get("votes", "unit") != args.votes:
            raise SystemExit(f"--append: {base}.json's rows have {oc.get('votes')} votes, not "
                             f"{args.votes}")
        res["rows"] = [dict(r, name=row_name(r["variant"], r["head"]),
                            stages=len(stages(r["head"])))
                       for r in old["rows"] if (r["variant"], r["head"]) not in
                       {(v, h) for v in variants for h in heads}]
    for v in variants:
        for h in heads:
            name = row_name(v, h)
            run_dir = os.path.join(args.work, f"run_{mode_name}_{v}_{h.replace('+', '-')}")
            shutil.rmtree(run_dir, ignore_errors=True)  # a fresh run each time (our own folder)
            t0 = time.time()
            cfg = run_config(v, h, mode, data, steps, batch, args.seed, args.votes)
            summ = train_instance(cfg, run_dir, resume=False, progress=False, samples=train_s)["summary"]
            t_train = time.time() - t0
            rows = read_log(os.path.join(run_dir, "log.jsonl"))
            acc = {}
            for tag, samples in (("a", test_a), ("b", test_b)):
                ev = evaluate_instance(run_dir, samples=samples, which="latest", progress=False,
                                       batch_size=16, out_dir=os.path.join(run_dir, f"eval_{tag}"))
                acc[tag] = {"add_s": 100 * ev.mean_accuracy,
                            "per_object": {str(k): 100 * float(a["accuracy"])
                                           for k, a in ev.per_object["per_object"].items()}}
            row = {"variant": v, "head": h, "stages": len(stages(h)), "name": name,
                   "add_s_a": acc["a"]["add_s"],
                   "add_s_b": acc["b"]["add_s"], "per_object_a": acc["a"]["per_object"],
                   "per_object_b": acc["b"]["per_object"],
                   "kept": acc["b"]["add_s"] / acc["a"]["add_s"] if acc["a"]["add_s"] else None,
                   "step_median_s": _step_time(rows), "train_seconds": t_train,
                   "compile_count": summ.get("compile_count"),
                   "run_dir": recorded_path(run_dir, args.work),
                   "date": datetime.datetime.now().isoformat(timespec="seconds"),
                   "loadavg": list(os.getloadavg())}
            res["rows"].append(row)
            log(f"  {name:44s} (a) {row['add_s_a']:5.1f} %  (b) {row['add_s_b']:5.1f} %  "
                f"{row['step_median_s'] or float('nan'):.2f} s/step, trained in {t_train:.0f} s")
            save(res, base)  # after each row: a long run that is cut off keeps its rows
    log(save(res, base))


def save(res: dict, base: str) -> str:
    """Write ``base.{json,md,png}`` (rows sorted by backbone, then head); returns the table."""
    res["machine"]["loadavg_end"] = list(os.getloadavg())
    res["rows"].sort(key=lambda r: (list(NAMES).index(r["variant"]), ALL_HEADS.index(r["head"])))
    os.makedirs(RESULTS, exist_ok=True)
    with open(base + ".json", "w") as fh:
        json.dump(res, fh, indent=1, default=float)
    md = table_md(res)
    with open(base + ".md", "w") as fh:
        fh.write(md)
    plot(res, base + ".png")
    return md


def table_md(res: dict) -> str:
    c, m = res["config"], res["machine"]
    lines = [f"Rotation generalization, {res['mode']} mode on {m['device']} ({m['backend']}), "
             f"{res['date']}; load {m['loadavg_start'][0]:.1f} -> {m['loadavg_end'][0]:.1f}. "
             f"Each row: {c['steps']} steps x batch {c['batch']}, seed {c['seed']}, one or two "
             f"stages as its name says, {c['votes']} rotation votes; grid "
             f"{c['mode']['model']['grid']}^3 of {1000 * c['mode']['model']['voxel_size']:g} mm, "
             f"{c['mode']['model']['n_points']} points. Trained on LineMOD-like views; (a) held-out "
             f"views of that distribution, (b) the same test clouds under uniform random rotations.",
             "",
             "| backbone + head(s) | ADD(-S) (a) % | ADD(-S) (b) % | (b) / (a) | train s/step | load |",
             "|---|---|---|---|---|---|"]
    for r in res["rows"]:
        r["name"] = row_name(r["variant"], r["head"])
        kept = f"{100 * r['kept']:.0f} %" if r["kept"] is not None else "-"
        step = r["step_median_s"] or float("nan")
        load = f"{r['loadavg'][0]:.1f}" if r.get("loadavg") else "-"
        lines.append(f"| {r['name']} | {r['add_s_a']:.1f} | {r['add_s_b']:.1f} | {kept} | {step:.2f} "
                     f"| {load} |")
    lines += ["", "s/step is the median over the run's log windows on a shared machine (load: the "
              "1-minute load average when the row finished); compare accuracies, not step times, "
              "across rows."]
    if any(len(stages(r["head"])) == 2 for r in res["rows"]):
        st = c.get("steering", STEERING)
        lines += ["", f"Two stages: stage 1's head gives a coarse pose (R1, t1); Feature-Steering "
                  f"(as the CPU instance demo: levels {tuple(st['levels'])}, {st['n_iter']} "
                  f"refinement passes in eval, one in training) re-voxelises the cloud and steers "
                  f"the features into that pose's frame, and stage 2's head predicts the residual "
                  f"pose; the loss is ADD(-S) of both stages. Stage 2 sees rotation-invariant "
                  f"inputs, so equivariant -> MLP is exactly equivariant as a whole (as is "
                  f"equivariant -> equivariant); MLP -> MLP (the instance demo's design) is not."]
    if any(r["variant"] == "sp" and r["head"] == "equivariant" for r in res["rows"]):
        lines += ["", "SP-Conv + equivariant head: SP-Conv features are scalars (0e), so the only "
                  "vector the equivariant head sees is each point's position; its rotation votes "
                  "are all parallel to it and cannot determine an orientation (structurally 0 %, "
                  "not a training failure)."]
    if not any(r["variant"] in ("st", "dense") for r in res["rows"]):
        lines += ["", "ST-Conv and Dense-Conv rows need a GPU (their dense 3D convolutions cost "
                  "6-20 s per step on this CPU): run with `--variants ss,sp,st,dense` there."]
    return "\n".join(lines) + "\n"


def plot(res: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = res["rows"]
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(rows), 3.6))
    ax.bar(x - 0.18, [r["add_s_a"] for r in rows], 0.36, label="(a) views as in training")
    ax.bar(x + 0.18, [r["add_s_b"] for r in rows], 0.36, label="(b) random SO(3) rotations")
    ax.set_xticks(x, [r["name"].replace(" + ", "\n").replace(" (", "\n(") for r in rows],
                  fontsize=8)
    ax.set_ylabel("mean ADD(-S) accuracy (%)")
    ax.set_ylim(0, 100)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"Rotation generalization ({res['mode']}, {res['config']['steps']} steps per row)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
