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
import json
import os
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from foothold import runs
from foothold.basis import DecisionSurface, Genes, surface_values, within_bounds

K_DISTANCE = 8.0  # 1/m: the paper's k in eq. (14); K4 in metres
LOCAL_MAP = 15  # cells per side of a local map (7.5 cm at 5 mm)
FORMAT_VERSION = 1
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


class Assessment(NamedTuple):
    q: jax.Array  # (..., n, n) Q per cell (inf where P is undefined)
    verdict: jax.Array  # (..., n, n) int8, EXCLUSION codes
    best_rc: jax.Array  # (..., 2) int32 (row, col) of the chosen foothold in the local map
    best_q: jax.Array  # (...,) Q there (inf when no cell is admissible)
    found: jax.Array  # (...,) bool: some cell was admissible


def assess_local_maps(surface: tuple, features, k4, reachable, *, k: float, q_threshold: float,
                      tolerance: float = 0.0) -> Assessment:
    """Q, exclusions and argmin for local maps. ``surface`` = (genes, coef, low, high) arrays;
    ``features`` (..., n, n, d) with K1, K2 in m and K3 in rad; ``k4`` (..., n, n) in m;
    ``reachable`` (..., n, n) bool. Broadcasts k4 / reachable over the leading axes."""
    genes, coef, low, high = surface
    batch = features.shape[:-3]
    n_rows, n_cols = features.shape[-3:-1]
    p = surface_values(genes, coef, low, high, features)
    q = p + k * k4
    inside = within_bounds(features, low, high, tolerance)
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


@jax.jit
def _assess_jit(surface, features, k4, reachable, k, q_threshold, tolerance):
    return assess_local_maps(surface, features, k4, reachable, k=k, q_threshold=q_threshold,
                             tolerance=tolerance)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ScorerConfig:
    k: float = K_DISTANCE  # 1/m
    q_threshold: float = np.inf  # P (the support part of Q) above this: weak foothold, excluded
    bounds_tolerance: float = 0.0  # share of each feature's learned range allowed outside it

    def __post_init__(self):
        from foothold.bounds import check_float

        check_float(self.k, "k", error=ScorerFormatError, low=0.0, high=1e6)
        # +inf (no weak-cell exclusion) is a setting; NaN would switch the exclusion off unseen
        check_float(self.q_threshold, "q_threshold", error=ScorerFormatError, allow_inf=True)
        check_float(self.bounds_tolerance, "bounds_tolerance", error=ScorerFormatError, low=0.0, high=1.0)


@dataclasses.dataclass(frozen=True, eq=False)
class Scorer:
    """A decision surface plus the constants of eq. (14) and the exclusion rules."""

    surface: DecisionSurface
    config: ScorerConfig = ScorerConfig()
    features: tuple[str, ...] = FEATURES

    def __post_init__(self):
        if len(self.features) != self.surface.n_features:
            raise ScorerFormatError(f"features {self.features} do not match the surface's "
                                    f"{self.surface.n_features} inputs")
        check_features(self.features)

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
            out = _assess_jit(self._surface_arrays(), jnp.asarray(K123[..., columns]), jnp.asarray(k4),
                              jnp.asarray(reachable), self.config.k, float(self.config.q_threshold),
                              self.config.bounds_tolerance)
            return Assessment(*(np.asarray(x) for x in out))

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
            )
            surface = DecisionSurface.from_dict(obj["surface"])
            return cls(surface, config, tuple(str(f) for f in obj["features"]))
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
    grid ``z`` (m), with one foot-movement vector per map ``f`` (L, 3) (world frame, m), plus
    K4 (size, size) m. Each window is cut with a one-cell margin from the edge-padded terrain,
    so K1..K3 equal those of the full map (same padding as ``foothold.features``)."""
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
    half = size // 2 + 1  # window half-size with the one-cell margin
    padded = np.pad(z, half, mode="edge")
    windows = np.stack([padded[r: r + 2 * half + 1, c: c + 2 * half + 1] for r, c in centers])
    maps = jax.vmap(features.feature_maps, in_axes=(0, None, 0))(jnp.asarray(windows), cell, jnp.asarray(f))
    K = np.stack([np.asarray(m)[:, 1:-1, 1:-1] for m in maps], axis=-1)
    k4 = np.asarray(features.k4_map((size, size), cell, (size // 2, size // 2)))
    return K, k4
