"""Terrain grid maps (SPEC §2): metric height grids, validation, file I/O, MuJoCo hfields, the
seven ground primitives of the primitive sweep (paper §4.1, Fig. 5) and the rough-terrain mock-up
(paper §5). Shapes and sizes where the paper is silent: docs/design/terrain.md.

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
import hashlib
import io
import json
from pathlib import Path
from typing import NamedTuple

import numpy as np

from foothold.bounds import check_float, check_floats, check_int, check_memory, field_error

DEFAULT_CELL = 0.005  # m, the paper's 5 mm x 5 mm grid map

# Plausible ranges of a terrain for a robot of Ragno's size (docs/design/terrain.md, "Bounds").
MAX_ABS_HEIGHT = 1.0  # m: |z| beyond this is a unit error (mm read as m) or a corrupt file
CELL_RANGE = (1e-4, 0.1)  # m: 0.1 mm to 10 cm cells
MAX_COORDINATE = 1000.0  # m: |origin| (and any query point) within a kilometre of the world origin
MAX_CELLS = 2**22  # cells of one grid (2048 x 2048: 10 m x 10 m at 5 mm), ~16 MiB of float32
ROUGH_MAX_SIDE = 4.0  # m: the mock-up's generator does whole-grid work per feature, O(area^2)
ROUGH_MAX_WORK = 2e9  # features x cells: 4 m x 4 m at 5 mm with the default counts is 6e8


def cell_of(xy, origin: tuple[float, float], cell: float) -> np.ndarray:
    """Nearest (row, col) of world points ``xy[..., 2]`` on a grid whose cell (0, 0) is centred
    at ``origin`` (not clipped)."""
    xy = np.asarray(xy, dtype=np.float64)
    col = np.rint((xy[..., 0] - origin[0]) / cell)
    row = np.rint((xy[..., 1] - origin[1]) / cell)
    return np.stack([row, col], axis=-1).astype(np.int64)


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
    except (TypeError, ValueError, OverflowError) as exc:
        raise field_error(TerrainError, "cell", f"size must be a number, got {cell!r}") from exc
    if not np.isfinite(cell) or cell <= 0:
        raise field_error(TerrainError, "cell", f"size must be positive and finite (metres), got {cell}")
    return cell


def check_grid_size(rows: int, cols: int, *, field: str = "size") -> None:
    """Refuses grids of more than :data:`MAX_CELLS` cells before they are allocated."""
    if rows * cols > MAX_CELLS:
        raise field_error(TerrainError, field, f"gives a {rows} x {cols} grid: {rows * cols} cells, "
                                              f"more than the {MAX_CELLS} a terrain may hold")


@dataclasses.dataclass(frozen=True, eq=False)
class Terrain:
    """A metric height grid. ``z[row, col]`` in metres; row = +y, col = +x; origin = centre of
    cell (0, 0) in the world frame (metres). ``params``: how it was made (generator and its
    parameters), kept in the file's JSON sidecar. Heights, cell, origin and size are held to
    the plausible ranges above (:data:`MAX_ABS_HEIGHT`, :data:`CELL_RANGE`, ...)."""

    z: np.ndarray
    cell: float = DEFAULT_CELL
    origin: tuple[float, float] = (0.0, 0.0)
    params: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        z = validate_heights(self.z)
        check_grid_size(*z.shape, field="z")
        peak = float(np.abs(z).max())
        if peak > MAX_ABS_HEIGHT:
            r, c = np.unravel_index(int(np.argmax(np.abs(z))), z.shape)
            raise field_error(TerrainError, "z", f"holds a height of {float(z[r, c]):.6g} m at row {r}, "
                                                 f"col {c}: terrain heights must lie within "
                                                 f"+-{MAX_ABS_HEIGHT} m")
        object.__setattr__(self, "z", z)
        object.__setattr__(self, "cell", check_float(validate_cell(self.cell), "cell", error=TerrainError,
                                                     low=CELL_RANGE[0], high=CELL_RANGE[1]))
        origin = check_floats(self.origin, "origin", 2, error=TerrainError, low=-MAX_COORDINATE,
                              high=MAX_COORDINATE)
        object.__setattr__(self, "origin", origin)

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
        return cell_of(xy, self.origin, self.cell)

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
        raise field_error(TerrainError, "primitive", f"{kind!r} is unknown; expected one of {PRIMITIVES}")
    height = check_float(height, "height", error=TerrainError, low=0.0, high=MAX_PRIMITIVE_HEIGHT + 1e-9)
    rotation = check_float(rotation_deg, "rotation", error=TerrainError, low=-3600.0, high=3600.0)
    steps = rotation / 45.0
    if abs(steps - round(steps)) > 1e-9:
        raise field_error(TerrainError, "rotation", f"must be a multiple of 45 deg, got {rotation_deg}")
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
        raise field_error(TerrainError, "cell", f"{cell} m leaves fewer than 3 cells in a primitive patch of {size} m")
    coords = (np.arange(n) - n // 2) * cell  # m, exact negatives about the centre
    x, y = np.meshgrid(coords, coords)  # x[row, col] = col coordinate (+x), y = row coordinate
    cos_a, sin_a = _COS_SIN_45[rotation]
    u = x * cos_a + y * sin_a  # primitive frame: the world point rotated back by the angle
    v = y * cos_a - x * sin_a
    return (_primitive_profile(kind, u, v, height) + 0.0).astype(np.float32)  # + 0.0: no -0.0


def primitive_grid() -> list[tuple[str, float, int]]:
    """The 7 x 5 x 8 = 280 (kind, height m, rotation deg) variants of the primitive sweep."""
    return [(k, h, a) for k in PRIMITIVES for h in PRIMITIVE_HEIGHTS for a in PRIMITIVE_ROTATIONS]


# --- file I/O: .npy heights + JSON sidecar ---------------------------------------------------

# /2: the sidecar's sha256 covers the whole sidecar (cell, origin, dtype, shape, params...) and
# the heights; /1 covered the heights only, so an edited cell size went unnoticed.
TERRAIN_FORMAT = "foothold-terrain/2"
_HEIGHT_DTYPE = "float32"


def _sidecar_path(path: str | Path) -> tuple[Path, Path]:
    path = Path(path)
    if path.suffix not in (".npy", ".json"):
        raise TerrainError(f"terrain files are PATH.npy (+ PATH.json sidecar), got {path}")
    return path.with_suffix(".npy"), path.with_suffix(".json")


def _digest(meta: dict, z: np.ndarray) -> str:
    """sha256 of the sidecar's canonical JSON (without its own sha256) followed by the heights'
    bytes (C order, float32)."""
    from foothold.runs import to_jsonable

    covered = {k: v for k, v in meta.items() if k != "sha256"}
    text = json.dumps(to_jsonable(covered), sort_keys=True, separators=(",", ":"))
    digest = hashlib.sha256(text.encode())
    digest.update(b"\0")
    digest.update(np.ascontiguousarray(z, dtype=np.float32).tobytes())
    return digest.hexdigest()


def save_terrain(path: str | Path, terrain: Terrain) -> Path:
    """Writes ``PATH.npy`` (float32 heights, m) and its ``PATH.json`` sidecar (cell, origin,
    dtype, shape, units, generator parameters, sha256 of sidecar and heights), each atomically.
    Returns the .npy path. An interrupted save leaves a pair whose checksum no longer matches:
    load refuses it."""
    from foothold.runs import atomic_write_bytes, atomic_write_json, check_out_file

    npy, sidecar = _sidecar_path(path)
    for target in (npy, sidecar):
        check_out_file(target, (target.suffix,))
    buf = io.BytesIO()
    np.save(buf, terrain.z, allow_pickle=False)
    meta = {
        "format": TERRAIN_FORMAT, "units": "m", "dtype": _HEIGHT_DTYPE,
        "cell": terrain.cell, "origin": list(terrain.origin), "shape": list(terrain.shape),
        "layout": "z[row, col], row = +y, col = +x, origin = world (x, y) of cell (0, 0) centre",
        "z_min": float(terrain.z.min()), "z_max": float(terrain.z.max()),
        "params": terrain.params,
    }
    meta["sha256"] = _digest(meta, terrain.z)
    atomic_write_bytes(npy, buf.getvalue())
    atomic_write_json(sidecar, meta)
    return npy


def _read_sidecar(sidecar: Path) -> dict:
    from foothold.runs import read_json_object

    meta = read_json_object(sidecar, TerrainError)
    if meta.get("units") != "m":
        raise TerrainError(f"{sidecar} is not a {TERRAIN_FORMAT} sidecar in metres")
    if meta.get("format") == "foothold-terrain/1":
        raise TerrainError(f"{sidecar} is a foothold-terrain/1 sidecar, whose checksum does not cover "
                           f"its cell size and origin; make the terrain again (foothold terrain make) "
                           f"or re-save a trusted copy with foothold.terrain.save_terrain")
    if meta.get("format") != TERRAIN_FORMAT:
        raise TerrainError(f"{sidecar} is not a {TERRAIN_FORMAT} sidecar in metres")
    if meta.get("dtype") != _HEIGHT_DTYPE:
        raise TerrainError(f"{sidecar} says dtype {meta.get('dtype')!r}; terrain heights are {_HEIGHT_DTYPE} metres")
    shape = meta.get("shape")
    if not (isinstance(shape, list) and len(shape) == 2):
        raise TerrainError(f"{sidecar}: shape must be [rows, cols], got {shape!r}")
    rows, cols = (check_int(n, "shape", error=TerrainError, low=3) for n in shape)
    check_grid_size(rows, cols, field="shape")
    if not isinstance(meta.get("sha256"), str):
        raise TerrainError(f"{sidecar} holds no sha256 checksum")
    return meta


def load_terrain(path: str | Path) -> Terrain:
    """Reads a terrain written by :func:`save_terrain` (``PATH.npy`` or ``PATH.json``).

    Refused with :class:`TerrainError`: a missing file, a sidecar of another format, heights of
    another dtype than the sidecar's (float32), another shape, a checksum that does not match
    the sidecar and heights together, and heights, cell or origin outside the plausible ranges
    of :class:`Terrain`. Nothing is written."""
    npy, sidecar = _sidecar_path(path)
    if not npy.is_file():
        raise TerrainError(f"terrain heights {npy} not found")
    if not sidecar.is_file():
        raise TerrainError(f"terrain sidecar {sidecar} not found (cell size and origin live there)")
    try:
        return _load_pair(npy, sidecar)
    except TerrainError as exc:
        if getattr(exc, "field", None) is None:
            raise
        # a field of the file, not a flag: name the file instead
        raise TerrainError(f"{npy}: {exc}") from None


def _load_pair(npy: Path, sidecar: Path) -> Terrain:
    meta = _read_sidecar(sidecar)
    try:
        z = np.load(npy, allow_pickle=False, mmap_mode="r")  # header first: dtype and shape
    except Exception as exc:  # a damaged header can make numpy's parser raise anything (TokenError...)
        raise TerrainError(f"cannot read terrain {npy}: {type(exc).__name__}: {exc}") from exc
    if not isinstance(z, np.ndarray):
        raise TerrainError(f"{npy} holds no single height array")
    if z.dtype != np.dtype(_HEIGHT_DTYPE):
        raise TerrainError(f"{npy} holds {z.dtype} heights but its sidecar says {_HEIGHT_DTYPE} metres; "
                           f"convert them to float32 metres and save the terrain again")
    if list(z.shape) != meta["shape"]:
        raise TerrainError(f"{npy} holds a {list(z.shape)} grid but {sidecar} says {meta['shape']}")
    z = np.array(z)  # off the memory map before anything is checked
    if meta["sha256"] != _digest(meta, z):
        raise TerrainError(f"{npy} does not match its sidecar {sidecar} (checksum differs)")
    params = meta.get("params") or {}
    if not isinstance(params, dict):
        raise TerrainError(f"{sidecar}: params must be a JSON object, got {type(params).__name__}")
    return Terrain(z=validate_heights(z, name=str(npy)), cell=meta.get("cell"), origin=meta.get("origin"),
                   params=params)


def load_png(path: str | Path, vertical_scale: float, cell: float = DEFAULT_CELL,
             origin: tuple[float, float] = (0.0, 0.0), z_offset: float = 0.0) -> Terrain:
    """Imports a greyscale PNG height map: ``z = z_offset + vertical_scale * grey / grey_max``
    (m; grey_max 255 for 8-bit, 65535 for 16-bit images). The image is read as seen from above
    with north up: its top row becomes the last grid row (+y)."""
    from PIL import Image

    try:
        scale = float(vertical_scale)
        offset = float(z_offset)
    except (TypeError, ValueError) as exc:
        raise TerrainError(f"vertical_scale and z_offset must be numbers (m), got {exc}") from exc
    if not np.isfinite(scale) or scale <= 0 or not np.isfinite(offset):
        raise TerrainError(f"vertical_scale must be positive (m per full grey range), got {vertical_scale}")
    try:
        with Image.open(path) as image:
            mode = image.mode
            grey = np.asarray(image)
    except OSError as exc:
        raise TerrainError(f"cannot read PNG {path}: {exc}") from exc
    if grey.ndim == 3:  # RGB(A): accept only true grey pixels
        if grey.shape[2] in (2, 4):
            grey = grey[..., :-1]
        if not np.all(grey == grey[..., :1]):
            raise TerrainError(f"{path} is a colour image ({mode}); height maps must be grey")
        grey = grey[..., 0]
    if mode == "1":
        grey_max = 1.0
    elif mode in ("L", "LA", "RGB", "RGBA"):
        grey_max = 255.0
    elif mode.startswith("I"):
        grey_max = 65535.0
    else:  # palette, float, CMYK...: no unambiguous grey level
        raise TerrainError(f"{path}: PNG mode {mode} is not a greyscale height map")
    z = offset + scale * grey.astype(np.float64)[::-1] / grey_max
    return Terrain(z=z.astype(np.float32), cell=cell, origin=origin,
                   params={"generator": "png", "source": str(path), "vertical_scale": scale,
                           "z_offset": offset, "grey_max": grey_max})


# --- rough-terrain mock-up (paper §5) --------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class RoughTerrainConfig:
    """Parameters of the rough-terrain mock-up: counts per m^2, sizes and heights in metres.

    The paper's mock-up holds scattered flagstones, extensive hills with mild slopes, small and
    pointed hills, depressions and stones, with extremes +8.7 cm and -0.35 cm. The features are
    composed over flat ground at z = 0, then the positive and negative parts are scaled
    separately so that the extremes are exactly ``z_max`` and ``z_min`` (flat ground stays 0).
    """

    z_max: float = 0.087
    z_min: float = -0.0035
    mild_hills_per_m2: float = 4.0
    mild_hill_sigma: tuple[float, float] = (0.12, 0.25)  # Gaussian, m
    mild_hill_height: tuple[float, float] = (0.005, 0.02)
    pointed_hills_per_m2: float = 10.0
    pointed_hill_radius: tuple[float, float] = (0.015, 0.04)  # cone base radius
    pointed_hill_height: tuple[float, float] = (0.01, 0.03)
    flagstones_per_m2: float = 12.0
    flagstone_half_side: tuple[float, float] = (0.03, 0.09)  # rotated rectangles, flat tops
    flagstone_thickness: tuple[float, float] = (0.008, 0.02)
    stones_per_m2: float = 25.0
    stone_radius: tuple[float, float] = (0.01, 0.03)  # ellipsoidal caps
    stone_height: tuple[float, float] = (0.008, 0.03)
    depressions_per_m2: float = 10.0
    depression_radius: tuple[float, float] = (0.03, 0.1)  # cosine bowls
    depression_depth: tuple[float, float] = (0.004, 0.015)

    def __post_init__(self):
        check_float(self.z_max, "z_max", error=TerrainError, low=0.0, high=MAX_ABS_HEIGHT, low_open=True)
        check_float(self.z_min, "z_min", error=TerrainError, low=-MAX_ABS_HEIGHT, high=0.0)
        if self.z_min == 0:
            raise field_error(TerrainError, "z_min", "must be below 0 (the mock-up has depressions)")
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name.endswith("_per_m2"):  # each feature is composed over the whole grid
                check_float(value, field.name, error=TerrainError, low=0.0, high=1000.0)
            elif isinstance(value, tuple):  # (low, high) ranges of sizes and heights, m
                low, high = check_floats(value, field.name, 2, error=TerrainError, low=0.0, high=MAX_ABS_HEIGHT)
                if not 0 < low <= high:
                    raise field_error(TerrainError, field.name, f"must be a range 0 < low <= high, got {value}")


def _count(rng: np.random.Generator, per_m2: float, area: float) -> int:
    return int(rng.poisson(per_m2 * area))


def rough_terrain(seed: int = 0, size: tuple[float, float] = (1.6, 1.6), *,
                  cell: float = DEFAULT_CELL, config: RoughTerrainConfig = RoughTerrainConfig()
                  ) -> Terrain:
    """A seeded rough-terrain mock-up (paper §5) of ``size`` = (x, y) metres centred on the world
    origin. 1.6 m x 1.6 m holds a 1 m x 1 m square walk around its centre with the robot's
    footprint (33 x 30 cm) inside the map."""
    cell = check_float(validate_cell(cell), "cell", error=TerrainError, low=CELL_RANGE[0], high=CELL_RANGE[1])
    seed = check_int(seed, "seed", error=TerrainError, low=0, high=2**32 - 1)
    sx, sy = check_floats(size, "size", 2, error=TerrainError, low=0.0, high=ROUGH_MAX_SIDE)
    if not (sx >= 2 * cell and sy >= 2 * cell):
        raise field_error(TerrainError, "size", f"of {size} m is smaller than 3 x 3 cells of {cell} m")
    cols, rows = int(round(sx / cell)) + 1, int(round(sy / cell)) + 1
    check_grid_size(rows, cols)
    # about a dozen float64 whole-grid arrays live at once while features are composed
    check_memory(12 * 8 * rows * cols, "size", f"a rough terrain of {rows} x {cols} cells", error=TerrainError)
    features = sum(getattr(config, f.name) for f in dataclasses.fields(config) if f.name.endswith("_per_m2"))
    if features * sx * sy * rows * cols > ROUGH_MAX_WORK:
        raise field_error(TerrainError, "size", f"of {sx} x {sy} m would compose about "
                                                f"{features * sx * sy:.0f} features over {rows * cols} "
                                                f"cells each, more than this generator is meant for")
    rng = np.random.default_rng(seed)
    x = (np.arange(cols) - (cols - 1) / 2) * cell  # m, world frame, centred on the origin
    y = (np.arange(rows) - (rows - 1) / 2) * cell
    xx, yy = np.meshgrid(x, y)
    area = sx * sy
    z = np.zeros((rows, cols))

    def centre():
        return rng.uniform(x[0], x[-1]), rng.uniform(y[0], y[-1])

    def ground_at(cx, cy):
        return z[int(round((cy - y[0]) / cell)), int(round((cx - x[0]) / cell))]

    for _ in range(_count(rng, config.mild_hills_per_m2, area)):  # extensive, mild slopes
        (cx, cy), sigma = centre(), rng.uniform(*config.mild_hill_sigma)
        z += rng.uniform(*config.mild_hill_height) * np.exp(
            -((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * sigma**2))
    for _ in range(_count(rng, config.pointed_hills_per_m2, area)):  # small, pointed cones
        (cx, cy), radius = centre(), rng.uniform(*config.pointed_hill_radius)
        rho = np.hypot(xx - cx, yy - cy)
        z += rng.uniform(*config.pointed_hill_height) * np.maximum(0.0, 1.0 - rho / radius)
    for _ in range(_count(rng, config.flagstones_per_m2, area)):  # flat slabs lying on the ground
        cx, cy = centre()
        half_u, half_v = rng.uniform(*config.flagstone_half_side, size=2)
        angle = rng.uniform(0, np.pi)
        u = (xx - cx) * np.cos(angle) + (yy - cy) * np.sin(angle)
        v = -(xx - cx) * np.sin(angle) + (yy - cy) * np.cos(angle)
        top = ground_at(cx, cy) + rng.uniform(*config.flagstone_thickness)
        z = np.where((np.abs(u) <= half_u) & (np.abs(v) <= half_v), np.maximum(z, top), z)
    for _ in range(_count(rng, config.stones_per_m2, area)):  # rounded stones (ellipsoid caps)
        cx, cy = centre()
        a, b = rng.uniform(*config.stone_radius, size=2)
        angle = rng.uniform(0, np.pi)
        u = (xx - cx) * np.cos(angle) + (yy - cy) * np.sin(angle)
        v = -(xx - cx) * np.sin(angle) + (yy - cy) * np.cos(angle)
        q = (u / a) ** 2 + (v / b) ** 2
        cap = ground_at(cx, cy) + rng.uniform(*config.stone_height) * np.sqrt(np.maximum(0.0, 1 - q))
        z = np.where(q < 1, np.maximum(z, cap), z)
    for _ in range(_count(rng, config.depressions_per_m2, area)):
        (cx, cy), radius = centre(), rng.uniform(*config.depression_radius)
        z -= rng.uniform(*config.depression_depth) * _cosine_bump(np.hypot(xx - cx, yy - cy), radius)
    if z.min() >= 0:  # no depression reached below the ground: sink the lowest point a little
        r, c = np.unravel_index(np.argmin(z), z.shape)
        z -= (z.min() + 1e-3) * _cosine_bump(np.hypot(xx - x[c], yy - y[r]), 0.05)
    if z.max() <= 0:
        raise TerrainError("rough terrain has no raised feature; raise the feature counts")
    up, down = config.z_max / z.max(), config.z_min / z.min()
    z = np.where(z > 0, z * up, z * down)
    z[np.unravel_index(np.argmax(z), z.shape)] = config.z_max  # exact extremes despite rounding
    z[np.unravel_index(np.argmin(z), z.shape)] = config.z_min
    params = {"generator": "rough_terrain", "seed": int(seed), "size": [sx, sy],
              "config": dataclasses.asdict(config), "scale_up": float(up), "scale_down": float(down)}
    return Terrain(z=z.astype(np.float32), cell=cell, origin=(float(x[0]), float(y[0])), params=params)


@dataclasses.dataclass(frozen=True, kw_only=True)
class TerrainMakeConfig:
    """What ``foothold terrain make`` builds: the rough mock-up or one primitive variant."""

    kind: str = "rough"  # "rough" | "primitive"
    seed: int = 0  # rough
    size: tuple[float, float] = (1.6, 1.6)  # rough, m
    cell: float = DEFAULT_CELL
    primitive: str = "step"  # primitive
    height: float = 0.02  # primitive, m
    rotation: float = 0.0  # primitive, deg

    def __post_init__(self):
        if self.kind not in ("rough", "primitive"):
            raise field_error(TerrainError, "kind", f"{self.kind!r} is unknown; expected 'rough' or 'primitive'")
        check_int(self.seed, "seed", error=TerrainError, low=0, high=2**32 - 1)
        check_floats(self.size, "size", 2, error=TerrainError, low=0.0, high=ROUGH_MAX_SIDE)
        check_float(validate_cell(self.cell), "cell", error=TerrainError, low=CELL_RANGE[0], high=CELL_RANGE[1])
        validate_primitive(self.primitive, self.height, self.rotation)


def make_terrain(config: TerrainMakeConfig) -> Terrain:
    """Builds the terrain ``config`` describes, centred on the world origin."""
    if config.kind == "rough":
        return rough_terrain(config.seed, config.size, cell=config.cell)
    z = primitive(config.primitive, config.height, config.rotation, cell=config.cell)
    half = -(z.shape[0] // 2) * config.cell
    return Terrain(z=z, cell=config.cell, origin=(half, half),
                   params={"generator": "primitive", "primitive": config.primitive,
                           "height": config.height, "rotation": config.rotation})
