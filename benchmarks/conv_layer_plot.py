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
        _sweep(axes[1], res["sweep_sites"], "sites", "active sites (total)",
               "time vs active sites (64 ch)", "conv (cached rulebook)", "rulebook build")
    if "sweep_grid" in res:
        ax = _sweep(axes[2], res["sweep_grid"], "grid", "grid size",
                    f"time vs grid size ({res['sweep_grid'][0]['sites']} sites)", "conv", "rulebook")
        g = [r["grid"] for r in res["sweep_grid"]]
        ax.set_xscale("log", base=2)
        ax.set_xticks(g, [f"{x}^3" for x in g])
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _sweep(ax, rows, key, xlabel, title, conv_label, rulebook_label):
    """One sweep panel: conv and rulebook medians against ``key`` of the rows."""
    x = [r[key] for r in rows]
    ax.plot(x, [r["conv_median_s"] for r in rows], "o-", label=conv_label)
    ax.plot(x, [r["rulebook_median_s"] for r in rows], "s-", label=rulebook_label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("seconds")
    ax.set_ylim(bottom=0)
    ax.set_title(title)
    ax.legend()
    return ax
