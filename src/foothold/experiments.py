"""The paper's walking experiments (§5, Fig. 9, Fig. 10; SPEC §7): conditions x runs of walks
on one test terrain, the accumulated slippage and the trunk paths.

Conditions: ``flat`` (flat terrain, nominal footholds), ``random`` (the test terrain, random
footholds: the data-collection walk), and one per fitted scorer, named by the caller (the paper's
``walk_k123``, ``prim_k12``, ``prim_k123``). Every condition walks ``runs`` times; runs differ in
their seed: the start pose (a few mm and a degree about the path's start) and the random draws.
All walkers of an experiment run as one batch (``foothold.walk_sim``): one compile on MJX.

The accumulated slippage of a run after step s is the sum over steps <= s of the mean slippage
(sliding at the contact / |f|) of that step's stance feet; the accumulated sliding (m) sums their
sliding. ``results.json`` holds per condition the final values (mean, std over runs), the
per-run curves, unreachable steps and falls.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from foothold import gait, runs, walk, walk_sim
from foothold.status import STATUS
from foothold.terrain import Terrain, rough_terrain

# built-in conditions: walk.Policy choice and terrain ("flat": flat ground of the test grid)
BUILT_IN = {"flat": (0, "flat"), "nominal": (0, "test"), "random": (1, "test")}


class ExperimentError(ValueError):
    """An experiment is configured wrongly (unknown condition, no scorer for it, ...)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExperimentConfig:
    walk: walk.WalkConfig = dataclasses.field(default_factory=walk.WalkConfig)
    terrain_seed: int = 0  # test terrain (foothold.terrain.rough_terrain)
    terrain_size: tuple[float, float] = (2.0, 2.0)  # m
    runs: int = 3
    start_jitter: float = 0.005  # m, start position spread between runs
    start_jitter_deg: float = 1.0  # start heading spread between runs

    def __post_init__(self):
        if not isinstance(self.walk, walk.WalkConfig):
            raise ExperimentError("walk must be a WalkConfig")
        if not (isinstance(self.runs, int) and 1 <= self.runs <= 64):
            raise ExperimentError(f"runs must be an integer in [1, 64], got {self.runs}")
        if not (0 <= self.start_jitter <= 0.05 and 0 <= self.start_jitter_deg <= 10):
            raise ExperimentError("start jitter must be in [0, 0.05] m and [0, 10] deg")
        if len(self.terrain_size) != 2 or not all(0.5 <= float(v) <= 10 for v in self.terrain_size):
            raise ExperimentError(f"terrain_size must be two lengths in [0.5, 10] m, got {self.terrain_size}")


def start_pose(config: walk.WalkConfig) -> np.ndarray:
    """Where a walk starts: the square from its centre, heading +x; a straight walk centred on
    the terrain's centre along +x."""
    if config.path == "square":
        return np.zeros(3)
    return np.array([-0.5 * config.steps * config.gait.step_length, 0.0, 0.0])


def run_starts(config: ExperimentConfig, n: int, seed: int) -> np.ndarray:
    """(n, 3) start poses of n runs (run r draws from seed and r: independent of the batch)."""
    base = start_pose(config.walk)
    out = []
    for r in range(n):
        rng = np.random.default_rng([seed, r])
        out.append(base + np.concatenate([rng.uniform(-1, 1, 2) * config.start_jitter,
                                          [np.radians(rng.uniform(-1, 1) * config.start_jitter_deg)]]))
    return np.stack(out)


def test_terrain(config: ExperimentConfig) -> Terrain:
    return rough_terrain(seed=config.terrain_seed, size=config.terrain_size)


def flat_like(terrain: Terrain) -> Terrain:
    return Terrain(z=np.zeros_like(terrain.z), cell=terrain.cell, origin=terrain.origin)


def check_fits(config: ExperimentConfig, terrain: Terrain, starts: np.ndarray | None = None) -> np.ndarray:
    """The walk's commands, after checking that every run's planned path (from ``starts``, by
    default the config's runs) keeps the walk's margin from the terrain's edge (walk.WalkError
    otherwise): nothing is computed before."""
    cmds = gait.commands(config.walk.path, config.walk.steps, config.walk.gait)
    z = np.asarray(terrain.z)
    if not np.isfinite(z).all():
        raise walk.WalkError("the terrain holds NaN/Inf heights")
    grid = walk.WalkTerrain(z, z, float(terrain.cell), tuple(map(float, terrain.origin)))
    starts = run_starts(config, config.runs, config.walk.seed) if starts is None else starts
    for start in starts:
        walk.check_fits(grid, gait.planned_poses(start, cmds), config.walk.margin)
    return cmds


