"""Primitive sweep (paper §4.1, second strategy): stance trials on ground primitives -> dataset.

Every trial puts all six feet on copies of one primitive variant (kind, height, rotation; the
280 variants of ``foothold.terrain.primitive_grid``), each foot at its own offset from its copy's
centre, and runs the tripod stance phases of ``foothold.trials.run_trials`` with the trunk moving
along one of a few directions. Each foot gives one sample (K1..K4, slippage, status).

Foot offsets are drawn with a seeded ``np.random.Generator`` as a Latin hypercube over a square
around the primitive's centre, jointly for all feet and trials of a variant, so each variant's
samples cover its whole feature (top, edges, flanks, foot of the slope) rather than clustering.

The sweep plan (which variant, offsets and direction each trial gets) is fixed by the config and
seed before anything runs. Trials then run shard by shard (``shard_trials`` per batch, the last
shard padded with copies of a real trial so every batch has one shape), and each finished shard
is written atomically and recorded in ``manifest.json`` with its sha256. ``resume=True`` keeps
every shard whose checksum still matches and computes the rest, so an interrupted sweep ends with
the same bytes as an uninterrupted one; a folder holding another config is refused
(``foothold.runs.RunError``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np

from foothold import bounds, dataset, robot, runs, sim, terrain, trials
from foothold.status import STATUS

N_FEET = dataset.N_FEET
MAX_SEED = 2**32 - 1  # seeds are 32-bit, for numpy and JAX alike


class SweepConfigError(ValueError):
    """A sweep config (or the arguments to a sweep) is invalid."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class SweepConfig:
    """Primitive sweep: variants x directions x repeats trials, six foot samples each."""

    seed: int = 0
    # None: all 280 variants of primitive_grid(); n: a seeded subset of n (small presets only).
    n_variants: int | None = None
    # Trunk motion directions, degrees from world +x (counter-clockwise).
    directions_deg: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0)
    # Trials per (variant, direction); each trial draws fresh offsets for its six feet.
    repeats: int = 5
    # Feet land in the square |dx|, |dy| <= offset_extent (m) around their primitive's centre;
    # the primitive patch is 0.105 m wide, its feature lies within about +-0.03 m of the centre.
    offset_extent: float = 0.03
    # Trials per shard, which is also the batch size handed to run_trials (one compiled shape).
    shard_trials: int = 560
    trial: trials.TrialConfig = dataclasses.field(default_factory=trials.TrialConfig)

    def __post_init__(self) -> None:
        n_grid = len(terrain.primitive_grid())
        err = SweepConfigError
        bounds.check_int(self.seed, "seed", error=err, low=0, high=MAX_SEED)
        if self.n_variants is not None:
            bounds.check_int(self.n_variants, "n_variants", error=err, low=1, high=n_grid)
        bounds.check_floats(self.directions_deg, "directions_deg", (1, 360), error=err, low=-360.0, high=360.0)
        bounds.check_int(self.repeats, "repeats", error=err, low=1, high=10_000)
        bounds.check_float(self.offset_extent, "offset_extent", error=err, low=0.0, high=0.05, low_open=True)
        bounds.check_int(self.shard_trials, "shard_trials", error=err, low=1, high=65_536)
        # the plan holds ~40 float64 numbers per trial while it is drawn (offsets of six feet...)
        bounds.check_memory(self.n_trials * 40 * 8, "repeats", f"a plan of {self.n_trials} trials", error=err)

    @property
    def n_trials(self) -> int:
        n_variants = len(terrain.primitive_grid()) if self.n_variants is None else self.n_variants
        return n_variants * len(self.directions_deg) * self.repeats

    @property
    def n_shards(self) -> int:
        return -(-self.n_trials // self.shard_trials)


_EIGHT_DIRECTIONS = tuple(45.0 * i for i in range(8))

PRESETS: dict[str, SweepConfig] = {
    # CI: 16 variants x 2 directions x 1 = 32 trials in 2 shards of 16 (one batch shape).
    "quick": SweepConfig(n_variants=16, directions_deg=(0.0, 180.0), repeats=1, shard_trials=16),
    # Paper scale: 280 x 4 x 5 = 5,600 trials = 33,600 foot samples in 4 shards of 1,400
    # (big enough batches for a GPU, about 45 s each with MuJoCo C on 2 cores).
    "paper": SweepConfig(shard_trials=1400),
    # GPU: 280 x 8 x 16 = 35,840 trials = 215,040 samples in 4 batches of 8,960 worlds (MJX on
    # one H100: 646,000 env-steps/s at batch 8,192 against 494,000 at 4,096).
    "gpu": SweepConfig(directions_deg=_EIGHT_DIRECTIONS, repeats=16, shard_trials=8960),
}


def preset(name: str) -> SweepConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise SweepConfigError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None


class SweepPlan(NamedTuple):
    """What every trial of a sweep gets, fixed by config and seed (T = number of trials)."""

    variant: np.ndarray  # (T,) int, index into terrain.primitive_grid()
    kind: np.ndarray  # (T,) int8, index into terrain.PRIMITIVES
    height: np.ndarray  # (T,) float32, m
    rotation: np.ndarray  # (T,) float32, deg
    direction: np.ndarray  # (T, 2) float32, unit xy, world frame
    offset: np.ndarray  # (T, 6, 2) float32, m, foot offset from its primitive's centre


def latin_square_offsets(rng: np.random.Generator, n: int, extent: float) -> np.ndarray:
    """(n, 2) points in [-extent, extent]^2, one per row and one per column stratum of n x n."""
    strata = np.stack([rng.permutation(n), rng.permutation(n)], axis=-1)
    unit = (strata + rng.random((n, 2))) / n  # [0, 1)
    return (2.0 * unit - 1.0) * extent


def plan_sweep(config: SweepConfig) -> SweepPlan:
    """The full sweep, variant-major, then direction, then repeat."""
    rng = np.random.default_rng(config.seed)
    grid = terrain.primitive_grid()
    if config.n_variants is None:
        chosen = np.arange(len(grid))
    else:
        chosen = np.sort(rng.choice(len(grid), size=config.n_variants, replace=False))
    angles = np.deg2rad(np.asarray(config.directions_deg, dtype=np.float64))
    unit_dirs = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    per_variant = len(angles) * config.repeats
    variant, direction, offset = [], [], []
    for v in chosen:
        feet = latin_square_offsets(rng, per_variant * N_FEET, config.offset_extent)
        # a foot is sent to a cell: its offset is rounded to the grid (primitive centres are cell centres)
        feet = np.round(feet / trials.WORLD_CELL) * trials.WORLD_CELL
        offset.append(feet.reshape(per_variant, N_FEET, 2))
        variant.append(np.full(per_variant, v))
        direction.append(np.repeat(unit_dirs, config.repeats, axis=0))
    variant_arr = np.concatenate(variant)
    kind_index = {name: i for i, name in enumerate(terrain.PRIMITIVES)}
    return SweepPlan(
        variant=variant_arr,
        kind=np.asarray([kind_index[grid[v][0]] for v in variant_arr], dtype=np.int8),
        height=np.asarray([grid[v][1] for v in variant_arr], dtype=np.float32),
        rotation=np.asarray([grid[v][2] for v in variant_arr], dtype=np.float32),
        direction=np.concatenate(direction).astype(np.float32),
        offset=np.concatenate(offset).astype(np.float32),
    )


def shard_rows(n_trials: int, shard_trials: int, index: int) -> tuple[np.ndarray, np.ndarray]:
    """Plan rows of shard ``index`` padded to ``shard_trials`` with its last real row; valid mask."""
    start = index * shard_trials
    if not 0 <= start < n_trials:
        raise SweepConfigError(f"shard {index} is outside a sweep of {n_trials} trials")
    real = np.arange(start, min(start + shard_trials, n_trials))
    rows = np.concatenate([real, np.full(shard_trials - real.size, real[-1])])
    return rows, np.arange(shard_trials) < real.size


def shard_arrays(plan: SweepPlan, rows: np.ndarray, valid: np.ndarray, batch: trials.TrialBatch,
                 result: trials.TrialResult) -> dict[str, np.ndarray]:
    """Shard fields (dataset.TRIAL_FIELDS) from the plan rows and their trial results.

    A sample with a NaN/Inf anywhere in its results is flagged ``nonfinite`` (if run_trials
    called it ok), never dropped; the other samples of the batch keep their values.
    """
    arrays = {
        "trial": np.where(valid, rows, -1).astype(np.int64),
        "kind": plan.kind[rows],
        "height": plan.height[rows],
        "rotation": plan.rotation[rows],
        "direction": plan.direction[rows],
        "offset": plan.offset[rows],
        "foothold": np.asarray(batch.footholds, dtype=np.float32),
        "p_start": np.asarray(result.p_start, dtype=np.float32),
        "p_end": np.asarray(result.p_end, dtype=np.float32),
        "f": np.asarray(result.f, dtype=np.float32),
        "sliding": np.asarray(result.sliding, dtype=np.float32),
        "sliding_path": np.asarray(result.sliding_path, dtype=np.float32),
        "slippage": np.asarray(result.slippage, dtype=np.float32),
        "target": np.asarray(result.target, dtype=np.float32),
        "rest_offset": np.asarray(result.rest_offset, dtype=np.float32),
        "cell_height": np.asarray(result.cell_height, dtype=np.float32),
        "features": np.asarray(result.features, dtype=np.float32),
        "terrain_features": np.asarray(result.terrain_features, dtype=np.float32),
        "status": np.asarray(result.status, dtype=np.int8),
    }
    bad = dataset.nonfinite_samples(arrays)
    ok = arrays["status"] == STATUS["ok"]
    arrays["status"] = np.where(bad & ok, np.int8(STATUS["nonfinite"]), arrays["status"]).astype(np.int8)
    return arrays


def resolve_backend(config: SweepConfig, backend: str = "auto") -> SweepConfig:
    """``backend`` ("auto", "c", "mjx", ...) overrides the config's unless "auto"; "auto" itself
    resolves to MJX-JAX on a GPU and MuJoCo C otherwise, so the recorded config (and its hash)
    names the engine that made the data."""
    name = sim.resolve_backend(config.trial.backend if backend == "auto" else backend)
    return dataclasses.replace(config, trial=dataclasses.replace(config.trial, backend=name))


RunBatch = Callable[[trials.TrialBatch, trials.TrialConfig], trials.TrialResult]

_DETERMINISTIC_XLA_FLAG = "--xla_gpu_deterministic_ops=true"


def request_deterministic_xla() -> bool:
    """Asks XLA for deterministic GPU kernels; returns whether the request is in effect.

    XLA's GPU scatter and reduction kernels use atomics whose order varies from run to run, and
    the stance trials amplify that: two MJX runs of the quick preset on one H100 differed by up
    to 5 cm in foot positions and 1.17 in slippage; with this flag their shards were byte-identical.
    The flag is read when JAX creates its GPU backend, so it must be set before any JAX
    computation in the process; if a backend exists already without it, this returns False
    (recorded in the manifest). CPU and MuJoCo C results do not depend on it.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_gpu_deterministic_ops" in flags:
        return _DETERMINISTIC_XLA_FLAG in flags.split()
    from jax._src import xla_bridge  # private, but the only way to know whether it is too late

    if getattr(xla_bridge, "_backends", None):
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {_DETERMINISTIC_XLA_FLAG}".strip()
    return True


def _new_manifest(config: SweepConfig, meta: dict[str, Any]) -> dict[str, Any]:
    """Manifest of a sweep; ``meta`` is the run folder's meta.json (versions, device, git)."""
    return {
        "format": dataset.DATASET_FORMAT,
        "kind": "primitive_sweep",
        "paper_section": "4.1 (second strategy: ground primitives)",
        "schema": dataset.schema(),
        "sample_fields": {k: {"unit": u, "doc": d} for k, (u, d) in dataset.SAMPLE_FIELDS.items()},
        "primitives": list(terrain.PRIMITIVES),
        # K1..K3 of the samples are computed on the foot surface (foothold.foot_surface)
        "feature_surface": {"surface": "foot", "foot_radius": robot.FOOT_RADIUS},
        "status_codes": dict(STATUS),
        "config": runs.to_jsonable(config),
        "config_hash": runs.config_hash(config),
        "seed": config.seed,
        "backend": config.trial.backend,
        "engine": sim.engine(config.trial.backend),
        "dt": config.trial.dt,
        "versions": meta["versions"],
        "device": meta["device"],
        "git_revision": meta["git_revision"],
        "shard_trials": config.shard_trials,
        "n_trials": config.n_trials,
        "n_shards": config.n_shards,
        "shards": [],
        # Wall time and env-steps (one world advanced one time step) of run_trials per shard,
        # compile included where the backend compiled during that shard.
        "timing": {},
        "counts": dataset.summarise_counts([]),
        "complete": False,
    }


def _kept_records(out: Path, manifest: dict[str, Any], config: SweepConfig) -> list[dict[str, Any]]:
    """Shard records of an earlier sweep worth keeping (dataset.kept_records): each file holds
    exactly the trials the plan gives its shard."""
    def planned(index: int, checked) -> bool:
        rows, valid = shard_rows(config.n_trials, config.shard_trials, index)
        return np.array_equal(checked["trial"], np.where(valid, rows, -1))

    return dataset.kept_records(out, manifest, config.n_shards, "primitive_sweep",
                                lambda rec: config.shard_trials, planned)


def _resumable(config: SweepConfig) -> Callable[[Path], None]:
    """prepare_run's check of a folder to resume: its manifest (if any) is readable and comes
    from this config and engine."""
    config_hash, engine = runs.config_hash(config), sim.engine(config.trial.backend)

    def check(out: Path) -> None:
        if not (out / dataset.MANIFEST_NAME).exists():
            return
        old = dataset.read_manifest(out)
        if old.get("config_hash") != config_hash:
            raise runs.RunError(f"{out}: manifest config hash {old.get('config_hash')} != {config_hash}")
        # manifests older than the engine field: MuJoCo C data are unchanged, MJX-JAX data are not
        old_engine = old.get("engine", sim.engine("c") if old.get("backend") == "c" else "mjx-jax (stock collider)")
        if old_engine != engine:
            raise runs.RunError(f"{out}: its shards came from engine {old_engine!r}, this run uses "
                                f"{engine!r}; start a new sweep folder")

    return check


def _with_shard(config: SweepConfig, record: dataset.ShardRecord, timing: dict[str, Any]):
    """The manifest change that lists one new shard (dataset.update_manifest)."""
    def change(manifest: dict[str, Any]) -> dict[str, Any]:
        others = [r for r in manifest["shards"] if r["index"] != record.index]
        manifest["shards"] = sorted([*others, record._asdict()], key=lambda r: r["index"])
        manifest["timing"] = {**manifest.get("timing", {}), record.name: timing}
        return _with_counts(config, manifest)

    return change


def _with_counts(config: SweepConfig, manifest: dict[str, Any]) -> dict[str, Any]:
    manifest["counts"] = dataset.summarise_counts(manifest["shards"])
    manifest["complete"] = len(manifest["shards"]) == config.n_shards
    return manifest


@runs.locked_stage
def collect_primitives(
    config: SweepConfig | str,
    out: str | os.PathLike,
    *,
    resume: bool = False,
    backend: str = "auto",
    max_shards: int | None = None,
    progress: bool = True,
    run_batch: RunBatch | None = None,
    figures: bool = True,
    renders: bool = False,
) -> Path:
    """Runs (or resumes) the primitive sweep into run folder ``out``; returns the folder.

    ``max_shards`` computes at most that many new shards in this call (the sweep stays
    resumable); ``run_batch`` replaces ``trials.run_trials`` (tests inject faults through it).
    When the last shard is written the manifest is marked complete and the sweep pictures
    (slippage over (K1, K2), slippage by primitive and height) go into the folder; with
    ``renders``, also close-ups of a few feet per class (``foothold.trial_renders``) into
    ``out/renders/``, which re-simulate in MuJoCo C and so need a MuJoCo C sweep.
    """
    config = preset(config) if isinstance(config, str) else config
    if not isinstance(config, SweepConfig):
        raise SweepConfigError(f"config must be a SweepConfig or a preset name, got {type(config).__name__}")
    if max_shards is not None:
        bounds.check_int(max_shards, "max_shards", error=SweepConfigError, low=0)
    deterministic_xla = request_deterministic_xla()  # before resolve_backend starts JAX
    config = resolve_backend(config, backend)
    if renders:  # before the sweep, not after it
        if config.trial.backend != "c":
            raise SweepConfigError(f"renders re-simulate feet in MuJoCo C and need a MuJoCo C sweep "
                                   f"(backend 'c'); this one runs on {config.trial.backend!r}")
        from foothold import render

        render.check_gl()
    plan = plan_sweep(config)  # host-side, before any compilation
    out = runs.prepare_run(out, config, kind="sweep", resume=resume, refuse_rerun=True,
                           check=_resumable(config))
    run_batch = run_batch or trials.run_trials

    # From here on the folder's lock is held (runs.locked_stage): the manifest is this run's.
    manifest = _new_manifest(config, json.loads((out / "meta.json").read_text()))
    manifest["xla_gpu_deterministic_ops"] = deterministic_xla
    if resume and (out / dataset.MANIFEST_NAME).exists():
        old = dataset.read_manifest(out)
        manifest["shards"] = _kept_records(out, old, config)
        kept = {r["name"] for r in manifest["shards"]}
        old_timing = old.get("timing") if isinstance(old.get("timing"), dict) else {}
        manifest["timing"] = {k: v for k, v in old_timing.items() if k in kept}
    dataset.write_manifest(out, _with_counts(config, manifest))
    done = {int(r["index"]) for r in manifest["shards"]}
    todo = [i for i in range(config.n_shards) if i not in done]
    if max_shards is not None:
        todo = todo[:max_shards]

    from tqdm.auto import tqdm

    already = sum(int(r["n_valid"]) for r in manifest["shards"])
    grid = terrain.primitive_grid()
    nonfinite_code = str(STATUS["nonfinite"])
    with tqdm(total=config.n_trials, initial=already, unit="trial", desc="primitive sweep",
              disable=not progress, dynamic_ncols=True) as bar:
        for index in todo:
            rows, valid = shard_rows(config.n_trials, config.shard_trials, index)
            variants = [grid[v] for v in plan.variant[rows]]
            batch = trials.primitive_batch(variants, plan.offset[rows], plan.direction[rows])
            tic = time.perf_counter()
            result = run_batch(batch, config.trial)
            seconds = time.perf_counter() - tic
            record = dataset.write_shard(out, index, shard_arrays(plan, rows, valid, batch, result))
            timing = {"seconds": round(seconds, 3), "trials": config.shard_trials,
                      "env_steps": int(result.steps_simulated)}
            manifest = dataset.update_manifest(out, _with_shard(config, record, timing))
            bar.update(record.n_valid)
            bar.set_postfix(shard=f"{len(manifest['shards'])}/{config.n_shards}",
                            nonfinite=manifest["counts"]["status"].get(nonfinite_code, 0))

    if manifest["complete"] and figures:
        write_figures(out)
    if manifest["complete"] and renders:
        from foothold import trial_renders

        trial_renders.render_trial_feet(out, out / "renders")
    return out


def write_figures(out: str | os.PathLike) -> list[Path]:
    """Sweep pictures into the run folder (paper Fig. 6 point cloud; slippage by primitive) and
    ``labels.json``, what its labels say (``foothold.labels.label_report``)."""
    from foothold import labels, plots

    out = Path(out)
    samples = dataset.load_samples(out)
    names = dataset.read_manifest(out)["primitives"]
    paths = [out / "slippage_k1_k2.png", out / "slippage_by_primitive.png", out / "labels.json"]
    plots.slippage_cloud(samples, paths[0])
    plots.slippage_by_primitive(samples, paths[1], kind_names=names)
    runs.atomic_write_json(paths[2], labels.label_report(samples))
    return paths
