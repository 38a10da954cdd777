"""Foothold scorer for regular operation (paper §4.3, eq. (14); SPEC §6).

Each cell (i, j) of a leg's 15 x 15 local map (7.5 x 7.5 cm around its nominal foothold) gets

    Q(i, j) = P(K1, K2, K3) + k * K4,     k = 8 per metre, K4 in metres (eq. (5)),

where P is the learned decision surface (``foothold.basis.DecisionSurface``, slippage units).
Cells are excluded when the leg cannot reach them (IK, a boolean mask from
``foothold.robot.reachable_mask``), when Q exceeds a threshold (weak support), or when their
features lie outside the bounds seen in learning (unknown terrain). The foothold is the argmin
of Q over the remaining cells. The threshold applies to the support term P of Q (predicted
slippage): k K4 alone reaches 8 * 0.05 = 0.4 at a map corner, more than the whole range of
slippage means, so a threshold on Q itself would exclude the rim of every map by distance
rather than by weak support. ``assess_local_maps`` is pure jnp, batched over any leading axes
(legs, candidate maps), and runs in the caller's dtype, so a jitted gait may call it in float32;
``Scorer`` wraps it in float64 with input checks and JSON save/load.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from foothold import robot, runs
from foothold.basis import DecisionSurface, Genes, surface_values, within_bounds
from foothold.cells import SUPPORT_BINS, bin_distance

K_DISTANCE = 8.0  # 1/m: the paper's k in eq. (14); K4 in metres
LOCAL_MAP = 15  # cells per side of a local map (7.5 cm at 5 mm)
# /2: features on the foot surface (feature_surface, foot_radius) and the support grid
FORMAT_VERSION = 2
FORMAT_NAME = "foothold.scorer"

# Per-cell verdicts; the lowest code that applies is reported.
EXCLUSION = {"ok": 0, "unreachable": 1, "unknown": 2, "weak": 3}


class ScorerFormatError(ValueError):
    """A scorer file is malformed, of another format or version, or doesn't fit the query."""


FEATURES = ("k1", "k2", "k3")  # the inputs a decision surface may take (K4 enters Q apart)


def check_features(names) -> tuple[str, ...]:
    """A non-empty subset of K1..K3 names, or ScorerFormatError."""
    names = tuple(names)
    if not names or not set(names) <= set(FEATURES) or len(set(names)) != len(names):
        raise ScorerFormatError(f"features must be distinct names among {FEATURES}, got {names}")
    return names


class Support(NamedTuple):
    """Where learning saw data: the pf grid (``edges`` per feature) and, per bin, the Chebyshev
    distance in bins to the nearest populated one (``distance``, flattened C-order; capped)."""

    edges: tuple[np.ndarray, ...]  # per feature, bins + 1 edges (regular)
    shape: tuple[int, ...]  # bins per feature
    distance: np.ndarray  # (prod(shape),) int32
    occupied: np.ndarray  # (k, d) int, the populated bins (what the file keeps)

    @property
    def low(self) -> np.ndarray:
        return np.array([e[0] for e in self.edges])

    @property
    def width(self) -> np.ndarray:
        return np.array([(e[-1] - e[0]) / (len(e) - 1) for e in self.edges])

    @classmethod
    def from_bins(cls, edges, occupied, cap: int = 16) -> "Support":
        edges = [np.asarray(e, np.float64) for e in edges]
        shape = tuple(len(e) - 1 for e in edges)
        occupied = np.asarray(occupied, np.int64).reshape(-1, len(shape))
        if occupied.size == 0 or any(n < 1 for n in shape):
            raise ScorerFormatError("a support grid needs bins and at least one populated bin")
        if ((occupied < 0) | (occupied >= np.array(shape))).any():
            raise ScorerFormatError("populated bins lie outside the support grid")
        for e in edges:
            if not (np.isfinite(e).all() and np.all(np.diff(e) > 0)):
                raise ScorerFormatError("support grid edges must be finite and increasing")
        distance = bin_distance(shape, occupied, cap)
        return cls(tuple(edges), shape, distance.ravel(), occupied)

    def arrays(self, dtype=jnp.float32) -> tuple:
        """(low, width, shape, distance) as jnp arrays: the ``support`` of assess_local_maps."""
        return (jnp.asarray(self.low, dtype), jnp.asarray(self.width, dtype),
                jnp.asarray(self.shape, jnp.int32), jnp.asarray(self.distance, jnp.int32))


