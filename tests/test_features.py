"""K1..K4 feature maps (paper eqs. (1)-(5)) against the numpy reference, and their properties."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from foothold.features import (
    FeatureError, FeatureMaps, RING_OFFSETS, cell_features, feature_maps, feature_maps_numpy, k4_map,
)
from foothold.terrain import TerrainError, primitive

CELL = 0.005  # m
HEIGHT_TOL = 1e-6  # m: K1, K2 of cm-scale terrains in float32
ANGLE_TOL = 1e-5  # rad: K3 in float32
COS_TOL = 5e-7  # K3's cosine in float32: a few ulps of numbers near 1
# f directions away from the half-way ties between two neighbour directions (22.5 deg + k 45 deg)
F_SAMPLES = [(1.0, 0.3, 0.1), (-0.2, 1.0, -0.5), (0.3, -0.7, 0.0), (-1.0, -0.9, 0.2), (0, 0, 1),
             (0, 0, -2.0), (0.01, 0, 0), (0, -1, 0)]


def _angles_close(got, want) -> None:
    """K3 against a reference: ``ANGLE_TOL``, plus what ``COS_TOL`` of round-off in the cosine
    becomes through arccos, whose slope 1 / sin(alpha) is steep near 0 and pi (at most
    sqrt(2 COS_TOL) where sin(alpha) = 0)."""
    want = np.asarray(want, np.float64)
    spread = np.minimum(COS_TOL / np.maximum(np.sin(want), 1e-12), np.sqrt(2 * COS_TOL))
    np.testing.assert_array_less(np.abs(np.asarray(got, np.float64) - want), ANGLE_TOL + spread)


def _close(maps: FeatureMaps, ref: FeatureMaps) -> None:
    np.testing.assert_allclose(maps.k1, ref.k1, atol=HEIGHT_TOL)
    np.testing.assert_allclose(maps.k2, ref.k2, atol=HEIGHT_TOL)
    _angles_close(maps.k3, ref.k3)


@pytest.fixture
def rough(rng):
    return (rng.normal(size=(23, 31)) * 0.01).astype(np.float32)


@pytest.mark.parametrize("f", F_SAMPLES)
def test_matches_numpy_reference(rough, f):
    maps = feature_maps(rough, CELL, f)
    assert maps.k1.shape == maps.k2.shape == maps.k3.shape == rough.shape
    _close(maps, feature_maps_numpy(rough, CELL, f))


def test_reference_k1_k2_by_definition(rough):
    """Eqs. (1)-(2) written out for one interior cell, against both implementations."""
    r, c = 7, 12
    nbs = [rough[r + dr, c + dc] for dr, dc in RING_OFFSETS]
    k1 = sum(rough[r, c] - nb for nb in nbs)
    k2 = sum(abs(rough[r, c] - nb) for nb in nbs)
    for maps in (feature_maps(rough, CELL, (1, 0, 0)), feature_maps_numpy(rough, CELL, (1, 0, 0))):
        assert float(maps.k1[r, c]) == pytest.approx(float(k1), abs=HEIGHT_TOL)
        assert float(maps.k2[r, c]) == pytest.approx(float(k2), abs=HEIGHT_TOL)


def test_reference_k3_by_definition_for_one_cell(rough):
    """Eqs. (3)-(4) with np.cross for one cell and f pointing north-east: the five consecutive
    neighbours (counter-clockwise) centred on NE are SE, E, NE, N, NW."""
    r, c = 9, 5
    f = np.array([1.0, 1.1, -0.3])
    order = [7, 0, 1, 2, 3]  # SE, E, NE, N, NW
    s = [np.array([RING_OFFSETS[k][1] * CELL, RING_OFFSETS[k][0] * CELL,
                   rough[r + RING_OFFSETS[k][0], c + RING_OFFSETS[k][1]] - rough[r, c]])
         for k in order]
    n = sum(np.cross(s[i], s[i + 1]) for i in range(4))
    assert n[2] > 0
    alpha = np.arccos(n @ f / np.linalg.norm(n) / np.linalg.norm(f))
    assert float(feature_maps(rough, CELL, f).k3[r, c]) == pytest.approx(alpha, abs=ANGLE_TOL)


def test_flat_ground():
    flat = np.full((9, 9), 0.02, np.float32)
    for f in [(1, 0, 0), (0.3, -0.8, 0), (-1, 1, 0)]:
        maps = feature_maps(flat, CELL, f)
        assert np.all(np.asarray(maps.k1) == 0) and np.all(np.asarray(maps.k2) == 0)
        np.testing.assert_allclose(maps.k3, np.pi / 2, atol=ANGLE_TOL)
    # a vertical push has no sector: full-ring normal, straight down onto flat ground -> pi
    np.testing.assert_allclose(feature_maps(flat, CELL, (0, 0, -1)).k3, np.pi, atol=1e-3)
    np.testing.assert_allclose(feature_maps(flat, CELL, (0, 0, 2)).k3, 0.0, atol=1e-3)


@pytest.mark.parametrize("slope", [0.1, 0.5, 1.0])
@pytest.mark.parametrize("direction_deg", [0, 90, 135, 200, 300])
def test_tilted_plane(slope, direction_deg):
    """Plane rising with slope s along f: K1 = 0, K2 > 0, K3 = pi/2 + atan(s) (interior cells;
    the border cells see edge padding)."""
    theta = np.deg2rad(direction_deg)
    u = np.array([np.cos(theta), np.sin(theta)])
    coords = np.arange(11) * CELL
    x, y = np.meshgrid(coords, coords)  # x along columns, y along rows
    z = (slope * (x * u[0] + y * u[1])).astype(np.float32)
    maps = feature_maps(z, CELL, (u[0], u[1], 0.0))
    inner = (slice(1, -1), slice(1, -1))
    np.testing.assert_allclose(maps.k1[inner], 0.0, atol=HEIGHT_TOL)
    assert np.all(np.asarray(maps.k2[inner]) > 0)
    np.testing.assert_allclose(maps.k3[inner], np.pi / 2 + np.arctan(slope), atol=ANGLE_TOL)
    # downhill movement meets the surface at pi/2 - atan(s)
    down = feature_maps(z, CELL, (-u[0], -u[1], 0.0))
    np.testing.assert_allclose(down.k3[inner], np.pi / 2 - np.arctan(slope), atol=ANGLE_TOL)


def test_hole_and_peak_signs():
    for depth in (0.01, 0.04):
        assert float(feature_maps(primitive("hole", depth, 0), CELL, (1, 0, 0)).k1[10, 10]) < 0
        assert float(feature_maps(primitive("peak", depth, 0), CELL, (1, 0, 0)).k1[10, 10]) > 0
        assert float(feature_maps(primitive("groove", depth, 0), CELL, (1, 0, 0)).k1[10, 10]) < 0
        assert float(feature_maps(primitive("ridge", depth, 45), CELL, (1, 0, 0)).k1[10, 10]) > 0
    pit = np.zeros((5, 5), np.float32)
    pit[2, 2] = -0.01
    maps = feature_maps(pit, CELL, (1, 0, 0))
    assert float(maps.k1[2, 2]) == pytest.approx(-0.08, abs=HEIGHT_TOL)
    assert float(maps.k2[2, 2]) == pytest.approx(0.08, abs=HEIGHT_TOL)


def test_edge_padding_never_wraps():
    """A tall column on the east border must not leak into the west border's features."""
    z = np.zeros((7, 7), np.float32)
    z[:, -1] = 0.05
    maps = feature_maps(z, CELL, (-1, 0, 0))
    np.testing.assert_array_equal(np.asarray(maps.k2[:, 0]), 0.0)
    # border cell of the tall column: its missing east neighbours replicate its own height
    assert float(maps.k1[3, -1]) == pytest.approx(3 * 0.05, abs=HEIGHT_TOL)


