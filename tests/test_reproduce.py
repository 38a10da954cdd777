"""The paper end to end (foothold.reproduce) and its walking data (foothold.walkdata), on a
configuration small enough for CI: every stage writes its run folder, the walking data are a
dataset that loads, resumes and refuses a manifest that lies about its runs, and the summary
holds the five conditions."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from foothold import collect, dataset, experiments, reproduce, walk, walkdata
from foothold.evolve import EvolveConfig
from foothold.status import STATUS

WALK = walk.WalkConfig(steps=8, path="straight", backend="c")
DATA = walkdata.WalkDataConfig(walk=dataclasses.replace(WALK, seed=1), runs=3, runs_per_shard=2,
                               terrain_seed=1, terrain_size=(1.2, 1.2))


@pytest.fixture(scope="module")
def tiny_reproduction(tmp_path_factory):
    config = reproduce.ReproduceConfig(
        sweep=collect.SweepConfig(n_variants=16, directions_deg=(0.0,), repeats=1, shard_trials=16),
        walk_data=DATA,
        evolve=EvolveConfig(population=16, generations=25, chunk=25, n_genes=(2,), refine_steps=0,
                            bins=4, min_count=1),
        experiment=experiments.ExperimentConfig(walk=WALK, terrain_seed=0, runs=1, terrain_size=(1.2, 1.2)),
        render_frames=3)
    out = tmp_path_factory.mktemp("reproduce") / "run"
    return out, reproduce.reproduce(config, out, progress=False)


def test_every_stage_writes_its_folder_and_the_summary_holds_the_conditions(tiny_reproduction):
    out, summary = tiny_reproduction
    assert set(summary["conditions"]) == set(reproduce.CONDITIONS)
    for name in ("sweep/manifest.json", "walkdata/manifest.json", "fit_walk_k123/scorer.json",
                 "fit_prim_k12/scorer.json", "fit_prim_k123/scorer.json", "experiments/results.json",
                 "report.md", "summary.json"):
        assert (out / name).is_file(), name
    assert json.loads((out / "summary.json").read_text())["conditions"] == json.loads(json.dumps(summary["conditions"]))
    for condition in summary["conditions"].values():
        assert condition["stances"] > 0 and condition["falls"] == 0
        assert np.isfinite(condition["final_slippage_mean"]) and condition["final_slippage_mean"] >= 0
    # random footholds stand farther from the expected ones than any scorer lets them (k K4)
    assert summary["conditions"]["random"]["mean_k4_mm"] > summary["conditions"]["prim_k123"]["mean_k4_mm"]
    assert set(summary["seconds"]) >= {"sweep", "walkdata", "support", "experiments", "renders"}
    # each scorer's support on the test terrain
    assert set(summary["support"]) == set(reproduce.FITS)
    for support in summary["support"].values():
        assert 0 <= support["terrain_unknown_fraction"] <= 1 and 0 <= support["walk_map_unknown_fraction"] <= 1
        assert 0 <= support["chosen_centre_fraction"] <= 1
        assert support["min_p_admissible"] is None or np.isfinite(support["min_p_admissible"])
    # one GIF per condition, linked from the report
    report = (out / "report.md").read_text()
    assert set(summary["renders"]) == set(reproduce.CONDITIONS)
    for condition, path in summary["renders"].items():
        assert (out / path).is_file() and (out / path).read_bytes()[:6] == b"GIF89a"
        assert f"[{condition}]({path})" in report
    assert "Where each scorer can judge the test terrain" in report
    assert summary["backend"] == summary["walk_backend"] == "c" and "walks on `c`" in report


def test_the_walks_can_run_on_another_engine_than_the_sweep():
    paper = reproduce.preset("paper")
    split = paper.with_backend("mjx", "c")
    assert split.sweep.trial.backend == "mjx"
    assert split.walk_data.walk.backend == split.experiment.walk.backend == "c"
    same = paper.with_backend("c")
    assert {same.sweep.trial.backend, same.walk_data.walk.backend, same.experiment.walk.backend} == {"c"}
    # auto keeps each stage's own engine until the run resolves it; resolved leaves no auto
    assert paper.with_backend("auto", "c").sweep.trial.backend == paper.sweep.trial.backend
    resolved = paper.with_backend("auto", "c").resolved()
    assert "auto" not in {resolved.sweep.trial.backend, resolved.walk_data.walk.backend,
                          resolved.experiment.walk.backend}
    assert resolved.experiment.walk.backend == "c"


def test_bad_render_frames_are_refused():
    with pytest.raises(reproduce.ReproduceError, match="render_frames"):
        dataclasses.replace(reproduce.preset("quick"), render_frames=1)


def test_walking_data_load_as_a_dataset_of_every_run(tiny_reproduction):
    out, _ = tiny_reproduction
    samples = dataset.load_samples(out / "walkdata")
    assert set(np.unique(samples["trial"]).tolist()) == {0, 1, 2}  # the padding copy is dropped
    ok = samples["status"] == STATUS["ok"]
    assert ok.sum() > 0.5 * ok.size
    assert np.all(samples["slippage"][ok] >= 0) and np.all(np.isfinite(samples["k1"][ok]))


def test_walking_data_resume_keeps_good_shards_and_rewalks_a_lost_one(tiny_reproduction, tmp_path):
    out, _ = tiny_reproduction
    folder = tmp_path / "walkdata"
    import shutil

    shutil.copytree(out / "walkdata", folder)
    before = {p.name: p.read_bytes() for p in folder.glob("shard_*.npz")}
    assert len(before) == DATA.n_shards == 2
    (folder / "shard_00001.npz").unlink()
    walkdata.collect_walk(DATA, folder, resume=True, progress=False)
    after = {p.name: p.read_bytes() for p in folder.glob("shard_*.npz")}
    assert after == before  # the kept shard untouched, the lost one walked again bit for bit
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["n_trials"] = 4
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(dataset.DatasetError, match="4 runs planned"):
        dataset.load_samples(folder)
