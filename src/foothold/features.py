"""Foothold features K1..K4 of a terrain grid map (paper §3.2, eqs. (1)-(5); SPEC §3).

For cell (i, j) of a height grid ``z[row, col]`` (metres; row = +y, col = +x, square cells of
``cell`` metres) and its 8 neighbours, taken counter-clockwise from east,

    E, NE, N, NW, W, SW, S, SE   = (drow, dcol) (0,1) (1,1) (1,0) (1,-1) (0,-1) (-1,-1) (-1,0) (-1,1)

* K1 (1) = sum_8 (z_ij - z_nb)   (m): positive on top edges and peaks, negative in holes;
* K2 (2) = sum_8 |z_ij - z_nb|   (m): zero only on flat ground;
* K3 (3)-(4) = alpha = arccos(n . f / |n||f|) (rad), the angle between the foot-movement vector
  ``f`` (world frame) and the normal ``n`` of the part of the surface that f points into: the 5
  consecutive neighbours centred on the neighbour whose direction is nearest to the xy direction
  of f give s_k = p_k - p_ij = (dcol * cell, drow * cell, dz) (m), k = 1..5, and
  n = sum_{k=1..4} s_k x s_{k+1}. Consecutive neighbours turn counter-clockwise by 45 deg, so
  the z part of every s_k x s_{k+1} is cell^2 whatever the heights: n points upward by
  construction (n_z = 4 cell^2). Flat ground with horizontal f gives pi/2; a plane rising
  along f with slope s gives pi/2 + atan(s) (alpha near pi: the surface faces the motion, good
  support).
  f with no horizontal part (|f_xy| <= 1e-6 |f|, e.g. a vertical push) has no direction to pick
  a sector by: n is then the full ring, sum of all 8 cyclic s_k x s_{k+1} (the mean normal, so a
  downward f on flat ground gives pi). f = 0 has no angle: the public functions reject it; under
  tracing (where they cannot check) it yields pi/2.
* K4 (5) = horizontal distance (m) of a cell from the centre of the local map (``k4_map``).

Border: the grid is extended by edge (replicate) padding of one cell, so a border cell sees its
missing neighbours at its own edge height (as if the terrain continued flat outward); nothing
ever wraps around.

One per-cell function (``_cell_k123``) computes K1..K3 from a cell's height and its 8 neighbour
heights; ``feature_maps`` vmaps it over every cell of a grid (jitted; vmappable over terrains and
over f) and ``cell_features`` over gathered cells with one f per cell (what the trials use).
``feature_maps_numpy`` is an independent plain-numpy transcription kept as the test reference.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from foothold.bounds import field_error
from foothold.terrain import TerrainError, validate_cell, validate_heights

# Neighbour offsets (drow, dcol), counter-clockwise from east: E, NE, N, NW, W, SW, S, SE.
RING_OFFSETS = ((0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1))
_RING_DROW = np.array([o[0] for o in RING_OFFSETS], dtype=np.float32)
_RING_DCOL = np.array([o[1] for o in RING_OFFSETS], dtype=np.float32)
# Unit xy directions of the neighbours. The diagonal components are the same float (sqrt 0.5)
# up to sign, so rotating f by 90 deg permutes the scores exactly (rotation equivariance).
_H = np.float32(np.sqrt(0.5))
_RING_UX = np.array([1, _H, 0, -_H, -1, -_H, 0, _H], dtype=np.float32)
_RING_UY = np.array([0, _H, 1, _H, 0, -_H, -1, -_H], dtype=np.float32)
VERTICAL_F_TOL = 1e-6  # |f_xy| <= this * |f|: f counts as vertical (full-ring normal)


class FeatureError(ValueError):
    """Feature inputs are malformed (f not a finite non-zero 3-vector, cells off the grid, ...)."""


class FeatureMaps(NamedTuple):
    k1: jax.Array  # m, z's shape
    k2: jax.Array  # m
    k3: jax.Array  # rad, in [0, pi]


def _sector_pairs(f: jax.Array) -> jax.Array:
    """(8,) weights of the cyclic pairs (k, k+1) that enter n for movement vector f (3,)."""
    score = _RING_UX * f[0] + _RING_UY * f[1]  # cos of the angle to each neighbour, times |f_xy|
    nearest = jnp.argmax(score)
    # pairs nearest-2 .. nearest+1 join the 5 neighbours nearest-2 .. nearest+2
    in_sector = (jnp.arange(8) - nearest + 2) % 8 < 4
    horizontal = jnp.hypot(f[0], f[1]) > VERTICAL_F_TOL * jnp.linalg.norm(f)
    return jnp.where(horizontal, in_sector, True).astype(jnp.float32)


def _sector_normal_coefficients(cell: jax.Array, f: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """n = sum_k w_k s_k x s_{k+1} is linear in the height differences dz (the xy parts of s_k
    are fixed): n = (cx . dz, cy . dz, nz). Returns cx (8,), cy (8,) and nz for f's sector."""
    w = _sector_pairs(f)
    a = _RING_DCOL * cell  # x part of s_k, m
    b = _RING_DROW * cell  # y part of s_k, m
    a_next, b_next = jnp.roll(a, -1), jnp.roll(b, -1)  # of s_{k+1}
    # x of s_k x s_{k+1} = b_k dz_{k+1} - dz_k b_{k+1}; y = dz_k a_{k+1} - a_k dz_{k+1}
    cx = jnp.roll(w * b, 1) - w * b_next
    cy = w * a_next - jnp.roll(w * a, 1)
    nz = jnp.sum(w * (a * b_next - b * a_next))  # > 0: consecutive neighbours turn CCW
    return cx, cy, nz


