"""Scorer (paper §4.3, eq. (14)): Q, exclusions, argmin, batching, files, runs and CLI."""

import json
import os

import numpy as np
import pytest

from foothold import cli, features, scorer
from foothold.basis import POWER, SIN, DecisionSurface, FeatureBounds, Genes
from foothold.evolve import EvolveConfig
from foothold.scorer import EXCLUSION, Scorer, ScorerConfig, ScorerFormatError

N = scorer.LOCAL_MAP


def _surface():
    """P = 0.1 + 2 (K1n - 0) + 0.5 sin(K2n) with K normalised by the bounds below."""
    genes = Genes(np.array([[POWER, POWER, POWER], [POWER, SIN, POWER]]),
                  np.zeros((2, 3)), np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    bounds = FeatureBounds(np.array([-0.1, 0.0, 0.0]), np.array([0.1, 0.2, np.pi]))
    return DecisionSurface(genes, np.array([0.1, 2.0, 0.5]), bounds, {"note": "test"})


def _expected_p(K):
    k1n = 2 * (K[..., 0] + 0.1) / 0.2 - 1
    k2n = 2 * K[..., 1] / 0.2 - 1
    return 0.1 + 2.0 * k1n + 0.5 * np.sin(k2n)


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
    s = Scorer(_surface(), ScorerConfig(q_threshold=1.5))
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
    s = Scorer(_surface(), ScorerConfig(q_threshold=1.0))
    ref = s.select(K[None], k4)
    pure = jax.jit(lambda sf, K, k4: scorer.assess_local_maps(sf, K, k4, True, k=8.0, q_threshold=1.0))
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
    s = Scorer(_surface(), ScorerConfig(q_threshold=0.7, bounds_tolerance=0.05))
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
    np.testing.assert_allclose(K[0], ref[13:28, 18:33], atol=1e-7)
    full1 = np.stack([np.asarray(m) for m in features.feature_maps(z, 0.005, f[1])], axis=-1)
    np.testing.assert_allclose(K[1, N // 2, N // 2], full1[0, 49], atol=1e-7)
    with pytest.raises(ScorerFormatError):
        scorer.local_maps(z, 0.005, np.array([[40, 0]]), f[:1])


def _synthetic_samples(rng, n=4000):
    """Primitive-like samples: peaks / steps (K1 > 0) slip more than holes (K1 < 0) and flat."""
    from foothold.terrain import PRIMITIVES

    kind = rng.integers(0, len(PRIMITIVES), n)
    name = np.array(PRIMITIVES)[kind]
    flat = rng.uniform(size=n) < 0.2
    k1 = np.where(np.isin(name, ["peak", "step", "ridge", "hill"]), rng.uniform(0.0, 0.08, n),
                  rng.uniform(-0.08, 0.0, n))
    k2 = np.abs(k1) + rng.uniform(0.0, 0.02, n)
    k1, k2 = np.where(flat, 0.0, k1), np.where(flat, 0.0, k2)
    k3 = rng.uniform(1.2, 2.0, n)
    slip = 0.05 + 4.0 * np.maximum(k1, 0) + 0.5 * k2 + 0.01 * rng.normal(size=n)
    return {"k1": k1, "k2": k2, "k3": k3, "k4": np.zeros(n), "slippage": slip,
            "status": np.where(rng.uniform(size=n) < 0.02, 1, 0).astype(np.int8),
            "kind": kind, "height": np.where(flat, 0.0, 0.02), "rotation": np.zeros(n),
            "leg": np.zeros(n, np.int8)}


SMALL_FIT = EvolveConfig(population=32, generations=20, chunk=10, n_genes=(3, 5), bins=6,
                         refine_steps=20, min_count=2)


def test_fit_and_score_runs_end_to_end(tmp_path, rng, monkeypatch):
    from foothold import dataset
    from foothold.terrain import Terrain, save_terrain

    samples = _synthetic_samples(rng)
    monkeypatch.setattr(dataset, "load_samples", lambda run_dir: samples)
    config = scorer.FitRunConfig(data="runs/synthetic", features=("k1", "k2"), evolve=SMALL_FIT)
    fitted = scorer.fit_run(config, tmp_path / "fit", progress=False)
    for name in ("scorer.json", "fit.json", "pf.npz", "decision_surface.png", "config.json", "meta.json"):
        assert (tmp_path / "fit" / name).is_file(), name
    report = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert report["primitive_ranking"]["holds"], report["primitive_ranking"]
    assert np.isfinite(fitted.config.q_threshold)

    z = (rng.normal(size=(60, 60)) * 0.003).astype(np.float32)
    z[25:35, 25:35] += 0.02  # a flagstone
    save_terrain(tmp_path / "t.npy", Terrain(z, 0.005, (0.0, 0.0)))
    code = cli.main(["score", "--terrain", str(tmp_path / "t.npy"), "--scorer",
                     str(tmp_path / "fit" / "scorer.json"), "--out", str(tmp_path / "score")])
    assert code == 0
    local = json.loads((tmp_path / "score" / "local_map.json").read_text())
    assert sum(local["verdict_counts"].values()) == N * N
    assert (tmp_path / "score" / "local_map_assessment.png").is_file()
    assert np.load(tmp_path / "score" / "q_map.npy").shape == (60, 60)
    # a malformed scorer ends with a named error and exit code 2, not a traceback
    (tmp_path / "bad.json").write_text("{}")
    assert cli.main(["score", "--terrain", str(tmp_path / "t.npy"), "--scorer",
                     str(tmp_path / "bad.json"), "--out", str(tmp_path / "score2")]) == 2
    # an off-terrain centre or a zero f is refused before the run folder is written
    good = ["score", "--terrain", str(tmp_path / "t.npy"), "--scorer", str(tmp_path / "fit" / "scorer.json")]
    assert cli.main(good + ["--out", str(tmp_path / "score3"), "--center", "5,5"]) == 2
    assert cli.main(good + ["--out", str(tmp_path / "score3"), "--f", "0,0,0"]) == 2
    assert not (tmp_path / "score3").exists()
    assert cli.main(good + ["--out", str(tmp_path / "score3")]) == 0


def test_primitive_ranking_detects_a_wrong_surface(rng):
    samples = _synthetic_samples(rng)
    # a surface that prefers high K1 (peaks) contradicts the paper: the check must say so
    genes = Genes(np.array([[POWER, POWER, POWER]]), np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]]))
    bounds = FeatureBounds(np.array([-0.1, 0.0, 0.0]), np.array([0.1, 0.2, np.pi]))
    wrong = Scorer(DecisionSurface(genes, np.array([0.0, -1.0]), bounds))
    assert not scorer.primitive_ranking(wrong, samples)["holds"]
    right = Scorer(DecisionSurface(genes, np.array([0.0, 1.0]), bounds))
    assert scorer.primitive_ranking(right, samples)["holds"]


@pytest.fixture(scope="module")
def paper_sweep(tmp_path_factory):
    """The `paper` primitive sweep (5,600 trials, about 2 min with MuJoCo C on 2 cores), or the
    sweep run folder named by FOOTHOLD_SWEEP_DIR."""
    data = os.environ.get("FOOTHOLD_SWEEP_DIR")
    if data:
        return data
    from foothold import collect

    out = tmp_path_factory.mktemp("sweep") / "paper"
    return str(collect.collect_primitives("paper", out, backend="c", progress=False, figures=False))


@pytest.mark.slow
@pytest.mark.parametrize("features", [("k1", "k2"), ("k1", "k2", "k3")])
def test_primitive_sweep_ranks_peaks_and_edges_worse_than_holes_and_flat(paper_sweep, features, tmp_path):
    """Acceptance on real data (paper Fig. 7): the surface fitted on the primitive sweep scores
    peaks and step edges worse than holes and flat cells."""
    config = scorer.FitRunConfig(data=paper_sweep, features=features,
                                 evolve=EvolveConfig(generations=200, n_genes=(4, 6, 8)))
    scorer.fit_run(config, tmp_path / "fit", progress=False)
    report = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert report["primitive_ranking"]["holds"], report["primitive_ranking"]
