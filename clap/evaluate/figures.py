"""The report's figures (matplotlib, headless): method bars, per-roadblock ratios, trajectories in
bird's-eye view beside the front camera, and 2-D embeddings of the planner's hidden states."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: CI and scheduled runs have no display

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

GT, FROZEN, CLAP = "#2ca02c", "#d62728", "#1f77b4"
# Legends sit at a named place, never loc="best": its search over every drawn point can take over a second on a
# loaded machine, and matplotlib then warns (an error under the tests' filters). Beside the axes they hide nothing.
OUTSIDE = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "borderaxespad": 0.0}


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def method_bars(means: dict[str, dict[str, float]], path: Path) -> Path:
    """Hard and normal ADE@4s per method (mean over seeds, with the spread over seeds)."""
    methods = list(means)
    x = np.arange(len(methods))
    fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(methods)), 3.6))
    for k, (subset, colour) in enumerate((("hard", "#d95f02"), ("normal", "#7570b3"))):
        vals = [means[m][subset] for m in methods]
        errs = [means[m][f"{subset}_std"] for m in methods]
        ax.bar(x + (k - 0.5) * 0.38, vals, 0.38, yerr=errs, label=subset, color=colour, capsize=3)
    if "frozen" in means:
        for subset, style in (("hard", "--"), ("normal", ":")):
            ax.axhline(means["frozen"][subset], color="k", lw=0.8, ls=style)
    ax.set_xticks(x, methods, rotation=25, ha="right")
    ax.set_ylabel("ADE@4s (m)")
    ax.set_title("Hard and normal held-out frames; dashed / dotted: frozen")
    ax.legend(**OUTSIDE)
    return _save(fig, path)


def roadblock_ratios(table: pd.DataFrame, path: Path) -> Path:
    """Per roadblock and method: hard and normal ADE relative to the frozen planner (1 = unchanged)."""
    rbs = sorted(table.index.get_level_values(0).unique())
    methods = [m for m in table.index.get_level_values(1).unique() if m != "frozen"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 0.5 * len(rbs) + 2), sharey=True)
    for ax, subset in zip(axes, ("hard", "normal")):
        grid = np.array([[table.loc[(rb, m), subset] / table.loc[(rb, "frozen"), subset]
                          if (rb, m) in table.index and (rb, "frozen") in table.index else np.nan
                          for m in methods] for rb in rbs])
        im = ax.imshow(np.log2(grid), cmap="RdBu_r", vmin=-1.5, vmax=1.5, aspect="auto")
        for i in range(len(rbs)):
            for j in range(len(methods)):
                if np.isfinite(grid[i, j]):
                    dark = abs(np.log2(grid[i, j])) > 1.0  # white text on the saturated cells
                    ax.text(j, i, f"{grid[i, j]:.2f}", ha="center", va="center", fontsize=7,
                            color="white" if dark else "black")
        ax.set_xticks(range(len(methods)), methods, rotation=30, ha="right", fontsize=8)
        ax.set_yticks(range(len(rbs)), rbs, fontsize=8)
        ax.set_title(f"{subset} ADE / frozen")
    fig.colorbar(im, ax=axes, shrink=0.8, label="log2 ratio (blue: better)")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def trajectories(panels: list[dict], path: Path, method: str) -> Path:
    """One row per frame: the front camera, and the bird's-eye view of ground truth, frozen and ``method``.

    Each panel: {"title", "image" (H, W, 3) RGB, "gt", "frozen", "clap"} with (8, 3) ego-frame trajectories.
    """
    fig, axes = plt.subplots(len(panels), 2, figsize=(8, 2.6 * len(panels)), squeeze=False,
                             gridspec_kw={"width_ratios": [1.6, 1]})
    for (cam, bev), p in zip(axes, panels):
        cam.imshow(p["image"])
        cam.set_axis_off()
        cam.set_title(p["title"], fontsize=8)
        for key, colour, label in (("gt", GT, "ground truth"), ("frozen", FROZEN, "frozen"), ("clap", CLAP, method)):
            t = np.vstack([[0, 0, 0], p[key]])
            bev.plot(-t[:, 1], t[:, 0], "-o", color=colour, ms=2.5, lw=1.5, label=label)
        bev.plot([0], [0], "k^", ms=7)
        bev.set_aspect("equal", adjustable="datalim")
        bev.set_xlabel("lateral (m, right +)", fontsize=7)
        bev.set_ylabel("forward (m)", fontsize=7)
        bev.tick_params(labelsize=7)
        bev.grid(alpha=0.3)
    axes[0, 1].legend(fontsize=7, loc="lower right")
    return _save(fig, path)


def pca_2d(x: np.ndarray) -> np.ndarray:
    x = x - x.mean(axis=0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    return x @ vt[:2].T


def embedding_by_roadblock(h: np.ndarray, roadblocks: list[str], path: Path, title: str) -> Path:
    """PCA of hidden states coloured by roadblock (the paper's Figure 2)."""
    z = pca_2d(h)
    fig, ax = plt.subplots(figsize=(6.5, 5))
    for k, rb in enumerate(sorted(set(roadblocks))):
        at = np.array([r == rb for r in roadblocks])
        ax.scatter(z[at, 0], z[at, 1], s=8, color=plt.cm.tab10(k % 10), label=rb, alpha=0.8)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("PC 1")
    ax.set_ylabel("PC 2")
    ax.legend(fontsize=7, markerscale=2, **OUTSIDE)
    return _save(fig, path)


def embedding_by_label(views: dict[str, list[tuple[str, np.ndarray, np.ndarray]]], path: Path) -> Path:
    """Per roadblock (rows) and view (columns): PCA of hidden states, challenging vs normal (the paper's Figure 5).

    views: view name -> [(roadblock, h (N, d), challenging (N,))].
    """
    names = list(views)
    rbs = [rb for rb, _, _ in views[names[0]]]
    fig, axes = plt.subplots(len(rbs), len(names), figsize=(3.2 * len(names), 2.6 * len(rbs)), squeeze=False)
    for j, name in enumerate(names):
        for i, (rb, h, hard) in enumerate(views[name]):
            ax = axes[i, j]
            z = pca_2d(h)
            ax.scatter(z[~hard, 0], z[~hard, 1], s=7, color="#999999", label="normal")
            ax.scatter(z[hard, 0], z[hard, 1], s=7, color="#d62728", label="challenging")
            ax.set_title(f"{rb}\n{name}", fontsize=7)
            ax.tick_params(labelsize=6)
    axes[0, 0].legend(fontsize=6, loc="upper right")
    return _save(fig, path)
