"""Terrain grids: primitives, rough mock-up, file I/O, PNG import, hfield round trip, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from foothold import cli
from foothold.terrain import (
    DEFAULT_CELL, PRIMITIVES, PRIMITIVE_HEIGHTS, PRIMITIVE_ROTATIONS, Terrain, TerrainError,
    TerrainMakeConfig, from_hfield, load_png, load_terrain, make_terrain, primitive,
    primitive_grid, rough_terrain, save_terrain, to_hfield,
)

REPO = Path(__file__).resolve().parents[1]
CHECKED_IN_ROUGH = REPO / "terrains" / "rough_default.npy"


# --- primitives -----------------------------------------------------------------------------


def test_primitive_names_and_grid():
    assert PRIMITIVES == ("step", "slope", "hole", "peak", "ridge", "groove", "hill")
    assert cli.TERRAIN_PRIMITIVES == PRIMITIVES
    grid = primitive_grid()
    assert len(grid) == 280 == len(set(grid))
    assert {g[0] for g in grid} == set(PRIMITIVES)
    assert sorted({g[1] for g in grid}) == [0.0, 0.01, 0.02, 0.03, 0.04]
    assert sorted({g[2] for g in grid}) == list(range(0, 360, 45))


@pytest.mark.parametrize("kind", PRIMITIVES)
def test_primitive_shape_heights_and_centre(kind):
    for height in PRIMITIVE_HEIGHTS:
        z = primitive(kind, height, 0)
        assert z.shape == (21, 21) and z.dtype == np.float32
        assert np.ptp(z) == pytest.approx(height, abs=1e-7)
        if height == 0:
            assert np.all(z == 0)
    z = primitive(kind, 0.03, 0)
    if kind in ("hole", "peak", "hill"):  # rotationally symmetric bumps: zero at the border
        for edge in (z[0], z[-1], z[:, 0], z[:, -1]):
            assert np.all(edge == 0)
    centre = z[10, 10]
    expected = {"step": 0.03, "slope": 0.015, "hole": -0.03, "peak": 0.03, "ridge": 0.03,
                "groove": -0.03, "hill": 0.03}[kind]
    assert centre == pytest.approx(expected, abs=1e-7)


@pytest.mark.parametrize("kind", PRIMITIVES)
@pytest.mark.parametrize("rotation", PRIMITIVE_ROTATIONS)
def test_primitive_rotation_by_90_is_a_grid_rotation(kind, rotation):
    """Rotations turn counter-clockwise about +z (x towards y). With row = +y and col = +x that
    is np.rot90(..., k=-1) of the array (np.rot90's own direction assumes row 0 on top)."""
    z = primitive(kind, 0.03, rotation)
    np.testing.assert_array_equal(primitive(kind, 0.03, rotation + 90), np.rot90(z, -1))


def test_primitive_rotation_direction():
    """The slope rises along +x at 0 deg and along +y at 90 deg (rows = +y)."""
    z0 = primitive("slope", 0.04, 0)
    z90 = primitive("slope", 0.04, 90)
    assert z0[10, 15] > z0[10, 5] and z0[15, 10] == z0[5, 10]
    assert z90[15, 10] > z90[5, 10] and z90[10, 15] == z90[10, 5]
    z45 = primitive("slope", 0.04, 45)
    assert z45[14, 14] > z45[6, 6] and z45[14, 6] == pytest.approx(z45[6, 14])


def _sphere_rest_height(z: np.ndarray, radius: float = 0.01) -> float:
    """Height of the centre of a sphere lowered onto the grid samples above the centre cell."""
    n = z.shape[0]
    coords = (np.arange(n) - n // 2) * DEFAULT_CELL
    d2 = coords[None, :] ** 2 + coords[:, None] ** 2
    under = d2 < radius**2
    return float(np.max(z[under] + np.sqrt(radius**2 - d2[under])))


def test_primitive_sizes_against_a_1cm_foot():
    """A 1 cm sphere sits in the hole (its centre ends 3 cm below where flat ground holds it) and
    the peak's flanks (slope 2 at 4 cm, 63 deg) are steeper than a friction cone of mu = 1."""
    flat = _sphere_rest_height(np.zeros((21, 21)))
    assert flat == pytest.approx(0.01)
    assert _sphere_rest_height(primitive("hole", 0.04, 0)) < flat - 0.025
    assert _sphere_rest_height(primitive("groove", 0.04, 0)) < flat - 0.01
    peak = primitive("peak", 0.04, 0)
    assert (peak[10, 10] - peak[10, 11]) / DEFAULT_CELL == pytest.approx(2.0, rel=1e-5)
    ridge = primitive("ridge", 0.04, 0)
    assert (ridge[10, 10] - ridge[10, 11]) / DEFAULT_CELL == pytest.approx(2.0, rel=1e-5)


@pytest.mark.parametrize(
    "kind, height, rotation",
    [("cone", 0.01, 0), ("step", -0.01, 0), ("step", 0.05, 0), ("step", np.nan, 0),
     ("step", 0.01, 30), ("step", 0.01, 22.5), ("step", 0.01, np.inf), ("step", "high", 0)],
)
def test_primitive_bad_input(kind, height, rotation):
    with pytest.raises(TerrainError):
        primitive(kind, height, rotation)


def test_primitive_bad_cell():
    for cell in (0.0, -0.005, np.nan):
        with pytest.raises(TerrainError):
            primitive("step", 0.01, 0, cell=cell)
    assert primitive("hill", 0.02, -90).shape == (21, 21)  # negative multiples of 45 are fine
    assert primitive("hill", 0.02, 0, cell=0.0025).shape == (43, 43)


# --- rough terrain --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def rough():
    return rough_terrain()


def test_rough_terrain_extremes_size_and_seed(rough):
    assert rough.z.max() == np.float32(0.087) and rough.z.min() == np.float32(-0.0035)
    x0, x1, y0, y1 = rough.extent
    assert (x0, x1, y0, y1) == pytest.approx((-0.8, 0.8, -0.8, 0.8))
    # a 1 m x 1 m square around the centre plus half the 33 cm robot footprint stays on the map
    assert x1 - 0.5 - 0.165 > 0 and y1 - 0.5 - 0.165 > 0
    np.testing.assert_array_equal(rough_terrain(seed=0).z, rough.z)
    other = rough_terrain(seed=1)
    assert not np.array_equal(other.z, rough.z)
    assert other.z.max() == np.float32(0.087) and other.z.min() == np.float32(-0.0035)


def test_rough_terrain_has_its_features(rough):
    """Flagstones (flat tops with sharp edges), mild hills, pointed features, depressions."""
    z = rough.z.astype(np.float64)
    step = np.abs(np.diff(z, axis=1))
    assert np.mean(step < 1e-9) > 0.05  # flat flagstone tops
    assert np.mean(step > 0.005) > 0.001  # sharp edges (flagstones, stones, cones)
    assert np.mean(z < 0) > 0.001  # depressions
    assert np.median(z) > 0.003  # extensive hills lift most of the ground


def test_checked_in_rough_terrain_matches_generator(rough):
    stored = load_terrain(CHECKED_IN_ROUGH)
    np.testing.assert_array_equal(stored.z, rough.z)
    assert stored.cell == rough.cell and stored.origin == pytest.approx(rough.origin)
    assert stored.params["generator"] == "rough_terrain" and stored.params["seed"] == 0


def test_rough_terrain_bad_input():
    with pytest.raises(TerrainError):
        rough_terrain(size=(0.001, 1.0))
    with pytest.raises(TerrainError):
        rough_terrain(cell=0)
    with pytest.raises(TerrainError):
        rough_terrain(size="big")


# --- file I/O -------------------------------------------------------------------------------


def test_save_load_round_trip(tmp_path, rng):
    terrain = Terrain(z=rng.normal(size=(7, 9)) * 0.01, cell=0.004, origin=(0.25, -1.5),
                      params={"generator": "test", "n": 3})
    path = save_terrain(tmp_path / "t.npy", terrain)
    meta = json.loads((tmp_path / "t.json").read_text())
    assert meta["units"] == "m" and meta["shape"] == [7, 9] and meta["cell"] == 0.004
    for name in ("t.npy", "t.json"):
        back = load_terrain(tmp_path / name)
        np.testing.assert_array_equal(back.z, terrain.z)
        assert back.cell == 0.004 and back.origin == (0.25, -1.5) and back.params["n"] == 3
    assert path == tmp_path / "t.npy"


def test_load_refuses_missing_or_mismatched_sidecar(tmp_path):
    terrain = Terrain(z=np.zeros((5, 5)))
    save_terrain(tmp_path / "a.npy", terrain)
    save_terrain(tmp_path / "b.npy", Terrain(z=np.ones((5, 5))))
    (tmp_path / "a.json").replace(tmp_path / "c.json")
    with pytest.raises(TerrainError, match="sidecar"):
        load_terrain(tmp_path / "a.npy")
    np.save(tmp_path / "c.npy", np.zeros((6, 5), np.float32))
    with pytest.raises(TerrainError, match="grid"):
        load_terrain(tmp_path / "c.npy")
    (tmp_path / "b.json").replace(tmp_path / "d.json")  # same shape, other heights
    np.save(tmp_path / "d.npy", np.zeros((5, 5), np.float32))
    with pytest.raises(TerrainError, match="checksum"):
        load_terrain(tmp_path / "d.npy")
    with pytest.raises(TerrainError, match="not found"):
        load_terrain(tmp_path / "missing.npy")
    with pytest.raises(TerrainError):
        save_terrain(tmp_path / "t.txt", terrain)


def test_failed_save_keeps_the_old_file(tmp_path, monkeypatch):
    save_terrain(tmp_path / "t.npy", Terrain(z=np.zeros((5, 5))))
    import foothold.runs as runs

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(runs, "atomic_write_json", broken)
    with pytest.raises(OSError):
        save_terrain(tmp_path / "t.npy", Terrain(z=np.ones((5, 5))))
    # heights were replaced but the sidecar was not: load refuses the pair instead of lying
    with pytest.raises(TerrainError, match="checksum"):
        load_terrain(tmp_path / "t.npy")


def test_load_png(tmp_path):
    from PIL import Image

    grey = np.zeros((4, 6), np.uint8)
    grey[0, :] = 255  # top image row = far +y side
    Image.fromarray(grey).save(tmp_path / "g8.png")
    terrain = load_png(tmp_path / "g8.png", 0.05, cell=0.01, origin=(1.0, 2.0), z_offset=-0.01)
    assert terrain.shape == (4, 6) and terrain.cell == 0.01 and terrain.origin == (1.0, 2.0)
    np.testing.assert_allclose(terrain.z[-1], 0.04, atol=1e-7)  # last row = +y
    np.testing.assert_allclose(terrain.z[:-1], -0.01, atol=1e-7)
    deep = np.full((3, 3), 65535, np.uint16)
    deep[1, 1] = 0
    Image.fromarray(deep).save(tmp_path / "g16.png")
    z16 = load_png(tmp_path / "g16.png", 0.02).z
    assert z16[0, 0] == pytest.approx(0.02) and z16[1, 1] == 0
    Image.fromarray(np.stack([grey] * 3, -1)).save(tmp_path / "rgb_grey.png")
    np.testing.assert_array_equal(load_png(tmp_path / "rgb_grey.png", 0.05).z, load_png(tmp_path / "g8.png", 0.05).z)
    colour = np.zeros((3, 3, 3), np.uint8)
    colour[..., 0] = 200
    Image.fromarray(colour).save(tmp_path / "colour.png")
    with pytest.raises(TerrainError, match="colour"):
        load_png(tmp_path / "colour.png", 0.05)
    with pytest.raises(TypeError):
        load_png(tmp_path / "g8.png")  # the vertical scale is required
    for scale in (0.0, -1.0, np.nan):
        with pytest.raises(TerrainError):
            load_png(tmp_path / "g8.png", scale)
    with pytest.raises(TerrainError):
        load_png(tmp_path / "missing.png", 0.05)


# --- hfield, validation ---------------------------------------------------------------------


def test_hfield_round_trip(rough):
    back = from_hfield(to_hfield(rough))
    np.testing.assert_allclose(back.z, rough.z, atol=float(np.ptp(rough.z)) * 2e-7)
    assert back.cell == pytest.approx(rough.cell) and back.origin == pytest.approx(rough.origin)
    patch = Terrain(z=primitive("hole", 0.03, 45), origin=(-0.05, -0.05))
    back = from_hfield(to_hfield(patch, z_min=-0.04, elevation=0.08))
    np.testing.assert_allclose(back.z, patch.z, atol=0.08 * 2e-7)


@pytest.mark.parametrize(
    "z, cell",
    [(np.full((4, 4), np.nan), DEFAULT_CELL), (np.array([[0, np.inf, 0]] * 3), DEFAULT_CELL),
     (np.zeros(9), DEFAULT_CELL), (np.zeros((3, 3, 3)), DEFAULT_CELL), (np.zeros((4, 4)), 0.0),
     (np.zeros((4, 4)), -0.01)],
)
def test_terrain_bad_input(z, cell):
    with pytest.raises(TerrainError):
        Terrain(z=z, cell=cell)


def test_make_terrain_and_cli(tmp_path, capsys):
    patch = make_terrain(TerrainMakeConfig(kind="primitive", primitive="ridge", height=0.02,
                                           rotation=135))
    np.testing.assert_array_equal(patch.z, primitive("ridge", 0.02, 135))
    assert patch.xy_of(np.array([10, 10])) == pytest.approx((0.0, 0.0))  # centred on the origin
    with pytest.raises(TerrainError):
        make_terrain(TerrainMakeConfig(kind="lunar"))
    out = tmp_path / "p.npy"
    assert cli.main(["terrain", "make", "--kind", "primitive", "--primitive", "peak",
                     "--height", "0.03", "--rotation", "45", "--out", str(out)]) == 0
    np.testing.assert_array_equal(load_terrain(out).z, primitive("peak", 0.03, 45))
    assert cli.main(["terrain", "make", "--kind", "primitive", "--rotation", "30",
                     "--out", str(tmp_path / "bad.npy")]) == 2
    assert "multiple of 45" in capsys.readouterr().err
    assert not (tmp_path / "bad.npy").exists()


def test_terrain_show_and_gallery_write_pictures(tmp_path):
    save_terrain(tmp_path / "hill.npy", make_terrain(TerrainMakeConfig(kind="primitive",
                                                                       primitive="hill")))
    out = tmp_path / "show"
    assert cli.main(["terrain", "show", "--terrain", str(tmp_path / "hill.npy"), "--out", str(out),
                     "--f", "0", "1", "0"]) == 0
    for name in ("terrain.png", "features.png", "config.json", "meta.json"):
        assert (out / name).stat().st_size > 0
    maps = np.load(out / "features.npz")
    assert maps["k1"].shape == (21, 21) and float(maps["k1"][10, 10]) > 0  # top of the hill
    assert cli.main(["terrain", "gallery", "--out", str(tmp_path / "gallery.png")]) == 0
    assert (tmp_path / "gallery.png").read_bytes()[:4] == b"\x89PNG"


# --- sidecar checksum, dtype, plausible ranges (issue 14) --------------------------------


def _pair_bytes(tmp_path, name="t"):
    return {p: (tmp_path / f"{name}{p}").read_bytes() for p in (".npy", ".json")}


@pytest.mark.parametrize("edit, value", [("cell", 5.0), ("cell", 0.0051), ("origin", [0.0, 0.1]),
                                         ("dtype", "float64"), ("params", {"generator": "other"})])
def test_the_checksum_covers_the_sidecar(tmp_path, edit, value):
    save_terrain(tmp_path / "t.npy", Terrain(z=np.zeros((5, 5))))
    meta = json.loads((tmp_path / "t.json").read_text())
    meta[edit] = value
    (tmp_path / "t.json").write_text(json.dumps(meta))
    before = _pair_bytes(tmp_path)
    with pytest.raises(TerrainError, match="checksum|dtype"):
        load_terrain(tmp_path / "t.npy")
    assert _pair_bytes(tmp_path) == before  # a refused load changes nothing


def test_heights_of_another_dtype_are_refused(tmp_path):
    z = primitive("peak", 0.03, 0)
    save_terrain(tmp_path / "t.npy", Terrain(z=z))
    np.save(tmp_path / "t.npy", np.round(z * 1000).astype(np.int64))  # millimetres, int64
    with pytest.raises(TerrainError, match="int64 heights but its sidecar says float32"):
        load_terrain(tmp_path / "t.npy")


def test_implausible_terrains_are_refused(tmp_path):
    from foothold import terrain

    z = np.zeros((5, 5), np.float32)
    z[2, 3] = 1e6
    with pytest.raises(TerrainError, match="within \\+-1.0 m"):
        Terrain(z=z)
    # a pair whose checksum was forged to match is still refused, by the range
    meta = {"format": terrain.TERRAIN_FORMAT, "units": "m", "dtype": "float32", "cell": 0.005,
            "origin": [0.0, 0.0], "shape": [5, 5], "params": {}}
    meta["sha256"] = terrain._digest(meta, z)
    np.save(tmp_path / "t.npy", z)
    (tmp_path / "t.json").write_text(json.dumps(meta))
    with pytest.raises(TerrainError, match="t.npy: z holds a height of 1e\\+06 m"):
        load_terrain(tmp_path / "t.npy")
    for bad in ({"cell": 5.0}, {"cell": 1e-6}, {"origin": (1e9, 0.0)}, {"origin": (0.0,)}):
        with pytest.raises(TerrainError):
            Terrain(z=np.zeros((5, 5)), **bad)
    with pytest.raises(TerrainError, match="cells, more than"):
        terrain.check_grid_size(4096, 4096)
    with pytest.raises(TerrainError, match="size"):
        rough_terrain(size=(1000.0, 1000.0))  # refused before 298 GiB are asked for
    with pytest.raises(TerrainError, match="smaller than 3 x 3"):
        rough_terrain(size=(0.0, 1.0))
    with pytest.raises(TerrainError, match="features over"):  # refused in microseconds, not hours
        rough_terrain(size=(4.0, 4.0), config=terrain.RoughTerrainConfig(stones_per_m2=500.0))
    for bad in ({"z_max": 0.0}, {"z_min": 0.0}, {"z_max": 2.0}, {"stones_per_m2": 1e9},
                {"stone_radius": (0.03, 0.01)}, {"mild_hill_sigma": (0.0, 1.0)}):
        with pytest.raises(TerrainError, match=next(iter(bad))):
            terrain.RoughTerrainConfig(**bad)


def test_an_old_sidecar_is_refused_with_a_way_out(tmp_path):
    save_terrain(tmp_path / "t.npy", Terrain(z=np.zeros((5, 5))))
    meta = json.loads((tmp_path / "t.json").read_text())
    meta["format"] = "foothold-terrain/1"
    (tmp_path / "t.json").write_text(json.dumps(meta))
    with pytest.raises(TerrainError, match="foothold-terrain/1 .*terrain make"):
        load_terrain(tmp_path / "t.npy")


def test_terrain_cli_bounds_name_their_flags(tmp_path, capsys):
    for args, flag in ([["--size", "1000", "1000"], "--size"], [["--cell", "5"], "--cell"],
                       [["--seed", "-1"], "--seed"], [["--size", "nan", "1"], "--size"],
                       [["--kind", "primitive", "--height", "0.5"], "--height"]):
        assert cli.main(["terrain", "make", "--out", str(tmp_path / "t.npy"), *args]) == 2
        err = capsys.readouterr().err
        assert f"{flag}: " in err and len(err.strip().splitlines()) == 1
    save_terrain(tmp_path / "hill.npy", make_terrain(TerrainMakeConfig(kind="primitive", primitive="hill")))
    for f in (["1e300", "0", "0"], ["nan", "0", "0"], ["1e-300", "0", "0"]):
        assert cli.main(["terrain", "show", "--terrain", str(tmp_path / "hill.npy"),
                         "--out", str(tmp_path / "show"), "--f", *f]) == 2
        assert "--f: " in capsys.readouterr().err
    assert not (tmp_path / "show").exists()
    (tmp_path / "gallery").mkdir()
    assert cli.main(["terrain", "gallery", "--out", str(tmp_path / "gallery")]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert cli.main(["terrain", "make", "--out", str(tmp_path / "hill.npy" / "x.npy")]) == 2  # under a file
    assert "lies under" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gallery", "hill.json", "hill.npy"]


@pytest.mark.parametrize("offset", [0, 6, 8, 9, 20, 60, 127, 200])
def test_a_damaged_npy_header_is_a_terrain_error(tmp_path, offset):
    """A flipped byte in the .npy (magic, header length, header text, data) is refused by name:
    numpy's header parser can raise tokenize.TokenError or SyntaxError for a damaged header."""
    save_terrain(tmp_path / "t.npy", Terrain(z=np.zeros((6, 9))))
    data = bytearray((tmp_path / "t.npy").read_bytes())
    data[offset] ^= 0x5A
    (tmp_path / "t.npy").write_bytes(bytes(data))
    with pytest.raises(TerrainError):
        load_terrain(tmp_path / "t.npy")
