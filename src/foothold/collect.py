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
import functools
import os
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import numpy as np

from foothold import bounds, dataset, devices, interrupts, runs, sim, sweep_folder, terrain, trials
from foothold.status import STATUS

N_FEET = dataset.N_FEET
MAX_SEED = 2**32 - 1  # seeds are 32-bit, for numpy and JAX alike
MAX_SHARD_TRIALS = 65_536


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
        bounds.check_int(self.shard_trials, "shard_trials", error=err, low=1, high=MAX_SHARD_TRIALS)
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
    # Paper scale: 280 x 4 x 5 = 5,600 trials = 33,600 foot samples in 4 shards of 1,400 on a
    # CPU (resumable pieces of MuJoCo C work; their time: the README's benchmark table); on a GPU
    # the shard size comes from device memory (resolve_shard_trials).
    "paper": SweepConfig(shard_trials=1400),
    # GPU: 280 x 8 x 16 = 35,840 trials = 215,040 samples; on a GPU the shard size comes from
    # device memory (larger batches run faster there: docs/design/physics.md §6), else 8,960.
    "gpu": SweepConfig(directions_deg=_EIGHT_DIRECTIONS, repeats=16, shard_trials=8960),
}


def preset(name: str) -> SweepConfig:
    return bounds.choose(PRESETS, name, error=SweepConfigError)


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


def _backend_started() -> bool:
    """Whether JAX has started a backend in this process (too late for settings it reads then)."""
    from jax._src import xla_bridge  # private, but the only way to know whether it is too late

    return bool(getattr(xla_bridge, "_backends", None))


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
    if _backend_started():
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {_DETERMINISTIC_XLA_FLAG}".strip()
    return True


PREALLOCATE_ENV = "XLA_PYTHON_CLIENT_PREALLOCATE"


def request_lazy_gpu_memory() -> bool:
    """Asks JAX's GPU client to take device memory as the program needs it instead of
    reserving most of it at start-up; returns whether the request is in effect.

    Reserving the memory took about 1.1 s of every sweep's start on one H100 (physics.md §6),
    and a sweep uses what it sizes its shards by anyway (``devices.free_bytes`` reads the
    client's limit, which is the same either way). Like :func:`request_deterministic_xla` it
    must come before JAX starts a backend; a value the user set is kept. Results do not depend
    on it."""
    if PREALLOCATE_ENV in os.environ:
        return os.environ[PREALLOCATE_ENV].lower() in ("false", "0")
    if _backend_started():
        return False
    os.environ[PREALLOCATE_ENV] = "false"
    return True


# "auto" splits a sweep into at least this many shards where the shard size comes from device
# memory, so that the host plans one shard while the devices run another...
PIPELINE_SHARDS = 2
# ...but only where every device still gets at least this many trials per shard: a smaller batch
# leaves a GPU under-filled, and one shard of the paper preset's 5,600 trials ran faster than two
# of 2,800 on one H200 (docs/design/physics.md §6)
PIPELINE_MIN_TRIALS = 8192