def support_distance(support: tuple, features):
    """Bins (Chebyshev) from features (..., d) to the nearest populated bin of learning; a large
    number outside the grid. Pure jnp (the gait calls it inside jit)."""
    low, width, shape, distance = support
    index = jnp.floor((features - low) / width).astype(jnp.int32)
    index = jnp.where(index == shape, shape - 1, index)  # the upper edge belongs to the last bin
    outside = jnp.any((index < 0) | (index >= shape), axis=-1)
    strides = jnp.concatenate([jnp.cumprod(shape[::-1])[::-1][1:], jnp.ones(1, jnp.int32)])
    flat = jnp.sum(jnp.clip(index, 0, shape - 1) * strides, axis=-1)
    return jnp.where(outside, jnp.iinfo(jnp.int32).max, distance[flat])


class Assessment(NamedTuple):
    q: jax.Array  # (..., n, n) Q per cell (inf where P is undefined)
    verdict: jax.Array  # (..., n, n) int8, EXCLUSION codes
    best_rc: jax.Array  # (..., 2) int32 (row, col) of the chosen foothold in the local map
    best_q: jax.Array  # (...,) Q there (inf when no cell is admissible)
    found: jax.Array  # (...,) bool: some cell was admissible


def assess_local_maps(surface: tuple, features, k4, reachable, *, k: float, q_threshold: float,
                      tolerance: float = 0.0, support: tuple | None = None,
                      support_bins: int = SUPPORT_BINS) -> Assessment:
    """Q, exclusions and argmin for local maps. ``surface`` = (genes, coef, low, high) arrays;
    ``features`` (..., n, n, d) with K1, K2 in m and K3 in rad; ``k4`` (..., n, n) in m;
    ``reachable`` (..., n, n) bool. Broadcasts k4 / reachable over the leading axes. A cell is
    unknown outside the learned bounds and, with ``support`` (``Support.arrays()``), when its K
    lies more than ``support_bins`` bins from every populated bin of learning."""
    genes, coef, low, high = surface
    batch = features.shape[:-3]
    n_rows, n_cols = features.shape[-3:-1]
    p = surface_values(genes, coef, low, high, features)
    q = p + k * k4
    inside = within_bounds(features, low, high, tolerance)
    if support is not None:
        inside = inside & (support_distance(support, features) <= support_bins)
    finite = jnp.isfinite(q) & jnp.all(jnp.isfinite(features), axis=-1)
    reachable = jnp.broadcast_to(reachable, q.shape)
    verdict = jnp.where(
        ~reachable, EXCLUSION["unreachable"],
        jnp.where(~(inside & finite), EXCLUSION["unknown"],
                  jnp.where(p > q_threshold, EXCLUSION["weak"], EXCLUSION["ok"])),
    ).astype(jnp.int8)
    q = jnp.where(finite, q, jnp.inf)
    candidates = jnp.where(verdict == EXCLUSION["ok"], q, jnp.inf).reshape(*batch, n_rows * n_cols)
    best = jnp.argmin(candidates, axis=-1)
    best_q = jnp.min(candidates, axis=-1)
    best_rc = jnp.stack([best // n_cols, best % n_cols], axis=-1).astype(jnp.int32)
    return Assessment(q, verdict, best_rc, best_q, jnp.isfinite(best_q))


@functools.partial(jax.jit, static_argnames="support_bins")
def _assess_jit(surface, features, k4, reachable, k, q_threshold, tolerance, support, support_bins):
    return assess_local_maps(surface, features, k4, reachable, k=k, q_threshold=q_threshold,
                             tolerance=tolerance, support=support, support_bins=support_bins)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ScorerConfig:
    k: float = K_DISTANCE  # 1/m
    q_threshold: float = np.inf  # P (the support part of Q) above this: weak foothold, excluded
    bounds_tolerance: float = 0.0  # share of each feature's learned range allowed outside it
    support_bins: int = SUPPORT_BINS  # bins a cell's K may lie from the nearest populated one

    def __post_init__(self):
        from foothold.bounds import check_float

        check_float(self.k, "k", error=ScorerFormatError, low=0.0, high=1e6)
        # +inf (no weak-cell exclusion) is a setting; NaN would switch the exclusion off unseen
        check_float(self.q_threshold, "q_threshold", error=ScorerFormatError, allow_inf=True)
        check_float(self.bounds_tolerance, "bounds_tolerance", error=ScorerFormatError, low=0.0, high=1.0)
        if int(self.support_bins) != self.support_bins or not 0 <= self.support_bins <= 64:
            raise ScorerFormatError(f"support_bins must be an integer in [0, 64], got {self.support_bins}")


@dataclasses.dataclass(frozen=True, eq=False)
class Scorer:
    """A decision surface plus the constants of eq. (14) and the exclusion rules."""

    surface: DecisionSurface
    config: ScorerConfig = ScorerConfig()
    features: tuple[str, ...] = FEATURES
    support: Support | None = None  # where learning saw data (None: the bounds alone)
    feature_surface: str = "foot"  # K1..K3 on the foot surface or on the terrain (features.SURFACES)
    foot_radius: float = robot.FOOT_RADIUS  # m, of the foot surface

    def __post_init__(self):
        from foothold.features import SURFACES

        if len(self.features) != self.surface.n_features:
            raise ScorerFormatError(f"features {self.features} do not match the surface's "
                                    f"{self.surface.n_features} inputs")
        check_features(self.features)
        if self.feature_surface not in SURFACES:
            raise ScorerFormatError(f"feature_surface must be one of {SURFACES}, got {self.feature_surface!r}")
        if not (np.isfinite(self.foot_radius) and 0 < self.foot_radius <= 0.05):
            raise ScorerFormatError(f"foot_radius must be in (0, 0.05] m, got {self.foot_radius}")
        if self.support is not None and len(self.support.shape) != self.surface.n_features:
            raise ScorerFormatError("the support grid has another number of features than the surface")

    def _surface_arrays(self):
        """float64 device copies of the surface, made once (call inside enable_x64)."""
        cached = self.__dict__.get("_arrays")
        if cached is None:
            s = self.surface
            cached = (Genes(*(jnp.asarray(x) for x in s.genes)), jnp.asarray(s.coef),
                      jnp.asarray(s.bounds.low), jnp.asarray(s.bounds.high))
            object.__setattr__(self, "_arrays", cached)
        return cached

    def surface_arrays(self, dtype=jnp.float32) -> tuple:
        """(genes, coef, low, high) as jnp arrays of ``dtype``: the ``surface`` argument of
        ``assess_local_maps`` for a jitted caller (the gait runs in float32 beside MJX)."""
        s = self.surface
        cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        genes = Genes(jnp.asarray(s.genes.kind, jnp.int32), cast(s.genes.a), cast(s.genes.b))
        return genes, cast(s.coef), cast(s.bounds.low), cast(s.bounds.high)

    @property
    def feature_columns(self) -> tuple[int, ...]:
        """Columns of a (..., 3) K1..K3 array that this scorer reads."""
        return tuple(FEATURES.index(name) for name in self.features)

    def select(self, K123, k4, reachable=None) -> Assessment:
        """Assesses local maps: ``K123`` (..., n, n, 3) holds K1, K2, K3 (the scorer picks the
        ones it was trained on), ``k4`` (n, n) or (..., n, n) m, ``reachable`` bool or None."""
        K123 = np.asarray(K123, dtype=np.float64)
        if K123.ndim < 3 or K123.shape[-1] != 3:
            raise ScorerFormatError(f"local maps must be (..., n, n, 3) of K1..K3, got {K123.shape}")
        k4 = np.asarray(k4, dtype=np.float64)
        reachable = np.ones(K123.shape[:-1], bool) if reachable is None else np.asarray(reachable, bool)
        try:
            np.broadcast_shapes(k4.shape, K123.shape[:-1], reachable.shape)
        except ValueError as exc:
            raise ScorerFormatError(f"k4 {k4.shape} / reachable {reachable.shape} do not fit "
                                    f"maps {K123.shape[:-1]}") from exc
        columns = list(self.feature_columns)
        with jax.enable_x64(True):
            support = None if self.support is None else self.support.arrays(jnp.float64)
            out = _assess_jit(self._surface_arrays(), jnp.asarray(K123[..., columns]), jnp.asarray(k4),
                              jnp.asarray(reachable), self.config.k, float(self.config.q_threshold),
                              self.config.bounds_tolerance, support, int(self.config.support_bins))
            return Assessment(*(np.asarray(x) for x in out))

    def heights_for_features(self, z, cell: float):
        """The surface this scorer's K1..K3 are computed on, for a terrain grid ``z``."""
        from foothold.features import feature_surface

        return feature_surface(z, cell, self.feature_surface, self.foot_radius)

    # --- files ---------------------------------------------------------------------------

    def to_dict(self) -> dict:
        return {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "features": list(self.features),
            "k": self.config.k,
            "k_unit": "1/m (K4 in m)",
            "q_threshold": None if np.isinf(self.config.q_threshold) else self.config.q_threshold,
            "bounds_tolerance": self.config.bounds_tolerance,
            "support_bins": int(self.config.support_bins),
            "feature_surface": self.feature_surface,
            "foot_radius": self.foot_radius,
            "support": None if self.support is None else {
                "edges": [e.tolist() for e in self.support.edges],
                "occupied": self.support.occupied.tolist()},
            "surface": self.surface.to_dict(),
        }

    def save(self, path: str | os.PathLike) -> None:
        runs.atomic_write_json(path, self.to_dict())

    @classmethod
    def from_dict(cls, obj) -> "Scorer":
        if not isinstance(obj, dict) or obj.get("format") != FORMAT_NAME:
            raise ScorerFormatError(f"not a {FORMAT_NAME} file")
        if obj.get("format_version") != FORMAT_VERSION:
            raise ScorerFormatError(f"scorer format version {obj.get('format_version')!r} is not "
                                    f"supported (this code reads version {FORMAT_VERSION})")
        try:
            threshold = obj.get("q_threshold")
            config = ScorerConfig(
                k=float(obj["k"]),
                q_threshold=np.inf if threshold is None else float(threshold),
                bounds_tolerance=float(obj.get("bounds_tolerance", 0.0)),
                support_bins=int(obj.get("support_bins", SUPPORT_BINS)),
            )
            surface = DecisionSurface.from_dict(obj["surface"])
            grid = obj.get("support")
            support = None if grid is None else Support.from_bins(grid["edges"], grid["occupied"])
            return cls(surface, config, tuple(str(f) for f in obj["features"]), support,
                       str(obj["feature_surface"]), float(obj["foot_radius"]))
        except (KeyError, TypeError, ValueError, OverflowError) as exc:  # Overflow: float(10**400)
            if isinstance(exc, ScorerFormatError):
                raise
            raise ScorerFormatError(f"malformed scorer: {type(exc).__name__}: {exc}") from exc

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Scorer":
        path = Path(path)
        try:
            obj = json.loads(path.read_text())
        except FileNotFoundError:
            raise
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ScorerFormatError(f"{path}: not readable JSON ({exc})") from exc
        try:
            return cls.from_dict(obj)
        except ScorerFormatError as exc:
            raise ScorerFormatError(f"{path}: {exc}") from exc


# --- local maps from a terrain -----------------------------------------------------------------


def local_maps(z, cell: float, centers_rc, f, *, size: int = LOCAL_MAP):
    """K1..K3 local maps (L, size, size, 3) around cells ``centers_rc`` (L, 2) = (row, col) of
    grid ``z`` (m; the surface the scorer's features are computed on, see
    ``Scorer.heights_for_features``), with one foot-movement vector per map ``f`` (L, 3) (world
    frame, m), plus K4 (size, size) m. Cells near the border see it edge-padded (as in
    ``foothold.features``), so K1..K3 equal those of the full map."""
    from foothold import features
    from foothold.terrain import validate_cell, validate_heights

    z = validate_heights(z)
    cell = validate_cell(cell)
    centers = np.asarray(centers_rc)
    if centers.ndim != 2 or centers.shape[1] != 2 or not np.issubdtype(centers.dtype, np.integer):
        raise ScorerFormatError(f"centers_rc must be (L, 2) integer (row, col), got {centers.shape}")
    f = np.asarray(f, dtype=np.float32)
    if f.shape != (len(centers), 3) or not np.isfinite(f).all() or (np.abs(f).sum(axis=1) == 0).any():
        raise ScorerFormatError(f"f must be ({len(centers)}, 3) finite non-zero vectors, got {f.shape}")
    if ((centers < 0) | (centers >= np.array(z.shape))).any():
        raise ScorerFormatError("local map centres must lie on the terrain grid")
    if size < 1 or size % 2 == 0:
        raise ScorerFormatError(f"local map size must be odd and positive, got {size}")
    K = window_features(jnp.asarray(z, jnp.float32), cell, jnp.asarray(centers, jnp.int32),
                        jnp.asarray(f), size)
    k4 = np.asarray(features.k4_map((size, size), cell, (size // 2, size // 2)))
    return np.asarray(K), k4


def window_rc(center_rc, size: int = LOCAL_MAP):
    """(..., size, size, 2) grid cells of the local maps centred on ``center_rc`` (..., 2)."""
    offsets = jnp.arange(size) - size // 2
    rows = center_rc[..., 0, None, None] + offsets[:, None]
    cols = center_rc[..., 1, None, None] + offsets[None, :]
    return jnp.stack(jnp.broadcast_arrays(rows, cols), axis=-1)


def window_features(z, cell: float, center_rc, f, size: int = LOCAL_MAP):
    """K1..K3 (..., size, size, 3) of the local maps of grid ``z`` centred on ``center_rc``
    (..., 2), with movement vectors ``f`` (..., 3). Pure jnp (the gait calls it inside jit);
    cells beyond the grid read its edge cells, as the feature maps' padding does."""
    from foothold import features

    rc = window_rc(center_rc, size)  # (..., size, size, 2)
    ring = jnp.asarray(np.array([(0, 0)] + list(features.RING_OFFSETS)), jnp.int32)
    block = rc[..., None, :] + ring  # (..., size, size, 9, 2)
    rows = jnp.clip(block[..., 0], 0, z.shape[0] - 1)
    cols = jnp.clip(block[..., 1], 0, z.shape[1] - 1)
    f_cells = jnp.broadcast_to(f[..., None, None, :], rc.shape[:-1] + (3,))
    return features.ring_features(z[rows, cols], cell, f_cells)
