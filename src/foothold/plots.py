"""Figures (matplotlib, Agg backend). Never imports jitted code paths at module import time.

Each stage owns its own functions here (targeted edits only); every function takes plain numpy
arrays or dicts of them and writes one image atomically via ``foothold.runs.atomic_savefig``.
"""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from foothold import runs  # noqa: E402

# --- collect: primitive sweep pictures ------------------------------------------------------


def _ok_samples(samples: Mapping[str, np.ndarray]) -> np.ndarray:
    """Mask of usable samples: status ok and finite K1, K2 and slippage."""
    ok = np.asarray(samples["status"]) == 0
    for name in ("k1", "k2", "slippage"):
        ok &= np.isfinite(np.asarray(samples[name]))
    return ok


def slippage_cloud(samples: Mapping[str, np.ndarray], path: str | os.PathLike, *,
                   max_points: int = 30000, seed: int = 0) -> None:
    """Paper Fig. 6: the raw point cloud of slippage over (K1, K2), 3-D and as a coloured map.

    Only ``status == 0`` samples are drawn (the title counts the others); at most ``max_points``
    of them, subsampled with a seeded generator so the picture is reproducible.
    """
    ok = _ok_samples(samples)
    index = np.flatnonzero(ok)
    if index.size > max_points:
        index = np.sort(np.random.default_rng(seed).choice(index, size=max_points, replace=False))
    k1 = np.asarray(samples["k1"])[index] * 1e3  # mm
    k2 = np.asarray(samples["k2"])[index] * 1e3  # mm
    slip = np.asarray(samples["slippage"])[index]
    vmax = float(np.percentile(slip, 99)) if slip.size else 1.0

    fig = plt.figure(figsize=(12, 5.2))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax3.scatter(k1, k2, slip, c=slip, cmap="viridis", vmin=0.0, vmax=vmax, s=2, alpha=0.5,
                linewidths=0)
    ax3.set_xlabel("K1 [mm]")
    ax3.set_ylabel("K2 [mm]")
    ax3.set_zlabel("slippage |dp|/|f|")
    ax3.view_init(elev=22, azim=-60)
    ax2 = fig.add_subplot(1, 2, 2)
    order = np.argsort(slip)  # draw high slippage on top
    sc = ax2.scatter(k1[order], k2[order], c=slip[order], cmap="viridis", vmin=0.0, vmax=vmax,
                     s=3, linewidths=0)
    ax2.set_xlabel("K1 [mm]")
    ax2.set_ylabel("K2 [mm]")
    fig.colorbar(sc, ax=ax2, label="slippage |dp|/|f| (colour clipped at p99)")
    n_other = int(ok.size - ok.sum())
    fig.suptitle(f"Primitive sweep: slippage over (K1, K2), {int(ok.sum())} ok samples"
                 f" (drawn {index.size}; {n_other} not ok / non-finite left out)")
    fig.tight_layout()
    runs.atomic_savefig(fig, path, dpi=120)
    plt.close(fig)


def slippage_by_primitive(samples: Mapping[str, np.ndarray], path: str | os.PathLike, *,
                          kind_names: Sequence[str]) -> None:
    """Box plots of slippage per primitive kind, one box per height (whiskers p5-p95)."""
    ok = _ok_samples(samples)
    kind = np.asarray(samples["kind"])[ok]
    height_cm = np.round(np.asarray(samples["height"])[ok] * 100.0, 1)
    slip = np.asarray(samples["slippage"])[ok]
    heights = np.unique(height_cm)
    colours = plt.cm.plasma(np.linspace(0.1, 0.85, max(len(heights), 1)))

    fig, ax = plt.subplots(figsize=(13, 5))
    width = 0.8 / max(len(heights), 1)
    for j, h in enumerate(heights):
        data, pos = [], []
        for i in range(len(kind_names)):
            sel = slip[(kind == i) & (height_cm == h)]
            if sel.size:
                data.append(sel)
                pos.append(i - 0.4 + (j + 0.5) * width)
        if not data:
            continue
        box = ax.boxplot(data, positions=pos, widths=width * 0.9, whis=(5, 95), showfliers=False,
                         patch_artist=True, manage_ticks=False)
        for patch in box["boxes"]:
            patch.set_facecolor(colours[j])
        for median in box["medians"]:
            median.set_color("black")
        ax.plot([], [], color=colours[j], lw=8, label=f"{h:g} cm")
    ax.set_xticks(range(len(kind_names)), list(kind_names))
    ax.set_xlim(-0.6, len(kind_names) - 0.4)
    ax.set_ylabel("slippage |dp|/|f|")
    ax.set_title(f"Slippage by primitive and height ({slip.size} ok samples; boxes p25-p75, whiskers p5-p95)")
    ax.legend(title="height", ncols=len(heights), loc="upper right", fontsize="small")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    runs.atomic_savefig(fig, path, dpi=120)
    plt.close(fig)
