"""Synthetic RGB-D generation speed at 640 x 480 (frames per second on this machine).

Measures (1) rendering alone (ray casting, shading, degradations) per backend and (2) the whole
``generate_bop_dataset`` (rendering + PNG/JSON writing) with 1 and 2 worker processes.
Prints a Markdown table and saves JSON to benchmarks/results/synth_speed.json.

    python3 benchmarks/synth_speed.py [--frames 24] [--out benchmarks/results/synth_speed.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time

import numpy as np

from ssconv_jax.data.synth import raycast
from ssconv_jax.data.synth import render as rd
from ssconv_jax.data.synth.bop_scenes import frame_rng, generate_bop_dataset, render_frame
from ssconv_jax.data.synth.meshes import SYNTH_OBJECT_IDS, object_library


def render_only(backend: str, frames: int) -> float:
    cam = rd.Camera.linemod(640, 480)
    object_library()  # build meshes outside the timing
    for o in SYNTH_OBJECT_IDS[:2]:  # warm caches (geometry, embree BVH)
        render_frame(o, cam, frame_rng(99, "train", o, 0), backend=backend)
    for o in SYNTH_OBJECT_IDS:
        render_frame(o, cam, frame_rng(98, "train", o, 0), backend=backend)
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(frames):
        o = SYNTH_OBJECT_IDS[i % len(SYNTH_OBJECT_IDS)]
        render_frame(o, cam, frame_rng(0, "train", o, i), backend=backend)
    return frames / (time.perf_counter() - t0), frames / (time.process_time() - c0)


def end_to_end(backend: str, frames: int, workers: int) -> float:
    n_obj = 4
    per_obj = max(1, frames // n_obj)
    c0 = time.process_time()
    with tempfile.TemporaryDirectory() as d:
        res = generate_bop_dataset(os.path.join(d, "ds"), per_obj, 0,
                                   objects=SYNTH_OBJECT_IDS[:n_obj], seed=0,
                                   backend=backend, workers=workers, progress=False)
    cpu = time.process_time() - c0  # this process and its threads, not child processes
    n = per_obj * n_obj
    return res["frames_per_second"], (n / cpu if workers == 1 else None)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results",
                                                  "synth_speed.json"))
    args = ap.parse_args()
    backends = ["numpy"] + (["embree"] if raycast.HAS_EMBREE else [])
    rows = []
    for b in backends:
        fps, cpu = render_only(b, args.frames)
        rows.append({"backend": b, "stage": "render only", "workers": 1, "fps": fps,
                     "frames_per_cpu_second": cpu})
        for w in (1, 2):
            fps, cpu = end_to_end(b, 2 * args.frames if w > 1 else args.frames, w)
            rows.append({"backend": b, "stage": "render + write BOP", "workers": w, "fps": fps,
                         "frames_per_cpu_second": cpu})
    print("| backend | stage | workers | frames/s wall (640x480) | frames per CPU-second |")
    print("|---|---|---:|---:|---:|")
    for r in rows:
        cpu = "-" if r["frames_per_cpu_second"] is None else f"{r['frames_per_cpu_second']:.1f}"
        print(f"| {r['backend']} | {r['stage']} | {r['workers']} | {r['fps']:.1f} | {cpu} |")
    out = {"image_size": [640, 480], "frames": args.frames, "cpu_count": os.cpu_count(),
           "machine": platform.machine(), "python": platform.python_version(),
           "numpy": np.__version__, "embree_available": raycast.HAS_EMBREE,
           "load_average_1min": os.getloadavg()[0], "results": rows,
           "note": "end-to-end with workers > 1 includes process start-up (spawn + imports)"}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as fh:
        json.dump(out, fh, indent=2)
    print(f"saved {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
