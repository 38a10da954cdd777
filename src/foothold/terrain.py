"""Terrain grid maps (SPEC §2): metric height grids, validation, file I/O, MuJoCo hfields.

A terrain is a height grid ``z[row, col]`` in metres (float32) with square cells of ``cell``
metres (5 mm by default, as the paper's grid map) and an ``origin``: the world (x, y) of the
centre of cell (0, 0). Rows run along +y, columns along +x, so cell (r, c) has its centre at
``(origin_x + c * cell, origin_y + r * cell)``.

A MuJoCo height field with ``nrow`` x ``ncol`` samples and ``size = (rx, ry, elevation, base)``
places sample (r, c) at ``x = -rx + 2 rx c / (ncol - 1)``, ``y = -ry + 2 ry r / (nrow - 1)``
around its geom position, at height ``geom_z + data[r, c] * elevation``. Terrain samples are
therefore hfield vertices: ``rx = cell (ncol - 1) / 2``, and ``to_hfield`` / ``from_hfield``
convert between the two exactly (to float32 rounding).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

DEFAULT_CELL = 0.005  # m, the paper's 5 mm x 5 mm grid map


class TerrainError(ValueError):
    """A terrain (or its parameters) is malformed: NaN/Inf heights, bad shape, bad cell size..."""


def validate_heights(z: np.ndarray, *, name: str = "terrain", min_size: int = 3) -> np.ndarray:
    """Returns ``z`` as a C-contiguous float32 2-D array or raises :class:`TerrainError`."""
    try:
        arr = np.asarray(z)
    except Exception as exc:  # ragged lists and the like
        raise TerrainError(f"{name}: heights are not an array ({exc})") from exc
    if arr.ndim != 2:
        raise TerrainError(f"{name}: heights must be a 2-D grid z[row, col], got shape {arr.shape}")
    if arr.shape[0] < min_size or arr.shape[1] < min_size:
        raise TerrainError(f"{name}: grid must be at least {min_size}x{min_size}, got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise TerrainError(f"{name}: heights must be real numbers, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    bad = ~np.isfinite(arr)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise TerrainError(
            f"{name}: {int(bad.sum())} non-finite height(s) (NaN/Inf), first at row {r}, col {c}"
        )
    return arr


def validate_cell(cell: float) -> float:
    try:
        cell = float(cell)
    except (TypeError, ValueError) as exc:
        raise TerrainError(f"cell size must be a number, got {cell!r}") from exc
    if not np.isfinite(cell) or cell <= 0:
        raise TerrainError(f"cell size must be positive and finite (metres), got {cell}")
    return cell


@dataclasses.dataclass(frozen=True, eq=False)
class Terrain:
    """A metric height grid. ``z[row, col]`` in metres; row = +y, col = +x; origin = centre of
    cell (0, 0) in the world frame (metres)."""

    z: np.ndarray
    cell: float = DEFAULT_CELL
    origin: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        object.__setattr__(self, "z", validate_heights(self.z))
        object.__setattr__(self, "cell", validate_cell(self.cell))
        try:
            ox, oy = (float(v) for v in self.origin)
        except (TypeError, ValueError) as exc:
            raise TerrainError(f"origin must be two numbers (x, y) in metres, got {self.origin!r}") from exc
        if not (np.isfinite(ox) and np.isfinite(oy)):
            raise TerrainError(f"origin must be finite, got {self.origin!r}")
        object.__setattr__(self, "origin", (ox, oy))

    @property
    def shape(self) -> tuple[int, int]:
        return self.z.shape  # type: ignore[return-value]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the cell centres, metres."""
        rows, cols = self.shape
        ox, oy = self.origin
        return ox, ox + (cols - 1) * self.cell, oy, oy + (rows - 1) * self.cell

    @property
    def center(self) -> tuple[float, float]:
        x0, x1, y0, y1 = self.extent
        return 0.5 * (x0 + x1), 0.5 * (y0 + y1)

    def cell_of(self, xy) -> np.ndarray:
        """Nearest (row, col) of world points ``xy[..., 2]`` (not clipped)."""
        xy = np.asarray(xy, dtype=np.float64)
        col = np.rint((xy[..., 0] - self.origin[0]) / self.cell)
        row = np.rint((xy[..., 1] - self.origin[1]) / self.cell)
        return np.stack([row, col], axis=-1).astype(np.int64)

    def xy_of(self, rc) -> np.ndarray:
        """World (x, y) of cell centres ``rc[..., 2]`` = (row, col)."""
        rc = np.asarray(rc, dtype=np.float64)
        return np.stack(
            [self.origin[0] + rc[..., 1] * self.cell, self.origin[1] + rc[..., 0] * self.cell], axis=-1
        )


