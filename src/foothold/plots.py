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
from foothold.status import STATUS  # noqa: E402

# --- terrain: height maps, K1-K3 maps, primitive gallery -----------------------------------


def _terrain_extent_cm(terrain) -> tuple[float, float, float, float]:
    """imshow extent (cm) with cell centres at the pixel centres; origin="lower" puts row 0
    (smallest y) at the bottom, as seen from above with +y up."""
    x0, x1, y0, y1 = terrain.extent
    half = terrain.cell / 2
    return tuple(100 * v for v in (x0 - half, x1 + half, y0 - half, y1 + half))


def terrain_map(terrain, path: str | os.PathLike, *, title: str | None = None) -> None:
    """Height map (cm) of a terrain, seen from above (+x right, +y up), with hill shading."""
    from matplotlib.colors import LightSource

    z_cm = np.asarray(terrain.z, dtype=np.float64) * 100
    fig, ax = plt.subplots(figsize=(7.5, 6.2))
    shade = LightSource(azdeg=315, altdeg=35).shade(
        z_cm, cmap=plt.cm.terrain, vert_exag=100 * terrain.cell / max(np.ptp(z_cm), 1e-9) * 40,
        blend_mode="soft", vmin=z_cm.min(), vmax=z_cm.max())
    ax.imshow(shade, origin="lower", extent=_terrain_extent_cm(terrain), interpolation="nearest")
    mappable = plt.cm.ScalarMappable(cmap=plt.cm.terrain,
                                     norm=plt.Normalize(z_cm.min(), z_cm.max()))
    fig.colorbar(mappable, ax=ax, label="height z [cm]")
    ax.set_xlabel("x [cm]")
    ax.set_ylabel("y [cm]")
    rows, cols = terrain.shape
    ax.set_title(title or f"terrain {rows} x {cols} cells of {terrain.cell * 1e3:g} mm, "
                          f"z in [{z_cm.min():.2f}, {z_cm.max():.2f}] cm")
    fig.tight_layout()
    runs.atomic_savefig(fig, path, dpi=130)
    plt.close(fig)


def feature_map_figure(terrain, maps: Mapping[str, np.ndarray], f, path: str | os.PathLike) -> None:
    """K1, K2 (mm) and K3 (deg) maps side by side; K1 and K3 on diverging scales centred on 0
    and on 90 deg (flat ground)."""
    from matplotlib.colors import TwoSlopeNorm

    extent = _terrain_extent_cm(terrain)
    k1 = np.asarray(maps["k1"]) * 1e3
    k2 = np.asarray(maps["k2"]) * 1e3
    k3 = np.rad2deg(np.asarray(maps["k3"]))
    fig, axes = plt.subplots(1, 3, figsize=(18, 5.6))
    lim = max(float(np.percentile(np.abs(k1), 99.5)), 1e-6)
    panels = [
        (k1, "K1 = sum (z_ij - z_nb) [mm] (+ top edges, - holes)", "RdBu_r", -lim, lim),
        (k2, "K2 = sum |z_ij - z_nb| [mm]", "magma", 0.0, max(float(np.percentile(k2, 99.5)), 1e-6)),
        (k3, "K3 = angle(f, n) [deg] (90 flat; > 90 surface faces f)", "coolwarm",
         float(min(k3.min(), 90 - 1e-3)), float(max(k3.max(), 90 + 1e-3))),
    ]
    for ax, (data, name, cmap, lo, hi) in zip(axes, panels):
        centre = {"RdBu_r": 0.0, "coolwarm": 90.0}.get(cmap)  # white at K1 = 0 and K3 = 90 deg
        norm = (TwoSlopeNorm(vcenter=centre, vmin=lo, vmax=hi) if centre is not None
                else plt.Normalize(lo, hi))
        image = ax.imshow(data, origin="lower", extent=extent, cmap=cmap, norm=norm,
                          interpolation="nearest")
        fig.colorbar(image, ax=ax, shrink=0.85)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("x [cm]")
        ax.set_ylabel("y [cm]")
    fx, fy, fz = (float(v) for v in f)
    fig.suptitle(f"Feature maps (paper eqs. 1-4), foot movement f = ({fx:.3g}, {fy:.3g}, {fz:.3g}); "
                 "K1/K2 colours clipped at p99.5")
    if np.hypot(fx, fy) > 0:  # draw f's horizontal direction on the K3 panel
        x0, x1, y0, y1 = extent
        length = 0.12 * min(x1 - x0, y1 - y0)
        scale = length / np.hypot(fx, fy)
        axes[2].annotate("", xy=(x0 + 0.15 * (x1 - x0) + fx * scale, y0 + 0.15 * (y1 - y0) + fy * scale),
                         xytext=(x0 + 0.15 * (x1 - x0), y0 + 0.15 * (y1 - y0)),
                         arrowprops=dict(arrowstyle="->", color="black", lw=2))
    fig.tight_layout()
    runs.atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


