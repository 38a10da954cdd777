"""Walking data (paper §4.1, first strategy): random-foothold walks on a rough terrain, written as
a dataset in the primitive sweep's format (sharded, checksummed, resumable; ``foothold.dataset``
kind "walk"), so that ``foothold fit --data`` takes either.

Every run walks the training terrain with random footholds (``walk.Policy`` choice 1) along the
configured path; runs differ in their start pose and random draws, both drawn from the seed and the
run's index (so a run's samples do not depend on which shard it lands in). A shard holds
``runs_per_shard`` runs (the last padded with copies of a real run, flagged ``trial = -1``, so
every batch has one shape); one sample per stance that follows a foothold choice: the chosen
cell's K1..K4 on the foot surface, f, the sliding at the contact and its slippage, a status.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from foothold import dataset, experiments, interrupts, robot, runs, sim, walk, walk_sim
from foothold.status import STATUS


class WalkDataError(ValueError):
    """A walking-data config is invalid."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class WalkDataConfig:
    walk: walk.WalkConfig = dataclasses.field(default_factory=lambda: walk.WalkConfig(seed=1))
    terrain_seed: int = 1  # training terrain; the experiments' test terrain has another
    terrain_size: tuple[float, float] = (2.0, 2.0)  # m
    runs: int = 8
    runs_per_shard: int = 8
    start_jitter: float = 0.01  # m
    start_jitter_deg: float = 5.0

    def __post_init__(self):
        if not isinstance(self.walk, walk.WalkConfig):
            raise WalkDataError("walk must be a WalkConfig")
        if not (isinstance(self.runs, int) and 1 <= self.runs <= 100_000):
            raise WalkDataError(f"runs must be an integer in [1, 100000], got {self.runs}")
        if not (isinstance(self.runs_per_shard, int) and 1 <= self.runs_per_shard <= 65_536):
            raise WalkDataError(f"runs_per_shard must be an integer in [1, 65536], got {self.runs_per_shard}")
        self.experiment()  # validates the terrain size and the start jitter

    @property
    def n_shards(self) -> int:
        return math.ceil(self.runs / self.runs_per_shard)

    def experiment(self) -> experiments.ExperimentConfig:
        """The same walks as an experiment config (terrain, start poses)."""
        return experiments.ExperimentConfig(walk=self.walk, terrain_seed=self.terrain_seed,
                                            terrain_size=self.terrain_size, runs=1,
                                            start_jitter=self.start_jitter, start_jitter_deg=self.start_jitter_deg)


def _manifest(config: WalkDataConfig, meta: dict[str, Any]) -> dict[str, Any]:
    return {
        "format": dataset.DATASET_FORMAT, "kind": "walk",
        "paper_section": "4.1 (first strategy: random footholds while walking on rough terrain)",
        "schema": dataset.schema("walk"), "status_codes": dict(STATUS),
        "feature_surface": {"surface": "foot", "foot_radius": robot.FOOT_RADIUS},
        "config": runs.to_jsonable(config), "config_hash": runs.config_hash(config),
        "seed": config.walk.seed, "terrain_seed": config.terrain_seed,
        "backend": config.walk.backend, "engine": sim.engine(config.walk.backend), "dt": config.walk.dt,
        "versions": meta["versions"], "device": meta["device"], "git_revision": meta["git_revision"],
        "shard_trials": config.runs_per_shard, "n_trials": config.runs, "n_shards": config.n_shards,
        "shards": [], "timing": {}, "counts": dataset.summarise_counts([], "walk"), "complete": False,
    }


def _shard_runs(config: WalkDataConfig, index: int) -> tuple[np.ndarray, np.ndarray]:
    """Run indices of shard ``index`` padded to ``runs_per_shard`` with its last run; valid mask."""
    first = index * config.runs_per_shard
    real = np.arange(first, min(first + config.runs_per_shard, config.runs))
    runs_ = np.concatenate([real, np.full(config.runs_per_shard - real.size, real[-1])])
    return runs_, np.arange(config.runs_per_shard) < real.size


def _kept_records(out: Path, manifest: dict[str, Any], config: WalkDataConfig) -> list[dict[str, Any]]:
    """Shard records of an earlier run worth keeping (dataset.kept_records): each file holds
    exactly the runs the plan gives its shard; anything else is walked again."""
    def planned(index: int, checked) -> bool:
        run_index, valid = _shard_runs(config, index)
        return set(np.unique(checked["trial"][checked["trial"] >= 0])) == set(run_index[valid].tolist())

    return dataset.kept_records(out, manifest, config.n_shards, "walk",
                                lambda rec: int(rec["n_trials"]), planned)