# Abramowitz & Stegun 4.4.46: arccos(x) = sqrt(1 - x) * poly(x) on [0, 1], |error| <= 2e-8 rad.
# XLA:CPU's float32 arccos costs ~4x the rest of the feature maps together; this is as exact in
# float32 (max 4e-7 rad against float64 numpy, jnp.arccos 3e-7) and vectorises.
_ACOS_POLY = (1.5707963050, -0.2145988016, 0.0889789874, -0.0501743046, 0.0308918810,
              -0.0170881256, 0.0066700901, -0.0012624911)


def _arccos(x: jax.Array) -> jax.Array:
    a = jnp.abs(x)
    p = jnp.float32(_ACOS_POLY[-1])
    for coefficient in _ACOS_POLY[-2::-1]:
        p = p * a + jnp.float32(coefficient)
    angle = jnp.sqrt(jnp.maximum(1.0 - a, 0.0)) * p
    return jnp.where(x < 0, jnp.float32(np.pi) - angle, angle)


def _cell_k123(center: jax.Array, ring: tuple[jax.Array, ...], cell: jax.Array,
               f: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """K1, K2, K3 of one cell: height ``center`` (m), its 8 neighbour heights ``ring`` in
    RING_OFFSETS order, cell size (m), movement vector f (3,) world frame.

    The ring is a tuple of 8 scalars (not an (8,) array) so that, vmapped over cells, every
    operation stays elementwise over the grid (XLA fuses it into one loop).
    """
    dz = [nb - center for nb in ring]  # m
    k1 = -sum(dz)
    k2 = sum(jnp.abs(d) for d in dz)
    cx, cy, nz = _sector_normal_coefficients(cell, f)
    nx = sum(cx[k] * dz[k] for k in range(8))  # n = sum_k s_k x s_{k+1}, m^2
    ny = sum(cy[k] * dz[k] for k in range(8))
    norm = jnp.sqrt(nx * nx + ny * ny + nz * nz) * jnp.linalg.norm(f)
    cos_alpha = (nx * f[0] + ny * f[1] + nz * f[2]) / jnp.maximum(norm, jnp.finfo(jnp.float32).tiny)
    k3 = _arccos(jnp.clip(cos_alpha, -1.0, 1.0))
    return k1, k2, k3


def _pad(z: jax.Array) -> jax.Array:
    return jnp.pad(z, 1, mode="edge")  # replicate the border; never wrap


@jax.jit
def _feature_maps(z: jax.Array, cell: jax.Array, f: jax.Array) -> FeatureMaps:
    rows, cols = z.shape
    zp = _pad(z)
    ring = tuple(zp[1 + dr: 1 + dr + rows, 1 + dc: 1 + dc + cols] for dr, dc in RING_OFFSETS)
    per_cell = jax.vmap(jax.vmap(_cell_k123, in_axes=(0, 0, None, None)), in_axes=(0, 0, None, None))
    return FeatureMaps(*per_cell(z, ring, cell, f))


@jax.jit
def _cell_features(z: jax.Array, cell: jax.Array, rc: jax.Array, f: jax.Array) -> jax.Array:
    rows, cols = z.shape
    zp = _pad(z)
    r = jnp.clip(rc[:, 0], 0, rows - 1) + 1  # padded index; traced cells are clipped to the grid
    c = jnp.clip(rc[:, 1], 0, cols - 1) + 1
    ring = tuple(zp[r + dr, c + dc] for dr, dc in RING_OFFSETS)  # 8 x (N,)
    return jnp.stack(jax.vmap(_cell_k123, in_axes=(0, 0, None, 0))(zp[r, c], ring, cell, f), axis=-1)


@jax.jit
def _ring_features(block: jax.Array, cell: jax.Array, f: jax.Array) -> jax.Array:
    flat_block = block.reshape((-1, 9))
    flat_f = jnp.broadcast_to(f, block.shape[:-1] + (3,)).reshape((-1, 3))
    ring = tuple(flat_block[:, 1 + k] for k in range(8))
    k123 = jax.vmap(_cell_k123, in_axes=(0, 0, None, 0))(flat_block[:, 0], ring, cell, flat_f)
    return jnp.stack(k123, axis=-1).reshape(block.shape[:-1] + (3,))


def ring_features(block, cell: float, f) -> jax.Array:
    """K1..K3 (..., 3) of cells given as ``block (..., 9)``: each cell's height followed by its
    8 neighbours' in RING_OFFSETS order (m), with movement vectors ``f (..., 3)``. The per-cell
    formula of :func:`feature_maps`, for cells gathered from any surface."""
    return _ring_features(jnp.asarray(block, jnp.float32), jnp.asarray(cell, jnp.float32),
                          jnp.asarray(f, jnp.float32))


SURFACES = ("foot", "terrain")  # where features are computed: the foot surface or the grid itself


def feature_surface(z, cell: float, surface: str = "foot", radius: float | None = None):
    """The heights K1..K3 are computed on: the foot surface of ``z`` (``foothold.foot_surface``:
    what a sphere foot of ``radius``, default the robot's, touches) or the terrain grid itself
    (the paper's raw map)."""
    if surface not in SURFACES:
        raise FeatureError(f"feature surface must be one of {SURFACES}, got {surface!r}")
    if surface == "terrain":
        return z
    from foothold import foot_surface, robot

    return foot_surface.foot_surface(z, cell, robot.FOOT_RADIUS if radius is None else radius)


def _is_traced(*xs) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in xs)