def shard_trials_for_memory(n_trials: int, n_devices: int, worlds_per_device: int, n_processes: int = 1) -> int:
    """Trials per shard of an ``n_trials`` sweep run by ``n_processes`` processes on
    ``n_devices`` devices each that hold at most ``worlds_per_device`` worlds each: as few shards
    as memory allows, but a shard for every process, and :data:`PIPELINE_SHARDS` for every
    process where each device still gets :data:`PIPELINE_MIN_TRIALS` trials per shard; equal in
    size, a multiple of the device count, never more than the devices hold."""
    n_trials = bounds.check_int(n_trials, "n_trials", error=SweepConfigError, low=1)
    n_devices = bounds.check_int(n_devices, "n_devices", error=SweepConfigError, low=1)
    worlds_per_device = bounds.check_int(worlds_per_device, "worlds_per_device", error=SweepConfigError, low=1)
    n_processes = bounds.check_int(n_processes, "n_processes", error=SweepConfigError, low=1)
    cap = worlds_per_device * n_devices
    per_process = -(-n_trials // n_processes)
    pipeline = PIPELINE_SHARDS if per_process >= PIPELINE_SHARDS * PIPELINE_MIN_TRIALS * n_devices else 1
    n_shards = min(n_trials, max(pipeline * n_processes, -(-n_trials // cap)))
    return min(devices.padded(-(-n_trials // n_shards), n_devices), cap)


def resolve_shard_trials(config: SweepConfig, out: Path | None = None, *, resume: bool = False,
                         processes: int = 1) -> SweepConfig:
    """``config`` with the shard size of this machine: on devices that report their free
    memory (GPUs), :func:`shard_trials_for_memory` with ``sim.mjx_world_bytes`` per world
    (``processes``: how many processes share the sweep);
    elsewhere (XLA:CPU, MuJoCo C) the config's own ``shard_trials``. A resumed folder keeps the
    shard size it was started with (its config.json), wherever it resumes."""
    if resume and out is not None and (out / "config.json").is_file():
        old = runs.read_json_object(out / "config.json", runs.RunError).get("config", {})
        size = old.get("shard_trials") if isinstance(old, dict) else None
        if isinstance(size, int) and not isinstance(size, bool) and 1 <= size <= MAX_SHARD_TRIALS:
            same = dataclasses.replace(config, shard_trials=size)
            if runs.to_jsonable(same) == old:
                return same
    if config.trial.backend == "c":
        return config
    mesh = devices.batch_mesh()
    free = [devices.free_bytes(d) for d in mesh.devices.flat]
    if any(f is None for f in free):
        return config
    model = trials.world_model(config.trial)
    n_steps = sum(config.trial.phase_steps().values())
    per_device = devices.batch_for_memory(min(free), sim.mjx_world_bytes(model, n_steps))
    return dataclasses.replace(config, shard_trials=shard_trials_for_memory(config.n_trials, mesh.size, per_device,
                                                                            processes))


class _Shard(NamedTuple):
    """A shard whose trials run (``_start_shard``), written by ``_finish_shard``."""

    index: int
    rows: np.ndarray
    valid: np.ndarray
    batch: trials.TrialBatch
    pending: Callable[[], trials.TrialResult]
    tic: float


def _starter(run_batch: RunBatch | None) -> Callable[[trials.TrialBatch, trials.TrialConfig], Callable]:
    """How a shard's trials start: ``trials.start_trials`` (MJX-JAX batches run on the devices
    while the host goes on), or an injected ``run_batch``, called when its result is asked for."""
    if run_batch is None:
        return lambda batch, config: functools.partial(trials.finish_trials, trials.start_trials(batch, config))
    return lambda batch, config: functools.partial(run_batch, batch, config)


def _start_shard(index: int, plan: SweepPlan, config: SweepConfig, start) -> _Shard:
    rows, valid = shard_rows(config.n_trials, config.shard_trials, index)
    grid = terrain.primitive_grid()
    tic = time.perf_counter()
    batch = trials.primitive_batch([grid[v] for v in plan.variant[rows]], plan.offset[rows], plan.direction[rows])
    return _Shard(index, rows, valid, batch, start(batch, config.trial), tic)


def _finish_shard(out: Path, shard: _Shard, plan: SweepPlan, config: SweepConfig,
                  group: devices.ProcessGroup) -> tuple[dataset.ShardRecord, dict[str, Any]]:
    result = shard.pending()
    seconds = time.perf_counter() - shard.tic
    record = dataset.write_shard(out, shard.index, shard_arrays(plan, shard.rows, shard.valid, shard.batch, result))
    # seconds: this shard's planning, physics and results; with MJX-JAX they overlap the
    # neighbouring shards' (the host plans shard k + 1 while the devices run shard k)
    timing = {"seconds": round(seconds, 3), "trials": config.shard_trials,
              "env_steps": int(result.steps_simulated), "process": group.process_id}
    return record, dataset.update_manifest(out, dataset.with_shard(record, timing, config.n_shards))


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
    shard_trials: int | str = "auto",
    processes: devices.ProcessGroup | None = None,
) -> Path:
    """Runs (or resumes) the primitive sweep into run folder ``out``; returns the folder.

    ``max_shards`` computes at most that many new shards in this call (the sweep stays
    resumable); ``run_batch`` replaces ``trials.run_trials`` (tests inject faults through it).
    ``shard_trials``: "auto" (:func:`resolve_shard_trials`: from device memory on a GPU, the
    config's elsewhere) or a number of trials per shard. While the devices run one shard's
    physics the host plans the next (``trials.start_trials``) and writes the last.

    ``processes``: this process's place in a multi-process run (``devices.ProcessGroup``,
    ``jax.distributed``): process 0 prepares the folder and holds its lock, the others join it
    (shared lock, ``runs.join_run``); shard i is computed by process i mod N, each process
    adds its shards to the one manifest (``dataset.update_manifest``), and process 0 writes
    the pictures once every process is done.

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
    if shard_trials != "auto":
        config = dataclasses.replace(config, shard_trials=shard_trials)  # checked by SweepConfig
    group = processes or devices.ProcessGroup()
    deterministic_xla = request_deterministic_xla()  # before JAX starts (resolve_backend, the group)
    request_lazy_gpu_memory()
    group.initialize()
    config = resolve_backend(config, backend)
    if config.trial.backend != "c" and run_batch is None:  # mujoco.mjx's import while JAX starts the GPUs
        _import_in_background("foothold.mjx_collision")
    if renders:  # before the sweep, not after it
        if config.trial.backend != "c":
            raise SweepConfigError(f"renders re-simulate feet in MuJoCo C and need a MuJoCo C sweep "
                                   f"(backend 'c'); this one runs on {config.trial.backend!r}")
        from foothold import render

        render.check_gl()
    if shard_trials == "auto":
        config = resolve_shard_trials(config, runs.check_out_folder(out), resume=resume,
                                      processes=group.num_processes)
    plan = plan_sweep(config)  # host-side, before any compilation

    # From here on the folder's lock is held (runs.locked_stage), shared with the group if any
    out = sweep_folder.open_folder(out, config, group, resume=resume, deterministic_xla=deterministic_xla)
    manifest = dataset.update_manifest(out, sweep_folder.with_process(group, sweep_folder.physics_mesh(config)))
    done = {int(r["index"]) for r in manifest["shards"]}
    todo = [i for i in range(config.n_shards) if i not in done and group.owns(i)]
    if max_shards is not None:
        todo = todo[:max_shards]

    from tqdm.auto import tqdm

    if todo and run_batch is None:  # MJX-JAX: the program compiles while the host plans the first shards
        build = trials.prepare_trials(config.shard_trials, config.trial)
        if build is not None:  # the trace is Python: planning beside it slowed it (physics.md §6)
            build.wait_traced()
    if todo and figures and group.process_id == 0:
        _import_in_background("foothold.plots")  # matplotlib's import, off the end of the sweep
    start = _starter(run_batch)
    nonfinite_code = str(STATUS["nonfinite"])
    with tqdm(total=config.n_trials, initial=manifest["counts"]["trials"], unit="trial", desc="primitive sweep",
              disable=not progress, dynamic_ncols=True) as bar, sim.progress_bars(progress):
        running = None
        try:
            for index in [*todo, None]:  # start shard k + 1, then finish shard k
                interrupts.check()
                started = None if index is None else _start_shard(index, plan, config, start)
                if running is not None:
                    record, manifest = _finish_shard(out, running, plan, config, group)
                    bar.update(record.n_valid)
                    bar.set_postfix(shard=f"{len(manifest['shards'])}/{config.n_shards}",
                                    nonfinite=manifest["counts"]["status"].get(nonfinite_code, 0))
                running = started
        except BaseException:  # an error or Ctrl-C: the shards queued for the devices are not run
            sim.cancel_pending_mjx()
            raise

    group.barrier("foothold-sweep-done")
    if group.process_id != 0:
        return out
    manifest = dataset.read_manifest(out)
    interrupts.check()
    if manifest["complete"] and figures:
        write_figures(out)
    if manifest["complete"] and renders:
        from foothold import trial_renders

        trial_renders.render_trial_feet(out, out / "renders")
    return out


def _import_in_background(module: str):
    """Imports ``module`` on a daemon thread while the sweep goes on (an import that the sweep
    would otherwise wait for: mujoco.mjx's, about a second, while JAX starts its GPU backend;
    matplotlib's, a few tenths of a second, off the sweep's end; physics.md §6); the sweep's own
    ``import`` of it later waits for this one under Python's module lock. Returns the thread."""
    import importlib
    import threading

    thread = threading.Thread(target=importlib.import_module, args=(module,), name=f"foothold-import-{module}",
                              daemon=True)
    thread.start()
    return thread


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