class HField(NamedTuple):
    """What a MuJoCo ``<hfield>`` and its geom need: normalised data and placement."""

    data: np.ndarray  # (nrow, ncol) float32 in [0, 1]; row 0 at the hfield's -y edge
    size: tuple[float, float, float, float]  # (radius_x, radius_y, elevation_z, base_z), metres
    pos: tuple[float, float, float]  # geom position: hfield centre (x, y) and height of data == 0


def to_hfield(terrain: Terrain, *, z_min: float | None = None, elevation: float | None = None,
              base: float = 0.01) -> HField:
    """Converts a terrain to hfield data, size and geom position.

    ``z_min`` and ``elevation`` fix the vertical map (``z = z_min + data * elevation``); pass the
    same values for every world of a batch so that one compiled model serves all terrains (only
    ``hfield_data`` then differs). By default they are the terrain's own range.
    """
    z = terrain.z
    lo = float(z.min()) if z_min is None else float(z_min)
    span = float(z.max()) - lo
    elev = (span if span > 0 else 1e-3) if elevation is None else float(elevation)
    if not np.isfinite(elev) or elev <= 0:
        raise TerrainError(f"hfield elevation must be positive, got {elevation}")
    if float(z.min()) < lo - 1e-7 or float(z.max()) > lo + elev + 1e-7:
        raise TerrainError(
            f"terrain heights [{z.min():.4f}, {z.max():.4f}] m fall outside the hfield range "
            f"[{lo:.4f}, {lo + elev:.4f}] m"
        )
    if base <= 0:
        raise TerrainError(f"hfield base must be positive, got {base}")
    data = np.clip((z.astype(np.float64) - lo) / elev, 0.0, 1.0).astype(np.float32)
    rows, cols = terrain.shape
    rx = terrain.cell * (cols - 1) / 2
    ry = terrain.cell * (rows - 1) / 2
    cx, cy = terrain.center
    return HField(data=data, size=(rx, ry, elev, float(base)), pos=(cx, cy, lo))


def from_hfield(hfield: HField) -> Terrain:
    """Inverse of :func:`to_hfield`."""
    data = np.asarray(hfield.data, dtype=np.float32)
    if data.ndim != 2:
        raise TerrainError(f"hfield data must be 2-D (nrow, ncol), got shape {data.shape}")
    rows, cols = data.shape
    rx, ry, elev, _ = hfield.size
    cell_x = 2 * rx / (cols - 1)
    cell_y = 2 * ry / (rows - 1)
    if not np.isclose(cell_x, cell_y, rtol=1e-6):
        raise TerrainError(f"hfield cells are not square ({cell_x} x {cell_y} m)")
    cx, cy, lo = hfield.pos
    z = (lo + data.astype(np.float64) * elev).astype(np.float32)
    return Terrain(z=z, cell=cell_x, origin=(cx - rx, cy - ry))


# --- ground primitives (paper §4.1, Fig. 5; shapes and sizes: docs/design/terrain.md) -------

PRIMITIVES = ("step", "slope", "hole", "peak", "ridge", "groove", "hill")
PRIMITIVE_HEIGHTS = (0.0, 0.01, 0.02, 0.03, 0.04)  # m, the paper's 0-4 cm in 1 cm steps
PRIMITIVE_ROTATIONS = (0, 45, 90, 135, 180, 225, 270, 315)  # deg, counter-clockwise about +z
MAX_PRIMITIVE_HEIGHT = 0.04  # m

# Sizes (m) chosen against a sphere foot of radius ~1 cm (design note: docs/design/terrain.md).
SLOPE_HALF_LENGTH = 0.03  # ramp rises over u in [-3, 3] cm: slope up to 0.67 (34 deg)
HOLE_RADIUS = 0.02  # cosine bowl: a 1 cm foot sits wedged in it
PEAK_RADIUS = 0.02  # cone: flank slope up to 2 (63 deg), a foot slips off its tip
RIDGE_HALF_WIDTH = 0.02  # triangular ridge / V groove, crest along v
HILL_RADIUS = 0.05  # cosine hill, wide and rounded: slope up to 1.26 at 4 cm

# cos/sin of multiples of 45 deg, exact where they should be (0, +-1), so that a 90 deg
# rotation of the sampling coordinates is an exact permutation of the grid.
_H = float(np.sqrt(0.5))
_COS_SIN_45 = {0: (1.0, 0.0), 45: (_H, _H), 90: (0.0, 1.0), 135: (-_H, _H), 180: (-1.0, 0.0),
               225: (-_H, -_H), 270: (0.0, -1.0), 315: (_H, -_H)}


