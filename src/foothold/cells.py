"""Cell means: a sample cloud reduced to the pf points of learning (paper §4.2, Fig. 6).

Learning does not fit the raw cloud: the feature space (K1, K2, K3) -- or (K1, K2) -- is divided
into a regular grid, the mean slippage of the samples in each populated cell is placed at the cell
centre, and only these points pf = [pf_1 .. pf_k] are kept (:func:`cell_means`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from foothold.dataset import DatasetError


class CellMeansError(DatasetError):
    """Samples, bins or ranges that give no cell means (shapes, no finite sample, empty grid)."""


class PfPoints(NamedTuple):
    """Cell means of a sample cloud (paper §4.2).

    ``centers[i]`` is the centre of populated cell ``i`` in feature units (K1, K2 in m, K3 in
    rad); ``mean[i]`` the mean slippage of its samples; ``count[i]`` how many samples it holds;
    ``index[i, j]`` the cell's bin along feature ``j``; ``edges[j]`` the ``bins_j + 1`` bin
    edges of feature ``j``.
    """

    centers: np.ndarray  # (k, d) float64
    mean: np.ndarray  # (k,) float64
    count: np.ndarray  # (k,) int64
    index: np.ndarray  # (k, d) int64
    edges: tuple[np.ndarray, ...]  # d arrays of bins_j + 1 edges

    @property
    def levels(self) -> tuple[np.ndarray, ...]:
        """Bin centres per feature: the only values each feature takes among the pf points."""
        return tuple(0.5 * (e[:-1] + e[1:]) for e in self.edges)


def _as_bins(bins: int | Sequence[int], d: int) -> tuple[int, ...]:
    per_feature = (bins,) * d if np.isscalar(bins) else tuple(bins)
    if len(per_feature) != d:
        raise CellMeansError(f"bins: need one count per feature ({d}), got {len(per_feature)}")
    out = []
    for b in per_feature:
        if int(b) != b or int(b) < 1:
            raise CellMeansError(f"bins must be positive integers, got {per_feature}")
        out.append(int(b))
    return tuple(out)


def cell_means(
    K: np.ndarray,
    r: np.ndarray,
    *,
    bins: int | Sequence[int] = 12,
    ranges: Sequence[tuple[float, float]] | None = None,
    min_count: int = 3,
) -> PfPoints:
    """Means of ``r`` over a regular grid of the feature space (paper §4.2, Fig. 6).

    ``K``: (N, d) features of the samples, ``r``: (N,) their slippage. ``ranges``: per-feature
    (low, high) of the grid; by default the finite data range. Samples with non-finite values
    or outside ``ranges`` are ignored; cells with fewer than ``min_count`` samples are dropped.
    The upper edge is inclusive so the largest sample lands in the last cell.
    """
    K = np.asarray(K, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    if K.ndim != 2 or K.shape[1] < 1:
        raise CellMeansError(f"K must be (N, d) with d >= 1, got shape {K.shape}")
    if r.shape != (K.shape[0],):
        raise CellMeansError(f"r must be (N,) = ({K.shape[0]},), got shape {r.shape}")
    if int(min_count) != min_count or min_count < 1:
        raise CellMeansError(f"min_count must be a positive integer, got {min_count}")
    d = K.shape[1]
    n_bins = _as_bins(bins, d)

    finite = np.isfinite(K).all(axis=1) & np.isfinite(r)
    if not finite.any():
        raise CellMeansError("no sample has finite features and slippage")
    if ranges is None:
        lo, hi = K[finite].min(axis=0), K[finite].max(axis=0)
    else:
        ranges_arr = np.asarray(ranges, dtype=np.float64)
        if ranges_arr.shape != (d, 2) or not np.isfinite(ranges_arr).all():
            raise CellMeansError(f"ranges must be {d} finite (low, high) pairs, got {ranges!r}")
        lo, hi = ranges_arr[:, 0], ranges_arr[:, 1]
        if (hi < lo).any():
            raise CellMeansError(f"ranges need low <= high, got {ranges!r}")
    # A feature that never varies still gets a cell of non-zero width around its value.
    flat = hi - lo <= 0
    lo, hi = np.where(flat, lo - 0.5, lo), np.where(flat, hi + 0.5, hi)
    edges = tuple(np.linspace(lo[j], hi[j], n_bins[j] + 1) for j in range(d))

    inside = finite & ((K >= lo) & (K <= hi)).all(axis=1)
    K_in, r_in = K[inside], r[inside]
    width = (hi - lo) / np.asarray(n_bins)
    index = np.floor((K_in - lo) / width).astype(np.int64)
    index = np.clip(index, 0, np.asarray(n_bins) - 1)  # K == high falls in the last cell

    flat_index = np.ravel_multi_index(index.T, n_bins) if len(K_in) else np.zeros(0, np.int64)
    cells, inverse, count = np.unique(flat_index, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=r_in, minlength=len(cells))
    keep = count >= min_count
    if not keep.any():
        raise CellMeansError(
            f"no cell holds >= {min_count} samples ({int(inside.sum())} usable samples, "
            f"bins {n_bins}); use fewer bins or a smaller min_count"
        )
    cell_index = np.stack(np.unravel_index(cells[keep], n_bins), axis=1).astype(np.int64)
    centers = np.stack(
        [0.5 * (edges[j][cell_index[:, j]] + edges[j][cell_index[:, j] + 1]) for j in range(d)],
        axis=1,
    )
    return PfPoints(
        centers=centers,
        mean=sums[keep] / count[keep],
        count=count[keep].astype(np.int64),
        index=cell_index,
        edges=edges,
    )


# A K may lie this many bins (Chebyshev) from the nearest populated bin of the pf grid and still
# count as seen in learning: P is fitted to the cell means at bin centres, so within one bin of
# them it interpolates between fitted points; two bins out it extrapolates over a bin it never saw.
SUPPORT_BINS = 1


def bin_distance(shape: tuple[int, ...], occupied: np.ndarray, cap: int = 16) -> np.ndarray:
    """Per bin of a grid of ``shape``, the Chebyshev distance in bins (capped at ``cap``) to the
    nearest of the ``occupied`` bins (k, d): where learning saw data, and how far from it."""
    occupied = np.asarray(occupied, np.int64).reshape(-1, len(shape))
    distance = np.full(shape, cap, np.int32)
    reached = np.zeros(shape, bool)
    reached[tuple(occupied.T)] = True
    distance[reached] = 0
    for step in range(1, cap):  # Chebyshev dilation, one ring of bins per step
        grown = reached.copy()
        for axis in range(len(shape)):
            for shift in (1, -1):
                moved = np.roll(grown, shift, axis=axis)
                edge = [slice(None)] * len(shape)
                edge[axis] = 0 if shift == 1 else -1
                moved[tuple(edge)] = False
                grown |= moved
        distance[grown & ~reached] = step
        reached = grown
    return distance
