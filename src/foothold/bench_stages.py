"""The stage benchmarks that ``foothold bench`` runs (``foothold.bench``): each stage times its
peers side by side in one call and returns :class:`Timing` rows, which the runner turns into
records (device, versions, revision, time) and ratio records of its own.

Every timing is a warm-up call first (``compile_s`` = its extra time over a timed call: the jit
compile, or for MuJoCo C the model build and the plan's compile), then the median of timed
calls (``run_s``). An env-step is one world (or walker) advanced by one physics step.

Stages (``STAGES``): ``features`` (K1..K3 maps of a 500 x 500 grid: numpy float64 against the
jitted map, with and without its input checks), ``trials_c`` (bare ``mujoco.rollout`` on the
worlds and threads of ``trials.run_trials`` against run_trials itself), ``trials_mjx`` (the
MJX-JAX physics alone, ``run_trials``, and the whole sweep path at the same batch), ``sweep``
(a preset sweep end to end as the command runs it: cold, then with a warm compilation cache),
``evolve`` (one EA generation per strategy; one population's Gram least squares, numpy float64
against the jitted batch), ``scorer`` (six 15 x 15 local maps), ``walk`` (env-steps/s of
``walk_sim.run`` on MuJoCo C and MJX-JAX), and ``step_parts`` (where an MJX step's time goes;
asked for by name only).
"""

from __future__ import annotations

import dataclasses
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, NamedTuple, Sequence

import numpy as np

from foothold import devices

if TYPE_CHECKING:
    from foothold.bench import BenchOptions


class Timing(NamedTuple):
    """One benchmark row before the runner adds what every record carries."""

    name: str
    device: str  # devices.device_kind of what ran it
    batch: int | None
    compile_s: float | None
    run_s: float | None
    throughput: float
    unit: str
    config: Any = None  # what was timed (hashed into config_hash)
    overrides: dict | None = None
    n_devices: int = 1
    extra: dict | None = None


class Ratio(NamedTuple):
    """A ratio record of two timings of the same call: ``numerator / denominator`` throughput."""

    name: str
    numerator: str
    denominator: str


def _host() -> str:
    return devices.device_kind(None)


def _accelerator() -> str:
    import jax

    return devices.device_kind(jax.local_devices()[0])


def _on_gpu() -> bool:
    import jax

    return jax.default_backend() != "cpu"


def timed(fn: Callable[[], Any], repeats: int) -> tuple[float, float, Any]:
    """(first call s, median of ``repeats`` timed calls s, last result); results are waited for."""
    import jax

    tic = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - tic
    times = []
    for _ in range(repeats):
        tic = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - tic)
    return first, statistics.median(times), out


def _rounded(times: Sequence[float]) -> list[float]:
    return [round(t, 4) for t in times]


def _compile(first: float, run: float) -> float:
    return max(0.0, first - run)


# --- features ------------------------------------------------------------------------------