@settings(deadline=None, max_examples=8)
@given(
    seed=st.integers(0, 2**31 - 1),
    offset=st.floats(-0.5, 0.5),
    f=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
        lambda v: np.hypot(v[0], v[1]) > 0.1),
)
def test_offset_invariance_and_rotation_equivariance(seed, offset, f):
    z = (np.random.default_rng(seed).normal(size=(12, 12)) * 0.01).astype(np.float32)
    f = np.array(f, np.float32)
    base = feature_maps(z, CELL, f)
    # a constant height offset changes nothing (float32 of heights near 0.5 m: ~1e-7 m rounding)
    shifted = feature_maps(z + np.float32(offset), CELL, f)
    np.testing.assert_allclose(shifted.k1, base.k1, atol=1e-5)
    np.testing.assert_allclose(shifted.k2, base.k2, atol=1e-5)
    np.testing.assert_allclose(shifted.k3, base.k3, atol=2e-3)
    # rotating the world 90 deg counter-clockwise about +z: z -> rot90(z, -1) (row = +y, col = +x),
    # f -> (-fy, fx, fz); every map rotates with it
    rotated = feature_maps(np.rot90(z, -1), CELL, np.array([-f[1], f[0], f[2]]))
    for got, want in zip(rotated[:2], base[:2]):  # K1, K2 (m)
        np.testing.assert_allclose(got, np.rot90(np.asarray(want), -1), atol=1e-5)
    _angles_close(rotated.k3, np.rot90(np.asarray(base.k3), -1))