def run_conditions(config: ExperimentConfig, conditions: Sequence[str], scorers: Mapping[str, object],
                   *, terrain: Terrain | None = None, progress: bool = True) -> dict:
    """Walks every condition ``runs`` times on the test terrain (``flat`` on flat ground of the
    same grid); returns the results (see the module docstring) with the raw walks under "_walks"."""
    unknown = [c for c in conditions if c not in BUILT_IN and c not in scorers]
    if unknown:
        raise ExperimentError(f"conditions {unknown} are neither built in ({sorted(BUILT_IN)}) nor given a scorer")
    terrain = test_terrain(config) if terrain is None else terrain
    cmds = check_fits(config, terrain)
    starts = run_starts(config, config.runs, config.walk.seed)
    rough = walk.prepare_terrain(terrain)
    flat = walk.prepare_terrain(flat_like(terrain))
    scorer_names = [c for c in conditions if c not in BUILT_IN]
    terrains, choices, all_starts = [], [], []
    for c in conditions:
        for r in range(config.runs):
            choice, ground = BUILT_IN.get(c, (2 + scorer_names.index(c) if c in scorer_names else -1, "test"))
            terrains.append(flat if ground == "flat" else rough)
            choices.append(choice)
            all_starts.append(starts[r])
    n = len(choices)
    batch = walk_sim.Batch(terrains=tuple(terrains), choices=np.array(choices), starts=np.stack(all_starts),
                           commands=np.repeat(cmds[None], n, axis=0),
                           index=np.tile(np.arange(config.runs), len(conditions)))
    tic = time.perf_counter()
    walks = walk_sim.run(batch, config.walk, [scorers[c] for c in scorer_names], progress=progress)
    seconds = time.perf_counter() - tic
    rows = walk_sim.stances(walks, config.walk)
    acc, acc_m = walk_sim.accumulated(walks, rows)
    results = {"conditions": {}, "steps": config.walk.steps, "path": config.walk.path, "runs": config.runs,
               "terrain_seed": config.terrain_seed, "walk_seconds": round(seconds, 2),
               "env_steps": walks.env_steps, "env_steps_per_s": round(walks.env_steps / max(seconds, 1e-9))}
    for j, c in enumerate(conditions):
        w = np.arange(j * config.runs, (j + 1) * config.runs)
        mine = np.isin(rows.walker, w)
        final, final_m = acc[w, -1], acc_m[w, -1]
        results["conditions"][c] = {
            "final_slippage_mean": float(final.mean()), "final_slippage_std": float(final.std()),
            "final_sliding_m_mean": float(final_m.mean()), "final_sliding_m_std": float(final_m.std()),
            "curves": acc[w].round(5).tolist(), "sliding_m_curves": acc_m[w].round(6).tolist(),
            "stances": int(mine.sum()),
            "unreachable_stances": int((rows.status[mine] == STATUS["unreachable"]).sum()),
            "falls": int(sum(bool((rows.status[rows.walker == i] == STATUS["fell"]).any()) for i in w)),
            "median_slippage": float(np.nanmedian(rows.slippage[mine])),
            "mean_k4_mm": float(np.mean(rows.features[mine, 3]) * 1e3),
        }
    results["_walks"] = walks
    results["_rows"] = rows
    results["_desired"] = gait.planned_poses(start_pose(config.walk), cmds)
    return results


def write_results(results: dict, out: Path, terrain: Terrain, *, conditions: Sequence[str]) -> list[Path]:
    """results.json, Fig. 9 (accumulated slippage) and Fig. 10 (trunk paths) into ``out``, the
    per-stance records (stances.npz) and the robot's pose per tick and chosen cells (walks.npz)."""
    from foothold import plots

    walks, rows = results["_walks"], results["_rows"]
    public = {k: v for k, v in results.items() if not k.startswith("_")}
    runs.atomic_write_json(out / "results.json", public)
    runs.atomic_write_npz(out / "stances.npz", compressed=True, **rows._asdict())
    runs.atomic_write_npz(out / "walks.npz", compressed=True, qpos=walks.qpos.astype(np.float32),
                          pose0=walks.pose0, cell=walks.cell, desired=results["_desired"],
                          conditions=np.array(list(conditions)), runs=np.int64(results["runs"]),
                          heights=np.asarray(terrain.z, np.float32), terrain_cell=np.float64(terrain.cell),
                          terrain_origin=np.asarray(terrain.origin, np.float64))
    curves = {c: np.asarray(results["conditions"][c]["curves"]) for c in conditions}
    paths = [out / "fig9_accumulated_slippage.png", out / "fig10_trunk_paths.png"]
    plots.accumulated_slippage_figure(curves, paths[0], steps=results["steps"])
    n_runs = results["runs"]
    trunk_xy = {c: walks.qpos[j * n_runs:(j + 1) * n_runs, :, :, :2].reshape(n_runs, -1, 2)
                for j, c in enumerate(conditions)}
    plots.trunk_paths_figure(trunk_xy, results["_desired"][:, :2], terrain, paths[1])
    return paths


