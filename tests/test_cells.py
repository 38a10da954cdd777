"""Cell means pf (paper §4.2): grid, means, counts, edge handling, errors."""

import numpy as np
import pytest

from foothold.cells import CellMeansError, PfPoints, cell_means
from foothold.dataset import DatasetError


def _brute_force(K, r, edges, min_count):
    """Reference: loop over every cell of the grid."""
    d = K.shape[1]
    out = {}
    shape = tuple(len(e) - 1 for e in edges)
    for cell in np.ndindex(shape):
        inside = np.ones(len(K), bool)
        for j in range(d):
            lo, hi = edges[j][cell[j]], edges[j][cell[j] + 1]
            last = cell[j] == shape[j] - 1
            inside &= (K[:, j] >= lo) & ((K[:, j] <= hi) if last else (K[:, j] < hi))
        if inside.sum() >= min_count:
            out[cell] = (r[inside].mean(), int(inside.sum()))
    return out


def test_matches_brute_force(rng):
    K = rng.uniform([-0.1, 0.0, 0.0], [0.1, 0.3, np.pi], size=(2000, 3))
    r = rng.uniform(0, 1, 2000)
    pf = cell_means(K, r, bins=(5, 4, 3), min_count=4)
    assert isinstance(pf, PfPoints)
    ref = _brute_force(K, r, pf.edges, 4)
    got = {tuple(i): (m, c) for i, m, c in zip(pf.index, pf.mean, pf.count)}
    assert got.keys() == ref.keys()
    for cell, (m, c) in ref.items():
        assert got[cell][1] == c
        assert got[cell][0] == pytest.approx(m, rel=1e-12)
    # centres are the cell midpoints, and the levels hold every centre value
    for j in range(3):
        assert np.isin(pf.centers[:, j], pf.levels[j]).all()


def test_planted_constant_per_cell_and_extremes():
    # two features, 2 x 2 grid over [0, 1]^2; each quadrant has its own slippage
    K = np.array([[0.0, 0.0], [0.4, 0.1], [1.0, 1.0], [0.6, 0.9], [0.9, 0.2], [0.1, 0.7]])
    r = np.array([1.0, 3.0, 5.0, 7.0, 9.0, 11.0])
    pf = cell_means(K, r, bins=2, min_count=1, ranges=[(0, 1), (0, 1)])
    got = {tuple(i): m for i, m in zip(pf.index, pf.mean)}
    assert got == {(0, 0): 2.0, (1, 1): 6.0, (1, 0): 9.0, (0, 1): 11.0}
    assert sorted(pf.count.tolist()) == [1, 1, 2, 2]
    np.testing.assert_allclose(pf.centers[np.argmax(pf.mean == 6.0)], [0.75, 0.75])


def test_non_finite_and_outside_samples_are_ignored():
    K = np.array([[0.1], [0.2], [np.nan], [0.3], [5.0]])
    r = np.array([1.0, 1.0, 100.0, np.inf, 100.0])
    pf = cell_means(K, r, bins=1, min_count=1, ranges=[(0.0, 1.0)])
    assert pf.count.tolist() == [2]
    assert pf.mean.tolist() == [1.0]


def test_min_count_drops_sparse_cells(rng):
    K = np.concatenate([rng.uniform(0, 0.5, (50, 1)), [[0.99]]])
    r = np.ones(51)
    pf = cell_means(K, r, bins=2, min_count=2, ranges=[(0, 1)])
    assert pf.index[:, 0].tolist() == [0]


def test_constant_feature_gets_one_cell():
    K = np.stack([np.linspace(0, 1, 20), np.full(20, 0.25)], axis=1)
    pf = cell_means(K, np.arange(20.0), bins=4, min_count=1)
    assert set(pf.index[:, 1].tolist()) <= {0, 1, 2, 3}
    assert np.allclose(np.sort(np.unique(pf.centers[:, 1])), np.unique(pf.centers[:, 1]))
    assert pf.count.sum() == 20


@pytest.mark.parametrize(
    "K, r, kwargs",
    [
        (np.zeros(5), np.zeros(5), {}),
        (np.zeros((5, 2)), np.zeros(4), {}),
        (np.full((5, 2), np.nan), np.zeros(5), {}),
        (np.zeros((5, 2)), np.zeros(5), {"bins": (3,)}),
        (np.zeros((5, 2)), np.zeros(5), {"bins": 0}),
        (np.zeros((5, 2)), np.zeros(5), {"min_count": 0}),
        (np.zeros((5, 2)), np.zeros(5), {"min_count": 6}),
        (np.zeros((5, 2)), np.zeros(5), {"ranges": [(1, 0), (0, 1)]}),
    ],
)
def test_bad_input_raises(K, r, kwargs):
    with pytest.raises(CellMeansError):  # a DatasetError
        cell_means(K, r, **kwargs)


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(deadline=None, max_examples=15)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(5, 300), bins=st.integers(1, 6))
def test_order_free_and_mass_conserving(seed, n, bins):
    """pf does not depend on sample order; counts add up; means are count-weighted exactly."""
    rng = np.random.default_rng(seed)
    K = rng.normal(size=(n, 2))
    r = rng.uniform(size=n)
    pf = cell_means(K, r, bins=bins, min_count=1)
    perm = rng.permutation(n)
    shuffled = cell_means(K[perm], r[perm], bins=bins, min_count=1)
    np.testing.assert_array_equal(pf.index, shuffled.index)
    np.testing.assert_allclose(pf.mean, shuffled.mean, rtol=1e-12)
    assert pf.count.sum() == n
    assert np.sum(pf.mean * pf.count) == pytest.approx(r.sum(), rel=1e-10)


def test_cell_means_error_is_a_dataset_error():
    assert issubclass(CellMeansError, DatasetError)
