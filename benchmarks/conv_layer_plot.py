"""The figure of ``conv_layer.py``: per-layer times (ours, baselines), and the sites / grid
sweeps where the run has them."""

from __future__ import annotations

import numpy as np


def plot(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(17, 5))
    ax = axes[0]
    labels, width = [], 0.8 / max(1, len(res["layers"]))
    for i, L in enumerate(res["layers"]):
        items = {k: v["median_s"] for k, v in L["ours"].items()}
        items["ST-Conv (scaled)"] = L["st_conv"]["scaled_median_s"]
        if "scaled_median_s" in L.get("e3nn", {}):
            items["e3nn voxel (scaled)"] = L["e3nn"]["scaled_median_s"]
        if "cached" in L.get("spconv", {}):
            items["spconv cached"] = L["spconv"]["cached"]["median_s"]
            items["spconv rulebook"] = L["spconv"]["rulebook_median_s"]
        labels = list(items)
        ax.barh(np.arange(len(items)) + i * width, list(items.values()), width,
                label=f"{L['channels']} ch")
    ax.set_yticks(np.arange(len(labels)) + width / 2, labels, fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("seconds (median)")
    ax.set_title(f"one SS-Conv layer, batch {res['config']['batch']}")
    ax.legend()
    if "sweep_sites" in res:
        ax = axes[1]
        s = [r["sites"] for r in res["sweep_sites"]]
        ax.plot(s, [r["conv_median_s"] for r in res["sweep_sites"]], "o-", label="conv (cached rulebook)")
        ax.plot(s, [r["rulebook_median_s"] for r in res["sweep_sites"]], "s-", label="rulebook build")
        ax.set_xlabel("active sites (total)")
        ax.set_ylabel("seconds")
        ax.set_title("time vs active sites (64 ch)")
        ax.legend()
    if "sweep_grid" in res:
        ax = axes[2]
        g = [r["grid"] for r in res["sweep_grid"]]
        ax.plot(g, [r["conv_median_s"] for r in res["sweep_grid"]], "o-", label="conv")
        ax.plot(g, [r["rulebook_median_s"] for r in res["sweep_grid"]], "s-", label="rulebook")
        ax.set_xscale("log", base=2)
        ax.set_xticks(g, [f"{x}^3" for x in g])
        ax.set_ylim(bottom=0)
        ax.set_title(f"time vs grid size ({res['sweep_grid'][0]['sites']} sites)")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
