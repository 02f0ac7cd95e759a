"""Issue 16: inference throughput of a trained instance run with 1, 2, 3 batches in flight.

``evaluate_predictor(in_flight=k)`` runs k batches of the predictor at once on threads
(``ssconv_jax.common.inflight``); k = 1 is the sequential loop. This script scores a trained
run's test split with each predictor in turn and, per predictor, its values of k interleaved
(every repeat visits every k once, the order reversed on odd repeats), so a changing machine
load hits them alike; it checks that every k gives the same rows as k = 1 (poses and errors
equal). Compare ratios within a predictor.

Predictors: ``network`` (one pass, what the demo's "the network alone" line times), ``views``
(the run's view consensus, if its config has one, else the default ViewConsensus), and
``views+icp`` (the run's ICP as well; needs the dataset's models, as the demo has them).
samples/s: valid samples after the first batch per second (``EvalResult.throughput``; for
k = 1 per second of predictor time, for k > 1 per second of the predicting phase).

    ssconv-jax demo --out runs/demo                      # once: a trained demo run
    python3 benchmarks/eval_in_flight.py --demo runs/demo --repeats 4

Writes ``benchmarks/results/eval_in_flight.{json,png}``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
if __name__ == "__main__":  # before jax starts: benchmarks/README.md, "Huge pages"
    from ssconv_jax.common.host_memory import restart_with_hugepages

    restart_with_hugepages()

RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", required=True, help="a finished `ssconv-jax demo --out` folder (run/, data/)")
    ap.add_argument("--in-flight", default="1,2,3", help="values of in_flight to compare")
    ap.add_argument("--predictors", default="network,views,views+icp")
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument("--out", default=os.path.join(RESULTS, "eval_in_flight.json"))
    args = ap.parse_args(argv)

    import jax

    from ssconv_jax.data.readers.layout import open_object_dataset
    from ssconv_jax.metrics.instance_eval import evaluate_predictor
    from ssconv_jax.pipelines.instance_run import load_instance_model
    from ssconv_jax.pipelines.instance_task import make_predictor
    from ssconv_jax.pipelines.pose_refine import IcpRefine
    from ssconv_jax.pipelines.pose_views import ViewConsensus

    run_dir = os.path.join(args.demo, "run")
    net, variables, config = load_instance_model(run_dir)
    reader, _ = open_object_dataset(os.path.join(args.demo, "data"), config.test_split, "auto",
                                    config.model.object_ids, mask=config.mask)
    samples = [reader[i] for i in range(len(reader))]  # read once: only predicting is compared
    flights = [int(k) for k in args.in_flight.split(",")]
    views = config.views or ViewConsensus()
    icp = config.refine or IcpRefine()
    kinds = {"network": {}, "views": {"views": views}, "views+icp": {"views": views, "refine": icp}}
    preds = {p: make_predictor(net, variables, **kinds[p]) for p in args.predictors.split(",")}
    # ICP draws the model points too: every predictor gets the same draws, so the same clouds
    kw = {"batch_size": 16, "n_points": config.model.encoder.n_points, "progress": False,
          "n_model_points": icp.model_points}
    res = {"benchmark": "eval_in_flight", "demo": os.path.basename(os.path.abspath(args.demo)),
           "run_config": config.to_dict(), "n_samples": len(samples),
           "batch_size": 16, "in_flight": flights, "predictors": list(preds),
           "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                       "jax": jax.__version__, "device": str(jax.devices()[0]),
                       "date": datetime.datetime.now().isoformat(timespec="seconds"),
                       "loadavg_start": list(os.getloadavg())},
           "samples_per_s": {p: {str(k): [] for k in flights} for p in preds}, "accuracy": {},
           "max_diff_vs_sequential": {}}
    print(f"eval_in_flight: {len(samples)} samples, batch 16, in_flight {flights}, "
          f"{args.repeats} repeats, load {os.getloadavg()[0]:.1f}", flush=True)
    for p, pred in preds.items():  # one predictor at a time; its values of k interleaved
        ref = evaluate_predictor(pred, samples, in_flight=1, **kw)  # compiles; the reference rows
        res["accuracy"][p] = ref.mean_accuracy
        for rep in range(args.repeats):
            for k in (flights if rep % 2 == 0 else flights[::-1]):
                r = evaluate_predictor(pred, samples, in_flight=k, **kw)
                res["samples_per_s"][p][str(k)].append(r.throughput["samples_per_s"])
                diff = max(float(np.max(np.abs(np.asarray(a[key]) - np.asarray(b[key]))))
                           for a, b in zip(r.rows, ref.rows, strict=True) for key in ("R", "t", "error"))
                key = f"{p}/{k}"
                res["max_diff_vs_sequential"][key] = max(diff, res["max_diff_vs_sequential"].get(key, 0.0))
        print(f"{p}: {args.repeats} repeats done, load {os.getloadavg()[0]:.1f}", flush=True)
    res["machine"]["loadavg_end"] = list(os.getloadavg())
    res["median_samples_per_s"] = {p: {k: float(np.median(v)) for k, v in d.items()}
                                   for p, d in res["samples_per_s"].items()}
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(res, fh, indent=1)
    head = f"{'predictor':<10s} {'accuracy':>9s} " + " ".join(f"{f'k={k}':>9s}" for k in flights) \
        + " " + " ".join(f"{f'k={k}/k=1':>8s}" for k in flights[1:]) + "  max |diff| vs k=1"
    print(head)
    for p in preds:
        med = res["median_samples_per_s"][p]
        base = med[str(flights[0])]
        print(f"{p:<10s} {100 * res['accuracy'][p]:8.1f}% "
              + " ".join(f"{med[str(k)]:9.1f}" for k in flights) + " "
              + " ".join(f"{med[str(k)] / base:8.2f}" for k in flights[1:])
              + f"  {max(res['max_diff_vs_sequential'][f'{p}/{k}'] for k in flights):.1g}")
    m = res["machine"]
    print(f"samples/s, medians of {args.repeats}; load {m['loadavg_start'][0]:.1f} -> "
          f"{m['loadavg_end'][0]:.1f}; {args.out}")
    _plot(res, os.path.splitext(args.out)[0] + ".png")


def _plot(res: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    preds, flights = res["predictors"], res["in_flight"]
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    width = 0.8 / len(flights)
    for j, k in enumerate(flights):
        vals = [res["median_samples_per_s"][p][str(k)] for p in preds]
        xs = np.arange(len(preds)) + (j - (len(flights) - 1) / 2) * width
        ax.bar(xs, vals, width, label=f"{k} in flight")
        for x, v in zip(xs, vals, strict=True):
            ax.text(x, v, f"{v:.0f}", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(np.arange(len(preds)), preds)
    ax.set_ylabel("samples / s (median)")
    m = res["machine"]
    ax.set_title(f"instance demo inference, batch 16 ({m['device']}, load "
                 f"{m['loadavg_start'][0]:.1f}-{m['loadavg_end'][0]:.1f})", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
