"""Scorer (paper §4.3, eq. (14)): Q, exclusions, argmin, batching, files, runs and CLI."""

import json

import numpy as np
import pytest

from foothold import features, scorer
from foothold.basis import POWER, SIN, DecisionSurface, FeatureBounds, Genes
from foothold.scorer import EXCLUSION, Scorer, ScorerConfig, ScorerFormatError

N = scorer.LOCAL_MAP


def _surface():
    """P = 3 + 2 K1n + 0.5 sin(K2n) with K normalised by the bounds below (P > 0.5 on them)."""
    genes = Genes(np.array([[POWER, POWER, POWER], [POWER, SIN, POWER]]),
                  np.zeros((2, 3)), np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    bounds = FeatureBounds(np.array([-0.1, 0.0, 0.0]), np.array([0.1, 0.2, np.pi]))
    return DecisionSurface(genes, np.array([3.0, 2.0, 0.5]), bounds, {"note": "test"})


def _expected_p(K):
    k1n = 2 * (K[..., 0] + 0.1) / 0.2 - 1
    k2n = 2 * K[..., 1] / 0.2 - 1
    return 3.0 + 2.0 * k1n + 0.5 * np.sin(k2n)


@pytest.fixture
def maps(rng):
    K = np.stack([rng.uniform(-0.09, 0.09, (N, N)), rng.uniform(0.01, 0.19, (N, N)),
                  rng.uniform(0.5, 3.0, (N, N))], axis=-1)
    k4 = np.asarray(features.k4_map((N, N), 0.005, (N // 2, N // 2)))
    return K, k4


def test_q_is_p_plus_k_times_k4_and_argmin(maps):
    K, k4 = maps
    s = Scorer(_surface())
    out = s.select(K[None], k4)
    expected = _expected_p(K) + 8.0 * k4
    np.testing.assert_allclose(out.q[0], expected, rtol=1e-10)
    r, c = np.unravel_index(np.argmin(expected), expected.shape)
    assert out.best_rc[0].tolist() == [r, c] and out.found[0]
    assert np.all(out.verdict == EXCLUSION["ok"])


def test_exclusions_unreachable_weak_unknown(maps):
    K, k4 = maps
    K = K.copy()
    K[0, 0, 1] = 0.5  # K2 outside the learned bounds -> unknown
    p = _expected_p(K)
    expected = p + 8.0 * k4
    threshold = float(np.median(p))
    reachable = np.ones((N, N), bool)
    best = np.unravel_index(np.argmin(np.where(K[..., 1] <= 0.2, expected, np.inf)), (N, N))
    reachable[best] = False  # the best cell is out of the leg's workspace
    out = Scorer(_surface(), ScorerConfig(q_threshold=threshold)).select(K[None], k4, reachable[None])
    verdict = out.verdict[0]
    assert verdict[best] == EXCLUSION["unreachable"]
    assert verdict[0, 0] == EXCLUSION["unknown"]
    weak = (p > threshold) & reachable
    weak[0, 0] = False
    assert np.all(verdict[weak] == EXCLUSION["weak"])
    admissible = verdict == EXCLUSION["ok"]
    chosen = tuple(out.best_rc[0])
    assert admissible[chosen]
    assert out.q[0][chosen] == pytest.approx(expected[admissible].min())
    # nothing admissible: no foothold found
    none = Scorer(_surface(), ScorerConfig(q_threshold=-1e9)).select(K[None], k4)
    assert not none.found[0] and np.isinf(none.best_q[0])


def test_batched_over_maps_and_legs_equals_single_calls(rng, maps):
    _, k4 = maps
    K = np.stack([rng.uniform(-0.09, 0.09, (2, 6, N, N)), rng.uniform(0.0, 0.2, (2, 6, N, N)),
                  rng.uniform(0.5, 3.0, (2, 6, N, N))], axis=-1)
    reachable = rng.uniform(size=(2, 6, N, N)) > 0.3
    s = Scorer(_surface(), ScorerConfig(q_threshold=4.4))
    batched = s.select(K, k4, reachable)
    assert batched.best_rc.shape == (2, 6, 2)
    for i in range(2):
        for leg in range(6):
            one = s.select(K[i, leg][None], k4, reachable[i, leg][None])
            np.testing.assert_array_equal(batched.best_rc[i, leg], one.best_rc[0])
            np.testing.assert_array_equal(batched.verdict[i, leg], one.verdict[0])


def test_pure_float32_path_agrees_with_select(maps):
    import jax

    K, k4 = maps
    s = Scorer(_surface(), ScorerConfig(q_threshold=3.9))
    ref = s.select(K[None], k4)
    pure = jax.jit(lambda sf, K, k4: scorer.assess_local_maps(sf, K, k4, True, k=8.0, q_threshold=3.9))
    out = pure(s.surface_arrays(), np.asarray(K[None], np.float32), np.asarray(k4, np.float32))
    assert out.q.dtype == np.float32
    np.testing.assert_allclose(np.asarray(out.q), ref.q, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(out.best_rc), ref.best_rc)


def test_two_feature_scorer_uses_k1_k2_only(maps):
    K, k4 = maps
    genes = Genes(np.array([[POWER, POWER]]), np.zeros((1, 2)), np.array([[1.0, 0.0]]))
    surface = DecisionSurface(genes, np.array([0.0, 1.0]), FeatureBounds(np.array([-0.1, 0.0]), np.array([0.1, 0.2])))
    s = Scorer(surface, features=("k1", "k2"))
    K_changed = K.copy()
    K_changed[..., 2] = 99.0  # K3 ignored, also for the bounds check
    out = s.select(K_changed[None], k4)
    np.testing.assert_allclose(out.q[0], 2 * (K[..., 0] + 0.1) / 0.2 - 1 + 8 * k4, rtol=1e-10)


def test_save_load_roundtrip(tmp_path, maps):
    K, k4 = maps
    s = Scorer(_surface(), ScorerConfig(q_threshold=3.6, bounds_tolerance=0.05))
    path = tmp_path / "scorer.json"
    s.save(path)
    loaded = Scorer.load(path)
    assert loaded.config == s.config and loaded.features == s.features
    assert loaded.surface.metadata == {"note": "test"}
    np.testing.assert_array_equal(loaded.select(K[None], k4).q, s.select(K[None], k4).q)


def _corrupt(obj, path):
    path.write_text(json.dumps(obj) if not isinstance(obj, str) else obj)
    return path


@pytest.mark.parametrize(
    "edit",
    [
        lambda d: "{not json",
        lambda d: {**d, "format": "something.else"},
        lambda d: {**d, "format_version": 99},
        lambda d: {k: v for k, v in d.items() if k != "surface"},
        lambda d: {**d, "features": ["k1", "k2"]},
        lambda d: {**d, "surface": {**d["surface"], "types": [["power", "cubic", "exp"]] * 2}},
        lambda d: {**d, "surface": {**d["surface"], "coef": [0.1, 2.0]}},
        lambda d: {**d, "surface": {**d["surface"], "b": [[-1.0, 0, 0], [0, 1, 0]]}},
        lambda d: {**d, "k": "eight"},
        lambda d: [1, 2, 3],
    ],
)
def test_malformed_files_raise_scorer_format_error(tmp_path, edit):
    good = Scorer(_surface()).to_dict()
    path = _corrupt(edit(good), tmp_path / "bad.json")
    with pytest.raises(ScorerFormatError):
        Scorer.load(path)


def test_local_maps_match_full_feature_maps(rng):
    z = (rng.normal(size=(40, 50)) * 0.01).astype(np.float32)
    centers = np.array([[20, 25], [0, 49], [3, 3]])
    f = np.array([[-0.04, 0.0, 0.0], [0.0, 0.04, 0.0], [0.03, -0.03, 0.0]])
    K, k4 = scorer.local_maps(z, 0.005, centers, f)
    assert K.shape == (3, N, N, 3) and k4.shape == (N, N)
    full = features.feature_maps(z, 0.005, f[0])
    ref = np.stack([np.asarray(m) for m in full], axis=-1)
    # K1, K2 to the float; K3 to float32 rounding of two separately compiled programs of the
    # same per-cell formula (gathered cells vs the whole grid): 2.4e-7 rad seen
    np.testing.assert_allclose(K[0, ..., :2], ref[13:28, 18:33, :2], atol=1e-7)
    np.testing.assert_allclose(K[0, ..., 2], ref[13:28, 18:33, 2], atol=1e-6)
    full1 = np.stack([np.asarray(m) for m in features.feature_maps(z, 0.005, f[1])], axis=-1)
    np.testing.assert_allclose(K[1, N // 2, N // 2, :2], full1[0, 49, :2], atol=1e-7)
    np.testing.assert_allclose(K[1, N // 2, N // 2, 2], full1[0, 49, 2], atol=1e-6)
    with pytest.raises(ScorerFormatError):
        scorer.local_maps(z, 0.005, np.array([[40, 0]]), f[:1])


@pytest.mark.parametrize("bad", [{"q_threshold": float("nan")}, {"q_threshold": -np.inf},
                                 {"bounds_tolerance": float("nan")}, {"bounds_tolerance": -0.1},
                                 {"bounds_tolerance": 2.0}, {"k": np.inf}, {"k": "8"}])
def test_scorer_config_fields_are_bounded(bad):
    with pytest.raises(ScorerFormatError, match=next(iter(bad))):
        ScorerConfig(**bad)
    assert ScorerConfig(q_threshold=np.inf).q_threshold == np.inf  # no weak-cell exclusion: allowed