# --- the walk stage: one strategy, several runs ------------------------------------------------

@dataclasses.dataclass(frozen=True, kw_only=True)
class WalkRunConfig:
    experiment: ExperimentConfig = dataclasses.field(default_factory=ExperimentConfig)
    strategy: str = "nominal"  # nominal, random, or a scorer.json of foothold fit
    terrain: str | None = None  # a terrain .npy (with its sidecar) instead of the seeded one

    def __post_init__(self):
        if not isinstance(self.experiment, ExperimentConfig):
            raise ExperimentError("experiment must be an ExperimentConfig")
        if self.strategy not in ("nominal", "random") and not self.strategy.endswith(".json"):
            raise ExperimentError(f"strategy must be nominal, random or a scorer .json file, got {self.strategy!r}")


def load_strategy(strategy: str) -> tuple[str, dict]:
    """(condition name, scorers) of a strategy: a built-in name or a scorer file."""
    if strategy in ("nominal", "random"):
        return strategy, {}
    from foothold.scorer import Scorer

    path = Path(strategy)
    if not path.is_file():
        raise ExperimentError(f"scorer file {path} not found")
    return "scorer", {"scorer": Scorer.load(path)}


@runs.locked_stage
def walk_run(config: WalkRunConfig, out, *, progress: bool = True) -> dict:
    """``foothold walk``: ``runs`` walks with one strategy -> results.json, stances.npz,
    walks.npz, the accumulated slippage and the trunk paths (PNG) in run folder ``out``."""
    from foothold.terrain import load_terrain

    name, scorers = load_strategy(config.strategy)  # a bad scorer file fails before any work
    terrain = load_terrain(config.terrain) if config.terrain else test_terrain(config.experiment)
    check_fits(config.experiment, terrain)
    out = runs.prepare_run(out, config, kind="walk")
    results = run_conditions(config.experiment, [name], scorers, terrain=terrain, progress=progress)
    results["strategy"] = config.strategy
    write_results(results, out, terrain, conditions=[name])
    return {k: v for k, v in results.items() if not k.startswith("_")}


def render_walk(walk_dir, out, *, walker: int = 0, frames: int = 120, fps: float = 12.0,
                size: tuple[int, int] = (480, 360)) -> Path:
    """An animated GIF of one walker of a walk run folder (``walks.npz``): the robot over its
    terrain (flat ground for a ``flat`` condition), the camera following the trunk, the footholds
    it chose so far marked green. Returns the GIF's path."""
    from foothold import render, robot, sim
    from foothold.render import Marker

    path = Path(walk_dir) / "walks.npz"
    if not path.is_file():
        raise ExperimentError(f"{walk_dir} holds no walks.npz: not a walk run folder")
    with np.load(path) as z:
        qpos, cells = z["qpos"], z["cell"]
        names, n_runs = [str(c) for c in z["conditions"]], int(z["runs"])
        terrain = Terrain(z=z["heights"], cell=float(z["terrain_cell"]), origin=tuple(z["terrain_origin"]))
    if not 0 <= walker < qpos.shape[0]:
        raise ExperimentError(f"walker must be in [0, {qpos.shape[0]}), got {walker}")
    if not 2 <= frames <= 2000:
        raise ExperimentError(f"frames must be in [2, 2000], got {frames}")
    if names[walker // n_runs] == "flat":
        terrain = flat_like(terrain)
    prepared = walk.prepare_terrain(terrain)
    z_range = walk.z_range((prepared,))
    model = render.scene_model(terrain.z.shape, terrain.cell, terrain.origin, z_range=z_range)
    hfield = sim.hfield_batch(terrain.z[None], z_range)[0]
    steps, ticks = qpos.shape[1:3]
    pick = np.linspace(0, steps * ticks - 1, frames).round().astype(int)
    flat_qpos = qpos[walker].reshape(steps * ticks, -1)[pick]
    chosen = cells[walker]  # (S, 6, 2)
    markers = []
    for t in pick:
        done = chosen[: t // ticks + 1].reshape(-1, 2)
        done = done[done[:, 0] >= 0]
        xy = np.array(terrain.origin) + done[:, ::-1] * terrain.cell
        z = prepared.centres[done[:, 0], done[:, 1]] - robot.FOOT_RADIUS
        markers.append([Marker((float(a), float(b), float(c)), (0.1, 0.8, 0.2, 1.0), 0.003)
                        for (a, b), c in zip(xy[-60:], z[-60:])])
    return render.render_trajectory(model, hfield, flat_qpos, out, markers_per_frame=markers, fps=fps,
                                    width=size[0], height=size[1], shadows=False)