def test_cell_features_equal_the_maps(rough):
    rng = np.random.default_rng(1)
    rc = np.stack([rng.integers(0, rough.shape[0], 40), rng.integers(0, rough.shape[1], 40)], -1)
    rc[:4] = [[0, 0], [0, rough.shape[1] - 1], [rough.shape[0] - 1, 0], [5, 6]]  # corners too
    f = rng.normal(size=(40, 3))
    got = np.asarray(cell_features(rough, CELL, rc, f))
    assert got.shape == (40, 3)
    for i in range(40):
        maps = feature_maps(rough, CELL, f[i])
        want = [float(m[rc[i, 0], rc[i, 1]]) for m in maps]
        np.testing.assert_allclose(got[i], want, atol=ANGLE_TOL)


def test_vmap_and_jit_parity(rough):
    zs = jnp.stack([jnp.asarray(rough), jnp.asarray(rough) * 2 + 0.1])
    fs = jnp.array([[1.0, 0.2, 0.0], [0.0, -1.0, 0.4], [0.0, 0.0, 1.0]])
    over_z = jax.vmap(feature_maps, in_axes=(0, None, None))(zs, CELL, fs[0])
    over_f = jax.jit(jax.vmap(feature_maps, in_axes=(None, None, 0)))(rough, CELL, fs)
    for b in range(2):
        _close(FeatureMaps(*(m[b] for m in over_z)), feature_maps(np.asarray(zs[b]), CELL, fs[0]))
    for b in range(3):
        _close(FeatureMaps(*(m[b] for m in over_f)), feature_maps(rough, CELL, fs[b]))


def test_k4_map():
    k4 = np.asarray(k4_map((15, 15), CELL, (7, 7)))
    assert k4.shape == (15, 15) and k4[7, 7] == 0
    assert k4[7, 14] == pytest.approx(7 * CELL) and k4[0, 0] == pytest.approx(np.hypot(7, 7) * CELL)
    off_centre = np.asarray(k4_map((4, 6), 0.01, (0, 5)))
    assert off_centre[3, 1] == pytest.approx(np.hypot(3, 4) * 0.01)


@pytest.mark.parametrize(
    "z, cell, f, error",
    [
        (np.full((5, 5), np.nan), CELL, (1, 0, 0), TerrainError),
        (np.zeros(5), CELL, (1, 0, 0), TerrainError),
        (np.zeros((5, 5)), 0.0, (1, 0, 0), TerrainError),
        (np.zeros((5, 5)), -CELL, (1, 0, 0), TerrainError),
        (np.zeros((5, 5)), CELL, (0, 0, 0), FeatureError),
        (np.zeros((5, 5)), CELL, (1, 0), FeatureError),
        (np.zeros((5, 5)), CELL, (1, np.inf, 0), FeatureError),
    ],
)
def test_bad_input(z, cell, f, error):
    with pytest.raises(error):
        feature_maps(z, cell, f)
    with pytest.raises(error):
        feature_maps_numpy(z, cell, f)


@pytest.mark.parametrize("f, accepted", [
    ((10.0, 0.0, 0.0), True),
    ((6.0, 8.0, 0.0), True),
    ((1e-6, 0.0, 0.0), True),
    ((10.0, 1e-7, 1e-7), False),  # |f| = 10 + 1e-15: one ulp past the bound, which a scaled norm rounds to 10
    ((np.nextafter(10.0, 11.0), 0.0, 0.0), False),
    ((np.nextafter(1e-6, 0.0), 0.0, 0.0), False),
    ((1e200, 1e200, 0.0), False),
])
def test_movement_length_bounds_are_exact(f, accepted):
    """check_f accepts f exactly when its correctly rounded length lies in F_NORM_RANGE, so the
    CLI's --f and the configs' f agree with the documented bounds to the last bit."""
    from foothold import features

    assert (math.hypot(*f) <= 10.0 and math.hypot(*f) >= 1e-6) == accepted
    if accepted:
        features.check_f(f)
    else:
        with pytest.raises(FeatureError, match="a foot movement must be") as info:
            features.check_f(f)
        assert "length 10 m" not in str(info.value)  # a length past 10 is not printed as 10


def test_a_movement_longer_than_float64_is_refused_by_name_without_a_warning():
    """A length past float64's range (each component finite) is refused like any other length
    past 10 m, and numpy's overflow warning does not leak to the user."""
    import warnings

    from foothold import features

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(FeatureError, match="has length inf m; a foot movement must be"):
            features.check_f((1.5e308, 1.5e308, 0.0))


def test_cell_features_bad_cells(rough):
    with pytest.raises(FeatureError, match="off the"):
        cell_features(rough, CELL, np.array([[0, 31]]), np.array([[1.0, 0, 0]]))
    with pytest.raises(FeatureError, match="integer"):
        cell_features(rough, CELL, np.array([[0.5, 3]]), np.array([[1.0, 0, 0]]))
    with pytest.raises(FeatureError, match="shape"):
        cell_features(rough, CELL, np.array([[0, 3]]), np.array([[1.0, 0, 0], [1, 0, 0]]))
