"""The fit and score stages (foothold.fit, foothold.score): run folders, the CLI, the primitive
ranking check, and its acceptance on the paper sweep (slow)."""

import json
import os

import numpy as np
import pytest

from foothold import cli, fit, scorer
from foothold.basis import POWER, DecisionSurface, FeatureBounds, Genes
from foothold.evolve import EvolveConfig
from foothold.scorer import Scorer

N = scorer.LOCAL_MAP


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
    monkeypatch.setattr(dataset, "feature_surface", lambda run_dir: {"surface": "foot", "foot_radius": 0.008})
    config = fit.FitRunConfig(data="runs/synthetic", features=("k1", "k2"), evolve=SMALL_FIT)
    fitted = fit.fit_run(config, tmp_path / "fit", progress=False)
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
    assert not fit.primitive_ranking(wrong, samples)["holds"]
    right = Scorer(DecisionSurface(genes, np.array([0.0, 1.0]), bounds))
    assert fit.primitive_ranking(right, samples)["holds"]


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
    config = fit.FitRunConfig(data=paper_sweep, features=features,
                                 evolve=EvolveConfig(generations=200, n_genes=(4, 6, 8)))
    fit.fit_run(config, tmp_path / "fit", progress=False)
    report = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert report["primitive_ranking"]["holds"], report["primitive_ranking"]


# --- sizes bounded against the data; no foothold reported as none (issue 14) -------------

@pytest.mark.parametrize("flags, message", [
    # 3 x 3 cells of (K1, K2): at most 9 pf points
    (["--features", "k1,k2", "--bins", "3", "--genes", "200"],
     "--genes: n_genes m = 200 needs at least 202 training pf points"),
    (["--features", "k1,k2", "--bins", "3", "--genes", "4,40"], "m = 40 needs at least 42 training pf points"),
    (["--genes", "200"], "--genes: n_genes too large"),  # enough pf points, too much memory
    (["--bins", "100000"], "--bins: bins must be in [1, 1024]"),
    (["--bins", "1000", "--genes", "2"], "--bins: bins too large"),
    (["--refine-steps", "-5"], "--refine-steps: refine_steps must be in [0, "),
    (["--seed", "-1"], "--seed: seed must be in [0, "),
    (["--population", "7"], "--population: population must be even"),
    (["--threshold-quantile", "nan"], "--threshold-quantile: threshold_quantile must be finite"),
])
def test_fit_sizes_are_refused_before_the_run_folder(tmp_path, rng, monkeypatch, capsys, flags, message):
    from foothold import bounds, dataset

    samples = _synthetic_samples(rng)
    monkeypatch.setattr(dataset, "load_samples", lambda run_dir: samples)
    monkeypatch.setattr(bounds, "memory_budget", lambda: 8 * 2**30)  # the same on every machine
    out = tmp_path / "fit"
    assert cli.main(["fit", "--data", "synthetic", "--out", str(out), "--no-progress", *flags]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_fit_memory_estimate_grows_with_genes_and_bins():
    from foothold import evolve

    small = sum(evolve.fit_memory_bytes(3, 12, 256, 12))
    assert small < 2**30  # the paper preset fits in well under a GiB
    assert sum(evolve.fit_memory_bytes(3, 12, 256, 200)) > 10 * 2**30  # the 24 GB run
    assert evolve.fit_memory_bytes(3, 100000, 256, 4)[0] > 2**50  # the 7 PiB


def _score_files(tmp_path, **scorer_fields):
    """A terrain and a scorer.json (K1..K3 surface of test_scorer's kind) with fields changed."""
    from foothold.basis import SIN
    from foothold.terrain import Terrain, save_terrain

    genes = Genes(np.array([[POWER, POWER, POWER], [POWER, SIN, POWER]]), np.zeros((2, 3)),
                  np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    bounds = FeatureBounds(np.array([-0.2, 0.0, 0.0]), np.array([0.2, 0.4, np.pi]))
    obj = Scorer(DecisionSurface(genes, np.array([3.0, 2.0, 0.5]), bounds)).to_dict()
    for name, value in scorer_fields.items():
        if name == "coef":
            obj["surface"]["coef"] = value
        else:
            obj[name] = value
    (tmp_path / "scorer.json").write_text(json.dumps(obj))
    z = (np.random.default_rng(1).normal(size=(40, 40)) * 0.002).astype(np.float32)
    save_terrain(tmp_path / "t.npy", Terrain(z, 0.005, (0.0, 0.0)))
    return ["score", "--terrain", str(tmp_path / "t.npy"), "--scorer", str(tmp_path / "scorer.json"),
            "--out", str(tmp_path / "score")]


# every cell weak; P = 1.5e308 (1 + K1n - sin K2n) overflows to inf on this terrain (unknown)
@pytest.mark.parametrize("fields", [{"q_threshold": -1e9}, {"coef": [1.5e308, 1.5e308, -1.5e308]}])
def test_score_with_no_admissible_cell_says_so(tmp_path, capsys, fields):
    from foothold import score

    assert cli.main(_score_files(tmp_path, **fields)) == score.NO_FOOTHOLD_EXIT == 3
    out = capsys.readouterr().out
    assert "no admissible foothold" in out and "foothold at" not in out
    summary = json.loads((tmp_path / "score" / "summary.json").read_text())
    assert summary == {"found": False, "exit_code": 3, "message": summary["message"]}
    local = json.loads((tmp_path / "score" / "local_map.json").read_text())
    assert not local["found"] and local["best_rc"] is None and local["best_q"] is None
    assert local["verdict_counts"]["ok"] == 0


def test_score_reports_a_found_foothold(tmp_path, capsys):
    assert cli.main(_score_files(tmp_path)) == 0
    assert "foothold at local-map cell" in capsys.readouterr().out
    summary = json.loads((tmp_path / "score" / "summary.json").read_text())
    assert summary["found"] and summary["exit_code"] == 0


@pytest.mark.parametrize("fields, message", [
    ({"q_threshold": float("nan")}, "q_threshold must be a number or +inf"),
    ({"bounds_tolerance": float("nan")}, "bounds_tolerance must be finite"),
    ({"bounds_tolerance": -0.5}, "bounds_tolerance must be in [0.0, 1.0]"),
    ({"k": -1.0}, "k must be in [0.0, "),
])
def test_score_refuses_scorer_fields_out_of_bounds(tmp_path, capsys, fields, message):
    assert cli.main(_score_files(tmp_path, **fields)) == 2
    err = capsys.readouterr().err
    assert message in err and "scorer.json" in err
    assert not (tmp_path / "score").exists()


@pytest.mark.parametrize("flags, flag", [(["--center", "0.1"], "--center"), (["--center", "nan,0"], "--center"),
                                         (["--f", "1e300,0,0"], "--f"), (["--f", "0.1,0"], "--f"),
                                         (["--leg", "XX"], "--leg")])
def test_score_flags_are_bounded_and_named(tmp_path, capsys, flags, flag):
    assert cli.main(_score_files(tmp_path) + flags) == 2
    err = capsys.readouterr().err
    assert f"{flag}: " in err and "unpack" not in err
    assert not (tmp_path / "score").exists()