def shard_arrays(rows: walk_sim.Stances, run_index: np.ndarray, valid: np.ndarray, terrain) -> dict[str, np.ndarray]:
    """The shard fields (dataset.WALK_FIELDS) of a batch's stances; ``run_index`` (W,) of its
    walkers, ``valid`` (W,) False for padding copies."""
    xy = np.asarray(terrain.origin) + rows.cell[:, ::-1] * terrain.cell
    arrays = {
        "trial": np.where(valid[rows.walker], run_index[rows.walker], -1).astype(np.int64),
        "step": rows.step.astype(np.int32), "leg": rows.leg.astype(np.int8),
        "foothold": xy.astype(np.float32), "f": rows.f.astype(np.float32),
        "sliding": rows.sliding.astype(np.float32), "sliding_path": rows.sliding_path.astype(np.float32),
        "slippage": rows.slippage.astype(np.float32), "features": rows.features.astype(np.float32),
        "status": rows.status.astype(np.int8),
    }
    bad = dataset.nonfinite_samples(arrays, "walk") & (arrays["status"] == STATUS["ok"])
    arrays["status"] = np.where(bad, np.int8(STATUS["nonfinite"]), arrays["status"]).astype(np.int8)
    return arrays


@runs.locked_stage
def collect_walk(config: WalkDataConfig, out: str | os.PathLike, *, resume: bool = False,
                 backend: str = "auto", progress: bool = True) -> Path:
    """Runs (or resumes) the random-foothold walks into dataset run folder ``out``."""
    if not isinstance(config, WalkDataConfig):
        raise WalkDataError(f"config must be a WalkDataConfig, got {type(config).__name__}")
    name = sim.resolve_backend(config.walk.backend if backend == "auto" else backend)
    config = dataclasses.replace(config, walk=dataclasses.replace(config.walk, backend=name))
    exp = config.experiment()
    terrain = experiments.test_terrain(exp)  # the training terrain: seeded by config.terrain_seed
    starts = experiments.run_starts(exp, config.runs, config.walk.seed)
    cmds = experiments.check_fits(exp, terrain, starts)
    out = runs.prepare_run(out, config, kind="walkdata", resume=resume, refuse_rerun=True,
                           check=dataset.resume_check(runs.config_hash(config), sim.engine(name)))
    manifest = _manifest(config, json.loads((out / "meta.json").read_text()))
    if resume and (out / dataset.MANIFEST_NAME).exists():
        manifest["shards"] = _kept_records(out, dataset.read_manifest(out), config)
    dataset.write_manifest(out, dataset.with_counts(manifest, config.n_shards, "walk"))
    done = {int(r["index"]) for r in manifest["shards"]}
    prepared = walk.prepare_terrain(terrain)
    from tqdm.auto import tqdm

    with tqdm(total=config.runs, initial=len(done) * config.runs_per_shard, unit="run", desc="walking data",
              disable=not progress, dynamic_ncols=True) as bar:
        for index in range(config.n_shards):
            if index in done:
                continue
            interrupts.check()
            run_index, valid = _shard_runs(config, index)
            n = run_index.size
            batch = walk_sim.Batch(terrains=(prepared,) * n, choices=np.ones(n, int), starts=starts[run_index],
                                   commands=np.repeat(cmds[None], n, axis=0), index=run_index)
            tic = time.perf_counter()
            walks = walk_sim.run(batch, config.walk, (), progress=False)
            seconds = time.perf_counter() - tic
            rows = walk_sim.stances(walks, config.walk)
            record = dataset.write_shard(out, index, shard_arrays(rows, run_index, valid, prepared), kind="walk")
            timing = {"seconds": round(seconds, 3), "walkers": n, "env_steps": int(walks.env_steps)}
            manifest = dataset.update_manifest(out, dataset.with_shard(record, timing, config.n_shards, "walk"))
            bar.update(int(valid.sum()))
    if manifest["complete"]:
        from foothold import plots

        plots.slippage_cloud(dataset.load_samples(out), out / "slippage_k1_k2.png")
    return out