def primitive_gallery(path: str | os.PathLike, *, height: float = 0.03, rotation_deg: int = 0,
                      cell: float = 0.005) -> None:
    """The seven ground primitives (paper Fig. 5) as 3-D surfaces, one variant each."""
    from foothold.terrain import PRIMITIVES, primitive, validate_primitive

    runs.check_out_file(path, (".png",))
    validate_primitive(PRIMITIVES[0], height, rotation_deg)  # before anything is drawn
    fig = plt.figure(figsize=(17, 5.0))
    for i, kind in enumerate(PRIMITIVES):
        z = primitive(kind, height, rotation_deg, cell=cell) * 100  # cm
        n = z.shape[0]
        coords = (np.arange(n) - n // 2) * cell * 100
        x, y = np.meshgrid(coords, coords)
        ax = fig.add_subplot(2, 7, i + 1, projection="3d")
        ax.plot_surface(x, y, z, cmap="terrain", vmin=-4, vmax=4, linewidth=0.2, edgecolor="k",
                        rstride=1, cstride=1)
        ax.set_zlim(-4.5, 4.5)
        ax.set_title(kind)
        ax.view_init(elev=28, azim=-60)
        ax.tick_params(labelsize=6)
        ax2 = fig.add_subplot(2, 7, 8 + i)
        ax2.imshow(z, origin="lower", cmap="terrain", vmin=-4, vmax=4,
                   extent=(coords[0] - 0.25, coords[-1] + 0.25, coords[0] - 0.25, coords[-1] + 0.25))
        ax2.plot(0, 0, "k+", ms=10)  # the foothold: the centre cell
        ax2.set_xlabel("x [cm]", fontsize=7)
        ax2.tick_params(labelsize=6)
    fig.suptitle(f"Ground primitives at {height * 100:g} cm, rotation {rotation_deg} deg "
                 f"(patch {n} x {n} cells of {cell * 1e3:g} mm; + = foothold)")
    fig.tight_layout()
    runs.atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


# --- collect: primitive sweep pictures ------------------------------------------------------


def _ok_samples(samples: Mapping[str, np.ndarray]) -> np.ndarray:
    """Mask of usable samples: status ok and finite K1, K2 and slippage."""
    ok = np.asarray(samples["status"]) == STATUS["ok"]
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
    size = 2.0 if slip.size > 5000 else 8.0  # points, so small sweeps stay visible

    fig = plt.figure(figsize=(12, 5.2))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax3.scatter(k1, k2, slip, c=slip, cmap="viridis", vmin=0.0, vmax=vmax, s=size, alpha=0.6,
                linewidths=0)
    ax3.set_xlabel("K1 [mm]")
    ax3.set_ylabel("K2 [mm]")
    ax3.set_zlabel("slippage |dp|/|f|")
    ax3.view_init(elev=22, azim=-60)
    ax2 = fig.add_subplot(1, 2, 2)
    # Many samples share (K1, K2) exactly (primitives are few shapes), so single points hide
    # each other; the mean per hexagon shows what the cloud says (the filtration idea of §4.2).
    # All ok samples here (the subsample only keeps the 3-D scatter light).
    sc = ax2.hexbin(np.asarray(samples["k1"])[ok] * 1e3, np.asarray(samples["k2"])[ok] * 1e3,
                    C=np.asarray(samples["slippage"])[ok], reduce_C_function=np.mean, gridsize=45, mincnt=1,
                    cmap="viridis", vmin=0.0, vmax=vmax, linewidths=0.2)
    ax2.set_xlabel("K1 [mm]")
    ax2.set_ylabel("K2 [mm]")
    ax2.set_title("mean slippage per hexagon", fontsize=10)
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


# --- learning: decision surface (Fig. 7) and local-map assessment (Fig. 8) -------------------


def decision_surface_figure(surface, pf, path: str | os.PathLike, *, fixed=None,
                            resolution: int = 40) -> None:
    """Paper Fig. 7: the learned P over (K1, K2) with its pf points. ``surface`` has
    ``predict(K)`` and ``bounds``; ``pf`` is a ``foothold.cells.PfPoints``. Features past K2
    are held at ``fixed`` (default: their median over the pf points); pf points are drawn at
    their own K1, K2 whatever their K3; the infeasible region K2 < |K1| is left blank."""
    low, high = np.asarray(surface.bounds.low), np.asarray(surface.bounds.high)
    d = len(low)
    centers = np.asarray(pf.centers)
    fixed = np.median(centers[:, 2:], axis=0) if fixed is None else np.atleast_1d(fixed)
    g1 = np.linspace(low[0], high[0], resolution)
    g2 = np.linspace(low[1], high[1], resolution) if d > 1 else np.zeros(1)
    k1, k2 = np.meshgrid(g1, g2)
    grid = np.stack([k1, k2][:d] + [np.full_like(k1, v) for v in fixed[: max(d - 2, 0)]], axis=-1)
    q = surface.predict(grid)
    if d > 1:
        # |K1| <= K2 by eqs. (1)-(2) (|sum dz| <= sum |dz|): the rest of the rectangle never
        # occurs on a terrain and would only show the polynomial's extrapolation.
        q = np.where(k2 >= np.abs(k1) - 1e-12, q, np.nan)

    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(projection="3d")
    ax.plot_surface(k1, k2, q, cmap="viridis", alpha=0.6, linewidth=0, antialiased=True)
    k2_points = centers[:, 1] if d > 1 else np.zeros(len(centers))
    ax.scatter(centers[:, 0], k2_points, pf.mean, c="crimson", s=8, depthshade=False,
               label=f"pf points ({len(pf.mean)})")
    ax.set_xlabel("K1 [m]")
    ax.set_ylabel("K2 [m]")
    ax.set_zlabel("P (slippage)")
    extra = "" if d < 3 else f", K3 = {fixed[0]:.2f} rad"
    ax.set_title(f"Decision surface (m = {len(surface.coef) - 1}{extra})")
    ax.legend(loc="upper left")
    fig.tight_layout()
    runs.atomic_savefig(fig, path, dpi=120)
    plt.close(fig)


def local_map_assessment(heights, cell: float, q, verdict, best_rc, path: str | os.PathLike, *,
                         names: Sequence[str] = ("ok", "unreachable", "unknown", "weak")) -> None:
    """Paper Fig. 8: a local map's terrain (surface, cm) with each cell's Q as a bar (shorter
    = better foothold), excluded cells marked by reason and the chosen foothold. ``heights``,
    ``q`` and ``verdict`` are (n, n) arrays (row = +y, col = +x); ``best_rc`` (row, col)."""
    heights = np.asarray(heights, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    verdict = np.asarray(verdict)
    n_rows, n_cols = heights.shape
    x = (np.arange(n_cols) - n_cols // 2) * cell * 100
    y = (np.arange(n_rows) - n_rows // 2) * cell * 100
    X, Y = np.meshgrid(x, y)
    Z = heights * 100

    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(projection="3d")
    ax.plot_surface(X, Y, Z, color="0.8", alpha=0.5, linewidth=0)
    ok = verdict == list(names).index("ok")
    finite_q = q[ok & np.isfinite(q)]
    if finite_q.size:
        span = max(np.ptp(finite_q), 1e-9)
        bar = 0.1 + 1.4 * (q - finite_q.min()) / span  # cm of bar per unit of Q, for legibility
        for r, c in zip(*np.nonzero(ok)):
            ax.plot([X[r, c]] * 2, [Y[r, c]] * 2, [Z[r, c], Z[r, c] + bar[r, c]], color="tab:blue", lw=1.5)
    markers = {1: ("x", "black"), 2: ("s", "tab:orange"), 3: ("^", "tab:red")}
    for code, (marker, colour) in markers.items():
        sel = verdict == code
        if sel.any():
            ax.scatter(X[sel], Y[sel], Z[sel], marker=marker, color=colour, s=14, depthshade=False,
                       label=names[code])
    br, bc = int(best_rc[0]), int(best_rc[1])
    if ok.any():
        ax.scatter([X[br, bc]], [Y[br, bc]], [Z[br, bc]], marker="*", color="lime", s=120,
                   edgecolor="black", depthshade=False, label="chosen foothold (min Q)")
    ax.plot([], [], color="tab:blue", label="assessment Q (bar)")
    ax.set_xlabel("x [cm]")
    ax.set_ylabel("y [cm]")
    ax.set_zlabel("z [cm]")
    ax.set_title("Local map assessment")
    ax.legend(loc="upper left", fontsize="small")
    fig.tight_layout()
    runs.atomic_savefig(fig, path, dpi=120)
    plt.close(fig)


def slippage_agreement(reference: np.ndarray, others: Mapping[str, np.ndarray], path: str | os.PathLike, *,
                       reference_name: str = "defaults' MJX", floor: float = 1e-4) -> None:
    """Per-foot slippage of each of ``others`` against ``reference`` (the same feet, 1-D), one
    log-log panel each with the diagonal and the rank correlation; slippage under ``floor`` is
    drawn at it (counted in the panel)."""
    from scipy.stats import spearmanr

    ref = np.asarray(reference, dtype=np.float64)
    n = len(others)
    cols = min(n, 3)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 4.0 * rows), squeeze=False)
    top = max(float(np.max(ref)), *(float(np.max(v)) for v in others.values()), 10 * floor)
    for ax, (name, values) in zip(axes.ravel(), others.items()):
        values = np.asarray(values, dtype=np.float64)
        low = int(np.sum((ref < floor) | (values < floor)))
        ax.scatter(np.maximum(ref, floor), np.maximum(values, floor), s=5, alpha=0.5)
        ax.plot([floor, top], [floor, top], color="0.4", lw=0.8)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlim(floor * 0.8, top * 1.25)
        ax.set_ylim(floor * 0.8, top * 1.25)
        ax.set_xlabel(f"slippage, {reference_name}")
        ax.set_ylabel(f"slippage, {name}")
        ax.set_title(f"{name}\nSpearman {spearmanr(ref, values).statistic:.4f}, {ref.size} feet"
                     + (f" ({low} under {floor:g})" if low else ""), fontsize=9)
        ax.grid(alpha=0.3, which="both")
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    fig.tight_layout()
    runs.atomic_savefig(fig, path, dpi=110)
    plt.close(fig)


# --- walking (paper Fig. 9, Fig. 10) ------------------------------------------------------------

def accumulated_slippage_figure(curves: Mapping[str, np.ndarray], path: str | os.PathLike, *,
                                steps: int) -> None:
    """Fig. 9: accumulated slippage against step, mean and standard deviation over the runs of
    each condition (``curves[c]`` (runs, steps))."""
    fig, ax = plt.subplots(figsize=(7, 4.2))
    x = np.arange(1, steps + 1)
    for name, c in curves.items():
        c = np.asarray(c)
        mean, std = c.mean(axis=0), c.std(axis=0)
        line, = ax.plot(x, mean, label=f"{name} ({mean[-1]:.2f} ± {std[-1]:.2f})")
        ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    ax.set_xlabel("step")
    ax.set_ylabel("sum of slippage (mean over stance feet per step)")
    ax.set_xlim(0, steps)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3)
    ax.set_title("accumulated slippage (mean ± std over runs)")
    fig.tight_layout()
    runs.atomic_savefig(fig, path, dpi=120)
    plt.close(fig)


def trunk_paths_figure(paths: Mapping[str, np.ndarray], desired: np.ndarray, terrain,
                       path: str | os.PathLike) -> None:
    """Fig. 10: the trunk's path (x, y) of every run per condition (``paths[c]`` (runs, T, 2),
    m) over the terrain, with the desired path."""
    fig, ax = plt.subplots(figsize=(6.4, 6))
    extent = [v / 100 for v in _terrain_extent_cm(terrain)]
    ax.imshow(terrain.z * 100, origin="lower", extent=extent, cmap="Greys", alpha=0.55)
    ax.plot(desired[:, 0], desired[:, 1], "k--", lw=1.2, label="desired path")
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (name, xy) in enumerate(paths.items()):
        for r, run in enumerate(np.asarray(xy)):
            ax.plot(run[:, 0], run[:, 1], color=colors[i % len(colors)], lw=1.0,
                    label=name if r == 0 else None)
    ax.plot(*desired[0, :2], "ko", ms=5)
    ax.annotate("start", desired[0, :2], textcoords="offset points", xytext=(5, 5), fontsize=8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title("trunk paths (no feedback of the global position)")
    fig.tight_layout()
    runs.atomic_savefig(fig, path, dpi=120)
    plt.close(fig)