def _cosine_bump(rho: np.ndarray, radius: float) -> np.ndarray:
    """1 at rho = 0 falling to 0 at rho = radius with zero slope at both ends (C1)."""
    return np.where(rho < radius, 0.5 * (1.0 + np.cos(np.pi * np.minimum(rho / radius, 1.0))), 0.0)


def _primitive_profile(kind: str, u: np.ndarray, v: np.ndarray, height: float) -> np.ndarray:
    """Height (m) of primitive ``kind`` in its own frame (u forward, v left), unrotated."""
    rho = np.hypot(u, v)
    if kind == "step":  # top plateau on u <= 0 (holds the centre cell), drop just ahead in +u
        return np.where(u <= 0.0, height, 0.0)
    if kind == "slope":  # ramp rising along +u, flat at both ends
        return height * np.clip((u + SLOPE_HALF_LENGTH) / (2 * SLOPE_HALF_LENGTH), 0.0, 1.0)
    if kind == "hole":
        return -height * _cosine_bump(rho, HOLE_RADIUS)
    if kind == "peak":
        return height * np.maximum(0.0, 1.0 - rho / PEAK_RADIUS)
    if kind == "ridge":
        return height * np.maximum(0.0, 1.0 - np.abs(u) / RIDGE_HALF_WIDTH)
    if kind == "groove":
        return -height * np.maximum(0.0, 1.0 - np.abs(u) / RIDGE_HALF_WIDTH)
    if kind == "hill":
        return height * _cosine_bump(rho, HILL_RADIUS)
    raise AssertionError(kind)  # unreachable: kinds are validated first


def validate_primitive(kind: str, height: float, rotation_deg: float) -> tuple[str, float, int]:
    """Checks a primitive variant; returns (kind, height m, rotation in {0, 45, ..., 315})."""
    if kind not in PRIMITIVES:
        raise TerrainError(f"unknown primitive {kind!r}; expected one of {PRIMITIVES}")
    try:
        height = float(height)
        rotation = float(rotation_deg)
    except (TypeError, ValueError) as exc:
        raise TerrainError(f"primitive height and rotation must be numbers ({exc})") from exc
    if not np.isfinite(height) or height < 0 or height > MAX_PRIMITIVE_HEIGHT + 1e-9:
        raise TerrainError(
            f"primitive height must lie in [0, {MAX_PRIMITIVE_HEIGHT}] m, got {height}"
        )
    steps = rotation / 45.0
    if not np.isfinite(rotation) or abs(steps - round(steps)) > 1e-9:
        raise TerrainError(f"primitive rotation must be a multiple of 45 deg, got {rotation_deg}")
    return kind, min(height, MAX_PRIMITIVE_HEIGHT), int(round(steps)) % 8 * 45


def primitive(kind: str, height: float, rotation_deg: float, cell: float = DEFAULT_CELL,
              size: float = 0.105) -> np.ndarray:
    """Height grid (m, float32, ``(n, n)``, n odd) of one ground primitive variant.

    The patch is centred on its centre cell (the foothold, at x = y = 0); cell centres sit at
    ``(k - n // 2) * cell``, ``n`` is the odd number nearest to ``size / cell`` (21 by default).
    The shape is rotated counter-clockwise about +z (from +x towards +y) by ``rotation_deg``:
    with row = +y and col = +x, ``primitive(k, h, a + 90) == np.rot90(primitive(k, h, a), -1)``
    exactly. Zero (flat) at the border except for the step, slope, ridge and groove, which run
    across the patch.
    """
    kind, height, rotation = validate_primitive(kind, height, rotation_deg)
    cell = validate_cell(cell)
    n = int(round(float(size) / cell))
    n += 1 - n % 2  # odd, so that a cell sits on the centre
    if n < 3:
        raise TerrainError(f"primitive patch of {size} m holds fewer than 3 cells of {cell} m")
    coords = (np.arange(n) - n // 2) * cell  # m, exact negatives about the centre
    x, y = np.meshgrid(coords, coords)  # x[row, col] = col coordinate (+x), y = row coordinate
    cos_a, sin_a = _COS_SIN_45[rotation]
    u = x * cos_a + y * sin_a  # primitive frame: the world point rotated back by the angle
    v = y * cos_a - x * sin_a
    return (_primitive_profile(kind, u, v, height) + 0.0).astype(np.float32)  # + 0.0: no -0.0


def primitive_grid() -> list[tuple[str, float, int]]:
    """The 7 x 5 x 8 = 280 (kind, height m, rotation deg) variants of the primitive sweep."""
    return [(k, h, a) for k in PRIMITIVES for h in PRIMITIVE_HEIGHTS for a in PRIMITIVE_ROTATIONS]
