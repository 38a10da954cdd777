"""End to end: `foothold run --preset quick` produces every stage's outputs and a summary."""

from __future__ import annotations

import json

import numpy as np
import pytest

from foothold import cli, pipeline


def test_quick_pipeline_end_to_end(tmp_path):
    out = tmp_path / "quick"
    assert cli.main(["run", "--preset", "quick", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["trials"] == 32
    assert summary["sample_counts"]["samples"] == 6 * 32
    for stage in ("terrain", "sweep", "fit", "score"):
        meta = json.loads((out / stage / "meta.json").read_text())
        assert meta["versions"]["mujoco"] and meta["device"]["jax_backend"] == "cpu"
    for fig in ("terrain/terrain.png", "terrain/features.png", "sweep/slippage_k1_k2.png",
                "fit/decision_surface.png", "score/local_map_assessment.png"):
        assert (out / fig).stat().st_size > 10_000, fig
    # The fit is a real fit: finite errors well below the spread of the data it was fitted on.
    pf = np.load(out / "fit" / "pf.npz")
    assert np.isfinite(summary["fit"]["heldout_mae"])
    assert summary["fit"]["train_mae"] < np.abs(pf["mean"] - pf["mean"].mean()).mean()
    q_map = np.load(out / "score" / "q_map.npy")
    assert q_map.shape == (321, 321)


def test_pipeline_rejects_bad_input_before_work(tmp_path):
    with pytest.raises(pipeline.PipelineError, match="unknown preset"):
        pipeline.preset("huge")
    with pytest.raises(pipeline.PipelineError, match="not found"):
        pipeline.run_pipeline(pipeline.PipelineConfig(terrain=str(tmp_path / "none.npy")), str(tmp_path / "o"))
    assert not (tmp_path / "o").exists()
    assert cli.main(["run", "--out", str(tmp_path / "o2"), "--terrain", str(tmp_path / "none.npy")]) == 2
    # a bad feature list is refused before the sweep runs, not after it
    assert cli.main(["run", "--out", str(tmp_path / "o3"), "--features", "k1,k4"]) == 2
    assert not (tmp_path / "o3").exists()


def test_python_dash_m_runs_the_same_command_line(tmp_path):
    """``python -m foothold`` is the ``foothold`` script: same parser, same named-error exit."""
    import subprocess
    import sys

    run = [sys.executable, "-m", "foothold"]
    out = subprocess.run(run + ["--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "collect" in out.stdout
    bad = tmp_path / "bad.npy"
    np.save(bad, np.full((4, 4), np.nan, np.float32))
    out = subprocess.run(run + ["terrain", "show", "--terrain", str(bad), "--out", str(tmp_path / "f")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "foothold: error: TerrainError" in out.stderr


def test_cli_presets_and_defaults_come_from_the_configs(capsys):
    """The CLI's preset names are the registry's, and a flag left out leaves the config's own
    default in place (the CLI holds no copy of it; --help prints the config's value)."""
    from foothold import evolve, score

    assert set(cli.PIPELINE_PRESETS) == set(pipeline.presets())
    assert cli.FIT_STRATEGIES == evolve.STRATEGIES
    args = cli.build_parser().parse_args(["fit", "--data", "d", "--out", "o", "--population", "32"])
    assert cli._given(args, "population", "generations", "n_genes") == {"population": 32}
    assert str(args.generations) == str(evolve.EvolveConfig().generations)
    assert str(args.n_genes) == ",".join(map(str, evolve.EvolveConfig().n_genes))
    score_args = cli.build_parser().parse_args(["score", "--terrain", "t", "--scorer", "s", "--out", "o"])
    assert cli._given(score_args, "f", "center", "leg") == {}
    assert str(score_args.leg) == score.ScoreRunConfig(terrain="t", scorer="s").leg
    with pytest.raises(SystemExit):
        cli.main(["fit", "--help"])
    assert f"(default {evolve.EvolveConfig().population})" in capsys.readouterr().out