F_NORM_RANGE = (1e-6, 10.0)  # m: a foot movement K3 can take a direction from, in float32


def _lengths(arr: np.ndarray, bounds: tuple[float, ...]) -> np.ndarray:
    """|v| of each 3-vector of ``arr`` (float64), without underflow, inf only where the length
    itself is past float64's range (out of every bound, silently), and correctly rounded where
    it lies within a few ulps of one of ``bounds``: there the scaled norm's last bit decides
    acceptance, so those few lengths are taken again with ``math.hypot``."""
    scale = np.abs(arr).max(axis=-1)  # |f| = scale * |f / scale|: no overflow, no underflow inside
    with np.errstate(over="ignore"):  # |f| > 1.8e308 m: inf, which the caller refuses by name
        norm = scale * np.linalg.norm(arr / np.where(scale > 0, scale, 1.0)[..., None], axis=-1)
    flat, vectors = np.array(norm, np.float64).reshape(-1), arr.reshape(-1, 3)
    near = np.zeros(flat.shape, bool)
    for bound in bounds:
        near |= np.abs(flat - bound) <= 8 * np.spacing(bound)
    for i in np.flatnonzero(near):
        flat[i] = math.hypot(*vectors[i].tolist())
    return flat.reshape(norm.shape)


def check_f(f, batch_shape: tuple[int, ...] = ()) -> np.ndarray:
    """Checks movement vectors ``f`` (batch_shape + (3,)): finite numbers whose length lies in
    :data:`F_NORM_RANGE` (m), so that their float32 direction is defined; float32 copy. Errors
    carry ``field = "f"`` (the configs' and the CLI's name)."""
    try:
        arr = np.asarray(f, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise field_error(FeatureError, "f", f"must be numbers ({exc})") from None
    if arr.shape != batch_shape + (3,):
        raise field_error(FeatureError, "f", f"must have shape {batch_shape + (3,)} (world-frame "
                                             f"3-vectors), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise field_error(FeatureError, "f", "holds NaN/Inf")
    low, high = F_NORM_RANGE
    norm = _lengths(arr, F_NORM_RANGE)
    if np.any(norm == 0):
        raise field_error(FeatureError, "f", "= 0 has no direction: K3 is undefined")
    if np.any((norm < low) | (norm > high)):
        bad = float(norm[(norm < low) | (norm > high)].flat[0])
        shown = f"{bad:.3g}"
        if shown in (f"{low:g}", f"{high:g}"):  # three digits would show the bound itself
            shown = repr(bad)
        raise field_error(FeatureError, "f", f"has length {shown} m; a foot movement must be "
                                             f"{low:g} to {high:g} m long")
    return arr.astype(np.float32)


def feature_maps(z, cell: float, f) -> FeatureMaps:
    """K1, K2, K3 maps (z's shape) of grid ``z`` (m) for one movement vector ``f`` (3,).

    Jitted; ``jax.vmap`` over z (terrains of one shape) and/or f works. Concrete inputs are
    checked first (TerrainError / FeatureError); traced ones cannot be and are used as they are.
    """
    if not _is_traced(z, cell, f):
        z = validate_heights(z, min_size=1)
        cell = validate_cell(cell)
        f = check_f(f, ())
    return _feature_maps(jnp.asarray(z, jnp.float32), jnp.asarray(cell, jnp.float32),
                         jnp.asarray(f, jnp.float32))


def cell_features(z, cell: float, rc, f) -> jax.Array:
    """K1..K3 (N, 3) of the cells ``rc`` (N, 2) int = (row, col) of grid z, with one movement
    vector per cell ``f`` (N, 3). Same per-cell formula as :func:`feature_maps`. Concrete cells
    off the grid raise FeatureError; traced ones (inside jit/vmap) are clipped onto the grid."""
    if not _is_traced(z, cell, rc, f):
        z = validate_heights(z, min_size=1)
        cell = validate_cell(cell)
        rc = np.asarray(rc)
        if rc.ndim != 2 or rc.shape[1] != 2 or not np.issubdtype(rc.dtype, np.integer):
            raise FeatureError(f"rc must be an (N, 2) integer array of (row, col), got "
                               f"{rc.dtype} {rc.shape}")
        off = (rc < 0) | (rc >= np.array(z.shape))
        if off.any():
            raise FeatureError(f"cell {rc[np.argwhere(off)[0][0]].tolist()} lies off the "
                               f"{z.shape} grid")
        f = check_f(f, (rc.shape[0],))
    return _cell_features(jnp.asarray(z, jnp.float32), jnp.asarray(cell, jnp.float32),
                          jnp.asarray(rc, jnp.int32), jnp.asarray(f, jnp.float32))


def k4_map(shape: tuple[int, int], cell: float, center_rc) -> jax.Array:
    """K4 (5): horizontal distance (m) of every cell of a ``shape`` grid from cell
    ``center_rc`` = (row, col) (the nominal foothold, centre of the local map)."""
    rows, cols = (int(v) for v in shape)
    if rows < 1 or cols < 1:
        raise TerrainError(f"k4_map: shape must be positive, got {shape}")
    if not _is_traced(cell):
        cell = validate_cell(cell)
    center = jnp.asarray(center_rc, jnp.float32)
    dy = (jnp.arange(rows, dtype=jnp.float32) - center[0])[:, None] * cell
    dx = (jnp.arange(cols, dtype=jnp.float32) - center[1])[None, :] * cell
    return jnp.hypot(dx, dy)


# --- plain numpy reference (tests, benchmark) ---------------------------------------------


def feature_maps_numpy(z: np.ndarray, cell: float, f) -> FeatureMaps:
    """Straightforward vectorised numpy transcription of eqs. (1)-(4) (float64), for reference.

    Picks the sector by the angle of f (atan2) instead of the jitted version's direction scores,
    so the two agree except for f exactly half-way between two neighbour directions.
    """
    z = validate_heights(z, min_size=1).astype(np.float64)
    cell = validate_cell(cell)
    f = check_f(f, ()).astype(np.float64)
    rows, cols = z.shape
    zp = np.pad(z, 1, mode="edge")
    ring = np.stack([zp[1 + dr: 1 + dr + rows, 1 + dc: 1 + dc + cols] for dr, dc in RING_OFFSETS])
    k1 = np.sum(z - ring, axis=0)
    k2 = np.sum(np.abs(z - ring), axis=0)
    if np.hypot(f[0], f[1]) > VERTICAL_F_TOL * np.linalg.norm(f):
        nearest = int(np.round(np.arctan2(f[1], f[0]) / (np.pi / 4))) % 8
        pairs = [(nearest + k) % 8 for k in range(-2, 2)]
    else:
        pairs = list(range(8))
    n = np.zeros((rows, cols, 3))
    for k in pairs:
        a, b = RING_OFFSETS[k], RING_OFFSETS[(k + 1) % 8]
        s_a = np.stack(np.broadcast_arrays(a[1] * cell, a[0] * cell, ring[k] - z), axis=-1)
        s_b = np.stack(np.broadcast_arrays(b[1] * cell, b[0] * cell, ring[(k + 1) % 8] - z), axis=-1)
        n += np.cross(s_a, s_b)
    cos_alpha = (n @ f) / (np.linalg.norm(n, axis=-1) * np.linalg.norm(f))
    k3 = np.arccos(np.clip(cos_alpha, -1.0, 1.0))
    return FeatureMaps(k1, k2, k3)