def features(options: BenchOptions) -> list:
    import jax.numpy as jnp

    from foothold import features as feats
    from foothold.terrain import rough_terrain

    size = 500
    base = rough_terrain(seed=0).z
    reps = -(-size // base.shape[0])
    z = np.tile(base, (reps, reps))[:size, :size].copy()
    cell, f = 0.005, np.array([0.8, 0.35, -0.1], np.float32)
    z_dev, cell_dev, f_dev = jnp.asarray(z), jnp.float32(cell), jnp.asarray(f)
    repeats = options.repeats or (10 if options.quick else 30)
    problem = {"grid": [size, size], "cell_m": cell, "f": f.tolist()}
    first, core_s, got = timed(lambda: feats._feature_maps(z_dev, cell_dev, f_dev), repeats)
    first_checked, checked_s, _ = timed(lambda: feats.feature_maps(z, cell, f), repeats)
    numpy_first, numpy_s, ref = timed(lambda: feats.feature_maps_numpy(z, cell, f), max(3, repeats // 5))
    error = {n: float(np.max(np.abs(np.asarray(a) - b))) for n, a, b in zip(("k1_m", "k2_m", "k3_rad"), got, ref)}
    return [
        Timing("features_numpy", _host(), 1, None, numpy_s, 1 / numpy_s, "maps/s", problem),
        Timing("features_jit", _accelerator(), 1, _compile(first, core_s), core_s, 1 / core_s, "maps/s", problem,
               extra={"max_abs_error_vs_numpy": error}),
        Timing("features_jit_checked", _accelerator(), 1, _compile(first_checked, checked_s), checked_s,
               1 / checked_s, "maps/s", problem, extra={"note": "input checks and host-to-device copy of z"}),
        Ratio("features_jit_vs_numpy", "features_jit", "features_numpy"),
        Ratio("features_jit_checked_vs_numpy", "features_jit_checked", "features_numpy"),
    ]


# --- stance trials ---------------------------------------------------------------------------

def trial_batch(n: int, seed: int = 0):
    """``n`` trials over the primitive grid in order (cycled), seeded offsets within +-2 cm and
    directions in 45 deg steps (benchmarks/_common.make_batch's batch)."""
    from foothold import trials
    from foothold.terrain import primitive_grid

    rng = np.random.default_rng(seed)
    grid = primitive_grid()
    angle = np.radians(45.0 * rng.integers(0, 8, n))
    return trials.primitive_batch([grid[i % len(grid)] for i in range(n)], rng.uniform(-0.02, 0.02, (n, 6, 2)),
                                  np.stack([np.cos(angle), np.sin(angle)], axis=1))


def _bare_rollout(model, hfield, plan, qvel0) -> Callable[[], Any]:
    """``mujoco.rollout`` alone on the worlds of a planned batch, prepared beforehand (one
    MjModel copy per world): calls of ``sim.C_CHUNK`` worlds over one MjData per core, faster
    here than one call over all (docs/design/physics.md §6)."""
    import mujoco
    from mujoco import rollout

    from foothold import sim

    n = plan.ctrl.shape[0]
    models, states = sim.c_worlds(model, hfield, plan.qpos0, qvel0, 0, n)
    datas = [mujoco.MjData(model) for _ in range(os.cpu_count() or 1)]
    ctrl = plan.ctrl.astype(np.float64)
    chunk = sim.C_CHUNK

    def run():
        for start in range(0, n, chunk):
            stop = min(start + chunk, n)
            rollout.rollout(models[start:stop], datas, states[start:stop], ctrl[start:stop],
                            initial_warmstart=np.zeros((stop - start, model.nv)))

    return run


def trials_c(options: BenchOptions) -> list:
    from foothold import sim, trials

    n = options.batch or (32 if options.quick else 256)
    repeats = options.repeats or (3 if options.quick else 5)  # in turn, median of each: one pair is noise
    config = trials.TrialConfig(backend="c").with_overrides(**options.overrides)
    batch = trials.validate_batch(trial_batch(n))
    tic = time.perf_counter()
    model = trials.world_model(config)
    build_s = time.perf_counter() - tic
    plan = trials.plan_trials(batch, config)
    qvel0 = np.zeros((n, model.nv))
    bare = _bare_rollout(model, sim.hfield_batch(batch.heights), plan, qvel0)
    first = time.perf_counter()
    result = trials.run_trials(batch, config)  # warm-up: the plan's jit, the features' jit
    first = time.perf_counter() - first
    bare_times, sweep_times = [], []
    for _ in range(repeats):  # side by side, in turn
        tic = time.perf_counter()
        bare()
        bare_times.append(time.perf_counter() - tic)
        tic = time.perf_counter()
        result = trials.run_trials(batch, config)
        sweep_times.append(time.perf_counter() - tic)
    bare_s, sweep_s = statistics.median(bare_times), statistics.median(sweep_times)
    steps = n * plan.ctrl.shape[1]
    threads = {"threads": os.cpu_count(), "chunk": sim.C_CHUNK}
    return [
        Timing("trials_c_rollout", _host(), n, build_s, bare_s, steps / bare_s, "env-steps/s", config,
               options.overrides, extra={**threads, "times_s": _rounded(bare_times)}),
        Timing("trials_c_run_trials", _host(), n, _compile(first, sweep_s), sweep_s, steps / sweep_s, "env-steps/s",
               config, options.overrides,
               extra={**threads, "times_s": _rounded(sweep_times), "status_counts": _status_counts(result)}),
        Ratio("sweep_c_vs_rollout", "trials_c_run_trials", "trials_c_rollout"),
    ]


def _status_counts(result) -> dict:
    from foothold.status import STATUS

    return {k: int((result.status == v).sum()) for k, v in STATUS.items()}


def trials_mjx(options: BenchOptions) -> list:
    from foothold import sim, trials

    gpu = _on_gpu()
    n = options.batch or ((4096 if options.quick else 16384) if gpu else (32 if options.quick else 64))
    config = trials.TrialConfig(backend="mjx").with_overrides(**options.overrides)
    mesh = devices.batch_mesh()
    batch = trials.validate_batch(trial_batch(n))
    model = trials.world_model(config)
    plan = trials.plan_trials(batch, config)
    hfield, qvel0 = sim.hfield_batch(batch.heights), np.zeros((n, model.nv))
    first, physics_s, _ = timed(lambda: trials.rollout(model, hfield, plan, config, qvel0), 1)
    steps = n * plan.ctrl.shape[1]
    kind, n_dev = _accelerator(), mesh.size
    out = [Timing("trials_mjx_physics", kind, n, _compile(first, physics_s), physics_s, steps / physics_s,
                  "env-steps/s", config, options.overrides, n_dev, {"mesh": devices.mesh_record(mesh)})]
    if options.physics_only:
        return out
    first, trial_s, result = timed(lambda: trials.run_trials(batch, config), 1)  # warm: the features' jit
    out.append(Timing("trials_mjx_run_trials", kind, n, _compile(first, trial_s), trial_s, steps / trial_s,
                      "env-steps/s", config, options.overrides, n_dev, {"status_counts": _status_counts(result)}))
    out.append(_sweep_path(config, n, options, kind, n_dev))
    out.append(Ratio("sweep_mjx_vs_physics", "sweep_mjx", "trials_mjx_physics"))
    return out


def _sweep_path(trial_config, n: int, options: BenchOptions, kind: str, n_dev: int) -> Timing:
    """``collect.collect_primitives`` with shards of ``n`` trials into a temporary folder: one
    shard first (compile), then the rest in one resumed call, timed (steady state: planning,
    physics, results and shard files, the host's work overlapping the devices')."""
    from foothold import collect

    timed_shards = 1 if options.quick else 2
    want = (timed_shards + 1) * n
    if want <= 280:
        shape = dict(n_variants=want, directions_deg=(0.0,), repeats=1)
    else:
        shape = dict(directions_deg=tuple(45.0 * i for i in range(8)), repeats=-(-want // 2240))
    config = collect.SweepConfig(shard_trials=n, trial=trial_config, **shape)
    with tempfile.TemporaryDirectory(prefix="foothold-bench-") as tmp:
        out = Path(tmp) / "sweep"
        tic = time.perf_counter()
        collect.collect_primitives(config, out, max_shards=1, progress=False, figures=False, shard_trials=n)
        first = time.perf_counter() - tic
        tic = time.perf_counter()
        collect.collect_primitives(config, out, resume=True, max_shards=timed_shards, progress=False,
                                   figures=False, shard_trials=n)
        run_s = time.perf_counter() - tic
    steps = timed_shards * n * sum(trial_config.phase_steps().values())
    per_shard = run_s / timed_shards
    return Timing("sweep_mjx", kind, n, _compile(first, per_shard), run_s, steps / run_s, "env-steps/s",
                  config, options.overrides, n_dev, {"timed_shards": timed_shards, "first_shard_s": round(first, 3)})


# --- a preset sweep end to end ---------------------------------------------------------------

_CACHE_ENV = ("JAX_COMPILATION_CACHE_DIR", "JAX_ENABLE_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")


def sweep(options: BenchOptions) -> list:
    """``foothold collect primitives --preset P [--set ...]`` (the bench's overrides) as a fresh
    process, twice: with an empty compilation cache (what a first run costs), then with the cache
    it left (a repeated run)."""
    from foothold import collect

    gpu = _on_gpu()
    backend = "mjx" if gpu else "c"
    presets = ("quick",) if options.quick else (("paper", "gpu") if gpu else ("quick", "paper"))
    kind = _accelerator() if gpu else _host()
    out = []
    for name in presets:
        with tempfile.TemporaryDirectory(prefix="foothold-bench-") as tmp:
            walls = {}
            for label in ("cold", "warm_cache"):
                folder = Path(tmp) / label
                env = {k: v for k, v in os.environ.items() if k not in _CACHE_ENV}  # the command's own
                env[devices.CACHE_ENV] = str(Path(tmp) / "jax-cache")  # empty at first, then warm
                tic = time.perf_counter()
                run = subprocess.run([sys.executable, "-m", "foothold", "collect", "primitives", "--preset", name,
                                      "--backend", backend, "--out", str(folder), "--no-progress",
                                      "--set", ",".join(f"{k}={v}" for k, v in options.overrides.items())],
                                     capture_output=True, text=True, env=env)
                walls[label] = time.perf_counter() - tic
                if run.returncode != 0:
                    raise RuntimeError(f"the {name} sweep failed ({run.returncode}): {run.stderr[-2000:]}")
                manifest = collect.dataset.read_manifest(folder)
                timing = manifest["timing"]
                steps = sum(t["env_steps"] for t in timing.values())
                shard_s = [timing[k]["seconds"] for k in sorted(timing)]
                out.append(Timing(f"sweep_{name}_{backend}" + ("" if label == "cold" else "_warm_cache"), kind,
                                  manifest["shard_trials"], None, walls[label], steps / walls[label], "env-steps/s",
                                  manifest["config"], options.overrides, manifest["mesh"]["n_devices"],
                                  {"shard_s": shard_s, "trials": manifest["n_trials"],
                                   "note": "process wall: start, imports, compile (or cache), planning, physics, "
                                           "shards, pictures"}))
    return out


# --- learning ------------------------------------------------------------------------------

_K_LOW, _K_HIGH = np.array([-0.08, 0.0, 0.8]), np.array([0.08, 0.3, 3.0])


def planted_surface(K):
    """Smooth, non-polynomial planted surface of (K1, K2, K3) (m, m, rad)."""
    return (0.3 + 4.0 * K[:, 0] + 4.0 * np.tanh(30 * K[:, 0]) * K[:, 1]
            + 0.15 * np.cos(K[:, 2]) + 2.0 * (K[:, 1] - 0.15) ** 2)


def full_grid_data(rng):
    """pf points of the planted surface on a full 10 x 10 x 10 cell grid (1,000 points)."""
    from foothold import basis, fitness
    from foothold.cells import cell_means

    K = rng.uniform(_K_LOW, _K_HIGH, size=(60000, 3))
    r = planted_surface(K) + 0.05 * rng.normal(size=len(K))
    bounds = basis.FeatureBounds.from_data(K)
    pf = cell_means(K, r, bins=10, min_count=1, ranges=list(zip(bounds.low, bounds.high)))
    return pf, bounds, fitness.make_fit_data(pf, bounds, holdout=0.2, seed=0)


def numpy_population_fitness(genes, data) -> np.ndarray:
    """Reference: one genome at a time in numpy float64 (V on the cell grid, Gram, Cholesky)."""
    d, L = data.levels.shape
    cells = np.stack(np.unravel_index(np.arange(L**d), (L,) * d), axis=1)
    Kn = np.stack([data.levels[j, cells[:, j]] for j in range(d)], axis=1)
    train = data.train > 0
    out = np.empty(len(genes.kind))
    for p in range(len(genes.kind)):
        kind, a, b = genes.kind[p], genes.a[p], genes.b[p]
        x = Kn[:, None, :]
        f = np.where(kind == 0, (x - a) ** np.round(b), np.where(kind == 1, np.sin(b * x - a), np.exp(-b * (x - a))))
        V = np.concatenate([np.ones((len(Kn), 1)), f.prod(axis=-1)], axis=1)
        Vt = V[train]
        scale = np.linalg.norm(Vt, axis=0)
        scale[scale == 0] = 1.0
        G = (Vt / scale).T @ (Vt / scale)
        chol = np.linalg.cholesky(G + 1e-12 * np.eye(len(G)))
        coef = np.linalg.solve(chol.T, np.linalg.solve(chol, (Vt / scale).T @ data.r[train])) / scale
        out[p] = np.abs(Vt @ coef - data.r[train]).sum()
    return out


def evolve(options: BenchOptions) -> list:
    import jax
    import jax.numpy as jnp

    from foothold import basis, evolve as ea, fitness

    _, _, data = full_grid_data(np.random.default_rng(0))
    problem = {"population": 256, "n_genes": 12, "n_features": 3, "pf_points": 1000}
    repeats = options.repeats or (3 if options.quick else 8)
    chunk = 25
    out = []
    with jax.enable_x64(True):
        jdata = fitness.FitData(*map(jnp.asarray, data))
        for name in (("paper",) if options.quick else ea.STRATEGIES):
            config = ea.EvolveConfig(strategy=name, population=256, chunk=chunk, generations=chunk)
            built = ea._strategy(config, 12, data.levels.shape[0])
            state = [built.init(jax.random.key(0), jdata, 12)]
            keys = iter(range(1, 10_000))

            def step():
                state[0], best = built.step(state[0], jax.random.split(jax.random.key(next(keys)), chunk), jdata, 12)
                return best

            first, chunk_s, _ = timed(step, repeats)
            per_generation = chunk_s / chunk
            out.append(Timing(f"ea_generation_{name}", _accelerator(), 256, _compile(first, chunk_s), per_generation,
                              1 / per_generation, "generations/s", {**problem, "strategy": name}))
        ga = ea.PaperGA(256, 12, data.levels.shape[0])
        genes = ga.random_genes(jax.random.key(3), (256, 12), ea.PaperGAParams(0.1, 0.9, 1.5, 3.49))
        fit = jax.jit(fitness.population_fitness, static_argnames=("max_condition",))
        first, jit_s, batched = timed(lambda: fit(genes, jdata, 12, max_condition=1e12), repeats * 3)
        batched = np.asarray(batched)
    np_genes = basis.Genes(*(np.asarray(x) for x in genes))
    numpy_first, numpy_s, reference = timed(lambda: numpy_population_fitness(np_genes, data), 1)
    agree = float(np.median(np.abs(reference - batched) / np.maximum(np.abs(reference), 1e-12)))
    out += [
        Timing("lstsq_population_numpy", _host(), 256, None, numpy_s, 1 / numpy_s, "populations/s", problem),
        Timing("lstsq_population_jit", _accelerator(), 256, _compile(first, jit_s), jit_s, 1 / jit_s, "populations/s",
               problem, extra={"median_relative_difference_vs_numpy": agree}),
        Ratio("lstsq_population_jit_vs_numpy", "lstsq_population_jit", "lstsq_population_numpy"),
    ]
    return out


def scorer(options: BenchOptions) -> list:
    import jax
    import jax.numpy as jnp

    from foothold import features as feats, scorer as sc
    from foothold.basis import DecisionSurface, FeatureBounds, Genes

    rng = np.random.default_rng(0)
    m, n = 12, sc.LOCAL_MAP
    genes = Genes(rng.integers(0, 3, (m, 3)), rng.uniform(-1.5, 1.5, (m, 3)), rng.uniform(0, 3.49, (m, 3)))
    bounds = FeatureBounds(np.array([-0.1, 0.0, 0.0]), np.array([0.1, 0.3, np.pi]))
    surface = DecisionSurface(genes, rng.normal(size=m + 1), bounds)
    s = sc.Scorer(surface, sc.ScorerConfig(q_threshold=0.5))
    K = np.stack([rng.uniform(-0.1, 0.1, (6, n, n)), rng.uniform(0, 0.3, (6, n, n)),
                  rng.uniform(0.5, 3.0, (6, n, n))], axis=-1)
    k4 = np.asarray(feats.k4_map((n, n), 0.005, (n // 2, n // 2)))
    reachable = rng.uniform(size=(6, n, n)) > 0.1
    repeats = options.repeats or (50 if options.quick else 200)
    problem = {"maps": 6, "map_size": n, "n_genes": m, "n_features": 3}
    first_select, select_s, _ = timed(lambda: s.select(K, k4, reachable).best_rc, repeats)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    arrays = (Genes(jnp.asarray(surface.genes.kind, jnp.int32), f32(surface.genes.a), f32(surface.genes.b)),
              f32(surface.coef), f32(bounds.low), f32(bounds.high))
    pure = jax.jit(lambda sf, K, k4, r: sc.assess_local_maps(sf, K, k4, r, k=8.0, q_threshold=0.5).best_rc)
    K32, k4_32, reach = jnp.asarray(K, jnp.float32), jnp.asarray(k4, jnp.float32), jnp.asarray(reachable)
    first_jit, jit_s, _ = timed(lambda: pure(arrays, K32, k4_32, reach), repeats)
    z = (rng.normal(size=(200, 200)) * 0.01).astype(np.float32)
    centers, f = rng.integers(10, 190, (6, 2)), np.tile([[-0.04, 0.0, 0.0]], (6, 1))
    first_maps, maps_s, _ = timed(lambda: sc.local_maps(z, 0.005, centers, f)[0], max(repeats // 4, 10))
    kind = _accelerator()
    return [
        Timing("scoring_jit", kind, 6, _compile(first_jit, jit_s), jit_s, 1 / jit_s, "selections/s", problem,
               extra={"what": "assess_local_maps, float32, jitted"}),
        Timing("scoring_select", kind, 6, _compile(first_select, select_s), select_s, 1 / select_s, "selections/s",
               problem, extra={"what": "Scorer.select, float64, input checks, host copies"}),
        Timing("scoring_local_maps", kind, 6, _compile(first_maps, maps_s), maps_s, 1 / maps_s, "selections/s",
               problem, extra={"what": "six local maps cut from a 200 x 200 terrain with their features"}),
    ]


# --- walking -------------------------------------------------------------------------------

def walk(options: BenchOptions) -> list:
    from foothold import gait, sim, walk as walking, walk_sim
    from foothold.terrain import rough_terrain

    steps, walkers = (4, 2) if options.quick else (20, 6)
    # the overrides' physics fields (--set mjx_tree=1...) change the walk's SimConfig; its
    # trial fields do not apply to a walk
    physics_fields = {f.name for f in dataclasses.fields(sim.SimConfig)}
    overrides = {k: v for k, v in options.overrides.items() if k in physics_fields}
    physics = dataclasses.replace(walking.WalkConfig().sim, **overrides)
    terrain = walking.prepare_terrain(rough_terrain(seed=5, size=(1.6, 1.6)))
    out = []
    for backend in ("c", "mjx"):
        config = walking.WalkConfig(steps=steps, path="straight", backend=backend, sim=physics)
        cmds = gait.commands(config.path, config.steps, config.gait)
        starts = np.tile([-0.5 * steps * config.gait.step_length, 0.0, 0.0], (walkers, 1))
        starts[:, 1] = np.linspace(-0.05, 0.05, walkers)
        batch = walk_sim.Batch(terrains=(terrain,) * walkers, choices=np.arange(walkers) % 2, starts=starts,
                               commands=np.repeat(cmds[None], walkers, axis=0))
        first, run_s, walks = timed(lambda: walk_sim.run(batch, config, (), progress=False), 1)
        kind = _host() if backend == "c" else _accelerator()
        n_dev = 1 if backend == "c" else devices.batch_mesh().size
        out.append(Timing(f"walk_{backend}", kind, walkers, _compile(first, run_s), run_s, walks.env_steps / run_s,
                          "env-steps/s", config, overrides, n_dev, {"steps": steps, "env_steps": walks.env_steps}))
    return out


# --- where an MJX step's time goes -----------------------------------------------------------

def step_parts(options: BenchOptions) -> list:
    """One MJX step of the trial worlds at their initial pose against its kinematics and
    collision alone (a fresh Data each call: the throughput ceiling of one step)."""
    import jax
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver, smooth

    from foothold import mjx_collision, sim, trials

    n = options.batch or (4096 if _on_gpu() else 64)
    repeats = options.repeats or 20
    config = trials.TrialConfig(backend="mjx").with_overrides(**options.overrides)
    physics = config.sim
    batch = trials.validate_batch(trial_batch(n))
    model = trials.world_model(config)
    plan = trials.plan_trials(batch, config)
    mx = mjx.put_model(model)
    in_axes = jax.tree_util.tree_map(lambda _: None, mx).replace(hfield_data=0)
    args = (jax.numpy.asarray(sim.hfield_batch(batch.heights)), jax.numpy.asarray(plan.qpos0, "float32"),
            jax.numpy.asarray(plan.ctrl[:, 0]))

    def over_worlds(one):
        return jax.jit(lambda h, q, u: jax.vmap(lambda m, q, u: one(m, mjx.make_data(m).replace(qpos=q, ctrl=u)),
                                                in_axes=(in_axes, 0, 0))(mx.replace(hfield_data=h), q, u))

    parts = {"step": over_worlds(lambda m, d: mjx.step(m, d).qpos),
             "kinematics_collision": over_worlds(
                 lambda m, d: collision_driver.collision(m, smooth.kinematics(m, d))._impl.contact.dist),
             "kinematics": over_worlds(lambda m, d: smooth.kinematics(m, d).xpos)}
    out = []
    with mjx_collision.use(physics.mjx_contacts, physics.mjx_collider):  # each part traces here
        for name, fn in parts.items():
            first, per_call, _ = timed(lambda: fn(*args), repeats)
            out.append(Timing(f"step_parts_{name}", _accelerator(), n, _compile(first, per_call), per_call,
                              n / per_call, "env-steps/s", config, options.overrides))
    return out


STAGES: dict[str, Callable[[BenchOptions], list]] = {
    "features": features, "trials_c": trials_c, "trials_mjx": trials_mjx, "sweep": sweep, "evolve": evolve,
    "scorer": scorer, "walk": walk, "step_parts": step_parts,
}
DEFAULT_STAGES = ("features", "trials_c", "trials_mjx", "sweep", "evolve", "scorer", "walk")
