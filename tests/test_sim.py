"""Simulation backends: standing smoke tests (MuJoCo C and MJX), hfield handling, backend errors."""

from __future__ import annotations

import signal
import threading
import time

import mujoco
import numpy as np
import pytest

from foothold import interrupts, robot, sim
from foothold.terrain import TerrainError

STAND_STEPS = 2500  # 5 s at 2 ms
SETTLED_STEP = 249  # 0.5 s: drift is measured from here (the first steps sink the feet in)
DRIFT_TOL = 1e-3  # m
MJX_C_TOL = 1e-3  # m: MJX (4 contacts per foot on an hfield) creeps up to ~0.5 mm in 4.5 s


PHYSICS = sim.SimConfig()  # MuJoCo's solver defaults, MJX's four contacts per foot


@pytest.fixture(scope="module")
def model():
    # a world that covers the feet: 0.36 x 0.36 m
    return sim.build_model((73, 73), 0.005, (-0.18, -0.18), PHYSICS)


def _standing(model, backend):
    q = robot.stand_pose()
    qpos0 = np.r_[0.0, 0.0, robot.STAND_HEIGHT, 1, 0, 0, 0, q][None]
    ctrl = np.tile(q, (1, STAND_STEPS, 1))
    hfield = sim.hfield_batch(np.zeros((1, 73, 73)))
    return sim.simulate(model, hfield, qpos0, np.zeros((1, model.nv)), ctrl,
                        (SETTLED_STEP, STAND_STEPS - 1), PHYSICS, backend=backend)


@pytest.fixture(scope="module")
def mjx_standing(model):
    return _standing(model, "mjx")  # one compile (~15 s on 2 cores), shared


def _check_standing(rec):
    assert rec.finite.all()
    assert np.all(np.isfinite(rec.feet)) and np.all(np.isfinite(rec.trunk_pos))
    drift = abs(rec.trunk_pos[0, 1, 2] - rec.trunk_pos[0, 0, 2])
    assert drift < DRIFT_TOL
    clearance = rec.trunk_pos[0, 1, 2] - robot.TRUNK_HALF[2]
    assert 0.015 <= clearance <= 0.070
    assert rec.min_upright[0] > 0.999  # level
    # feet stay put on flat ground
    assert np.abs(rec.feet[0, 1] - rec.feet[0, 0]).max() < 1e-3


def test_standing_still_mujoco_c(model):
    _check_standing(_standing(model, "c"))


def test_standing_still_mjx(mjx_standing):
    _check_standing(mjx_standing)


def test_mjx_matches_c_standing(model, mjx_standing):
    c = _standing(model, "c")
    np.testing.assert_allclose(mjx_standing.trunk_pos, c.trunk_pos, atol=MJX_C_TOL)
    np.testing.assert_allclose(mjx_standing.feet, c.feet, atol=MJX_C_TOL)


def test_each_world_has_its_own_terrain(model):
    """A 2 cm plateau under the whole robot in world 1 lifts it by 2 cm relative to world 0."""
    q = robot.stand_pose()
    heights = np.zeros((2, 73, 73), np.float32)
    heights[1] = 0.02
    qpos0 = np.tile(np.r_[0.0, 0.0, robot.STAND_HEIGHT, 1, 0, 0, 0, q], (2, 1))
    qpos0[1, 2] += 0.02
    rec = sim.simulate(model, sim.hfield_batch(heights), qpos0, np.zeros((2, model.nv)),
                       np.tile(q, (2, 300, 1)), (299,), PHYSICS, backend="c")
    np.testing.assert_allclose(rec.feet[1, 0, :, 2] - rec.feet[0, 0, :, 2], 0.02, atol=2e-4)


def test_slide_at_marks_has_the_bits_of_the_whole_array_formulas():
    """sim._slide_at_marks (world by world, the norm's squares summed by hand) against the
    plain formulas on whole arrays, cumsum of v dt and of |v| dt, at the marks: equal bytes, for
    velocities with zeros (feet in the air), large and tiny values, and marks at both ends."""
    rng = np.random.default_rng(3)
    v32 = (rng.standard_normal((5, 300, 6, 3)) * 10.0 ** rng.integers(-6, 2, (5, 300, 6, 1))).astype(np.float32)
    v32[rng.random((5, 300, 6)) < 0.4] = 0.0
    marks, dt = np.array([0, 17, 150, 299]), 0.002
    v = v32.astype(np.float64)
    slide = np.cumsum(v * dt, axis=-3)[:, marks]
    path = np.cumsum(np.linalg.norm(v, axis=-1) * dt, axis=-2)[:, marks]
    got_slide, got_path = sim._slide_at_marks(v32, dt, marks)
    assert got_slide.dtype == got_path.dtype == np.float64
    assert got_slide.tobytes() == slide.tobytes() and got_path.tobytes() == path.tobytes()


def test_mujoco_c_recordings_do_not_depend_on_the_calls_or_threads(model):
    """Worker threads take batches of worlds from a shared list and record each batch as soon
    as it is simulated: one call, calls of two or of one world, and one to three threads give
    the same bytes in the worlds' order (contact.c_slip_velocity runs a single world as a
    pair, since XLA:CPU compiles a batch of one to other round-off). Calls of one world reuse
    their thread's MjModel copy and output buffers for each world's own terrain and start."""
    q = robot.stand_pose()
    heights = np.zeros((5, 73, 73), np.float32)
    heights[:, 30:45, 30:45] = np.linspace(0.0, 0.02, 5)[:, None, None]  # each world its own
    heights += np.linspace(0.0, 0.004, 5)[:, None, None]  # under the feet too
    qpos0 = np.tile(np.r_[0.0, 0.0, robot.STAND_HEIGHT + 0.01, 1, 0, 0, 0, q], (5, 1))
    qpos0[:, 2] += np.linspace(0.0, 0.02, 5)
    ctrl = np.tile(q, (5, 120, 1)) + np.linspace(0.0, 0.2, 120)[None, :, None] * (np.arange(18) % 3 == 1)
    args = (model, sim.hfield_batch(heights), qpos0, np.zeros((5, model.nv)), ctrl.astype(np.float32), (40, 119))
    whole = sim._simulate_c(*args, chunk=5, threads=1)
    for chunk, threads in ((2, 2), (1, 3), (1, 1)):
        parts = sim._simulate_c(*args, chunk=chunk, threads=threads)
        for name, a, b in zip(whole._fields, whole, parts):
            assert np.array_equal(a, b, equal_nan=True), (chunk, threads, name)
    assert np.abs(whole.slide_path).max() > 0  # the feet moved: the slides were recorded


def test_c_worlds_reused_copies_take_each_call_s_terrains(model):
    """MjModel copies kept between calls and given other worlds' terrains simulate as fresh
    copies do, byte for byte, and the list grows where a call has more worlds than it holds."""
    from mujoco import rollout

    q = robot.stand_pose()
    heights = np.random.default_rng(3).uniform(0.0, 0.01, (4, 73, 73)).astype(np.float32)
    hfield = sim.hfield_batch(heights)
    qpos0 = np.tile(np.r_[0.0, 0.0, robot.STAND_HEIGHT + 0.012, 1, 0, 0, 0, q], (4, 1))
    qvel0 = np.zeros((4, model.nv))
    reuse: list = []
    sim.c_worlds(model, hfield, qpos0, qvel0, 0, 1, reuse)  # the first world's terrain
    assert len(reuse) == 1
    models, states = sim.c_worlds(model, hfield, qpos0, qvel0, 1, 4, reuse)
    assert len(reuse) == 3 and all(a is b for a, b in zip(models, reuse))
    fresh, fresh_states = sim.c_worlds(model, hfield, qpos0, qvel0, 1, 4)
    for a, b in zip(models, fresh):
        assert np.array_equal(a.hfield_data, b.hfield_data)
    assert not np.array_equal(models[0].hfield_data, models[1].hfield_data)
    ctrl = np.tile(q, (3, 60, 1))
    warm = np.zeros((3, model.nv))
    got = rollout.rollout(models, mujoco.MjData(model), states, ctrl, initial_warmstart=warm)
    want = rollout.rollout(fresh, mujoco.MjData(model), fresh_states, ctrl, initial_warmstart=warm)
    assert np.array_equal(states, fresh_states)
    assert all(np.array_equal(a, b) for a, b in zip(got, want))


def test_mujoco_c_calls_cover_the_batch_and_shrink_towards_its_end():
    for n, threads in ((1, 2), (3, 2), (5, 1), (32, 2), (257, 2), (1400, 16), (5600, 2)):
        calls = sim._c_calls(n, threads)
        assert calls[0][0] == 0 and calls[-1][1] == n
        assert all(a[1] == b[0] for a, b in zip(calls, calls[1:]))  # in order, no gap, no overlap
        sizes = [b - a for a, b in calls]
        assert max(sizes) <= sim.C_CHUNK + sim.C_MIN_CALL - 1
        assert min(sizes) >= min(n, sim.C_MIN_CALL)
        assert all(a >= b for a, b in zip(sizes[:-1], sizes[1:-1]))  # shrinking, but for the rest
        if n >= 256:
            assert max(sizes[-3:]) < 2 * sim.C_MIN_CALL


def test_engine_progress_bars_follow_progress_bars_switch(model, capsys):
    """``--no-progress`` reaches the engines' own bars: a C batch of more than one call draws
    its "MuJoCo C rollout" bar, and none inside ``sim.progress_bars(False)``."""
    n = sim.C_CHUNK + 16
    q = robot.stand_pose()
    qpos0 = np.tile(np.r_[0.0, 0.0, robot.STAND_HEIGHT, 1, 0, 0, 0, q], (n, 1))
    ctrl = np.tile(q, (n, 10, 1)).astype(np.float32)
    hfield = sim.hfield_batch(np.zeros((n, 73, 73), np.float32))
    args = (model, hfield, qpos0, np.zeros((n, model.nv)), ctrl, (9,), PHYSICS)
    loud = sim.simulate(*args, backend="c")
    assert "MuJoCo C rollout" in capsys.readouterr().err
    with sim.progress_bars(False):
        quiet = sim.simulate(*args, backend="c")
    assert "MuJoCo C rollout" not in capsys.readouterr().err
    assert np.array_equal(loud.feet, quiet.feet)
    sim.simulate(*args, backend="c")  # after the block: the bar is back
    assert "MuJoCo C rollout" in capsys.readouterr().err


def test_mujoco_c_worker_error_surfaces(model):
    """An engine error in one worker thread reaches the caller (and stops the other workers)."""
    q = robot.stand_pose()
    qpos0 = np.tile(np.r_[0.0, 0.0, robot.STAND_HEIGHT, 1, 0, 0, 0, q], (8, 1))
    ctrl = np.tile(q, (8, 20, 1)).astype(np.float32)
    with pytest.raises(ValueError):  # start poses of the wrong size, refused in a worker
        sim._simulate_c(model, sim.hfield_batch(np.zeros((8, 73, 73), np.float32)), qpos0[:, :-1],
                        np.zeros((8, model.nv)), ctrl, (19,), chunk=2, threads=2)


def test_a_ctrl_c_stops_the_mujoco_c_workers_after_their_current_call(model, monkeypatch, python_sigint):
    """The batch is not run to its end: each worker ends its call, and no other starts."""
    q = robot.stand_pose()
    n = 12
    qpos0 = np.tile(np.r_[0.0, 0.0, robot.STAND_HEIGHT + 0.01, 1, 0, 0, 0, q], (n, 1))
    ctrl = np.tile(q, (n, 40, 1)).astype(np.float32)
    recorded = []
    record = sim._c_recording

    def recording(*args):
        recorded.append(1)
        if len(recorded) == 1:
            signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)
            time.sleep(0.5)  # the main thread takes the signal while this worker is still busy
        return record(*args)

    monkeypatch.setattr(sim, "_c_recording", recording)
    with interrupts.handling(), pytest.raises(KeyboardInterrupt):
        sim._simulate_c(model, sim.hfield_batch(np.zeros((n, 73, 73), np.float32)), qpos0,
                        np.zeros((n, model.nv)), ctrl, (39,), chunk=1, threads=2)
    assert len(recorded) <= 3 < n  # the call that signalled, the other thread's, at most one more


def test_hfield_batch_fixed_vertical_map():
    z = np.zeros((2, 5, 5), np.float32)
    z[1, 2, 2] = 0.03
    data = sim.hfield_batch(z)
    assert data.shape == (2, 25)
    np.testing.assert_allclose(sim.Z_MIN + data * sim.Z_ELEVATION, z.reshape(2, -1), atol=1e-7)
    with pytest.raises(TerrainError, match="outside the fixed hfield range"):
        sim.hfield_batch(z + 0.06)
    with pytest.raises(TerrainError):
        sim.hfield_batch(np.full((1, 5, 5), np.nan))
    with pytest.raises(TerrainError):
        sim.hfield_batch(np.zeros((5, 5)))


def test_backend_errors():
    with pytest.raises(sim.BackendError, match="unknown backend"):
        sim.resolve_backend("bullet")
    try:
        import warp  # noqa: F401
    except ImportError:
        with pytest.raises(sim.BackendError, match="warp"):
            sim.resolve_backend("warp")
    assert sim.resolve_backend("auto") in ("c", "mjx")


def test_sim_config_rejects_bad_physics():
    with pytest.raises(ValueError):
        sim.SimConfig(cone="round")
    with pytest.raises(ValueError):
        sim.SimConfig(solref=(0.001, 1.0))  # below 2 dt
    with pytest.raises(ValueError):
        sim.SimConfig(dt=0.0)
    with pytest.raises(ValueError, match="mjx_contacts must be 2 or 4"):
        sim.SimConfig(mjx_contacts=3)
    with pytest.raises(ValueError, match="mjx_collider must be"):
        sim.SimConfig(mjx_collider="mesh")


def test_simulate_refuses_a_config_the_model_was_not_built_with(model):
    """simulate's physics config is the one its model came from: a model and a config that
    disagree (say, another time step or joint limits) stop before any rollout."""
    q = robot.stand_pose()
    args = (model, sim.hfield_batch(np.zeros((1, 73, 73))),
            np.r_[0.0, 0.0, robot.STAND_HEIGHT, 1, 0, 0, 0, q][None], np.zeros((1, model.nv)),
            np.tile(q, (1, 3, 1)), (2,))
    for change in (dict(dt=0.001), dict(joint_limits=False), dict(iterations=4)):
        with pytest.raises(sim.ModelConfigError, match=next(iter(change))):
            sim.simulate(*args, sim.SimConfig(**change), backend="c")
    assert sim.simulate(*args, PHYSICS, backend="c").finite.all()


def test_cli_backends_are_sims():
    from foothold import cli

    assert cli.BACKENDS == sim.BACKENDS


def test_a_traced_program_is_kept_beside_the_compilation_cache(tmp_path, monkeypatch, model):
    """sim._kept_program: with a cache folder the traced program is written there (jax.export)
    and the next build loads it instead of tracing; another signature traces again, a damaged
    file is traced again and replaced, and without a cache, or for a program jax.export
    refuses, nothing is kept."""
    import jax
    import jax.numpy as jnp

    from foothold import devices

    mesh = devices.batch_mesh()
    sharding = devices.batch_sharding(mesh)
    specs = [jax.ShapeDtypeStruct((4, 3), jnp.float32, sharding=sharding)]
    traced = []

    def trace(scale=2.0):
        traced.append(scale)
        return devices.batch_map(lambda x: (jnp.sin(x) * scale, x.sum(axis=1)), mesh)

    def build(signature, trace_fn=trace):
        program = sim._kept_program(trace_fn, specs, signature, model, mesh)
        return [np.asarray(y) for y in program.lower(*specs).compile()(x)]

    x = jax.device_put(np.arange(12, dtype=np.float32).reshape(4, 3), sharding)
    want = [np.sin(np.asarray(x)) * 2.0, np.asarray(x).sum(axis=1)]
    monkeypatch.setattr(devices, "compilation_cache_in_use", lambda: str(tmp_path))
    first = build(("t", 1))
    kept = list((tmp_path / sim.PROGRAMS_FOLDER).glob("t-*.jaxexport"))
    assert len(kept) == 1 and traced == [2.0]

    def refuse():
        raise AssertionError("traced although a kept program exists")
    second = build(("t", 1), refuse)
    for a, b, w in zip(first, second, want):
        np.testing.assert_allclose(a, w, rtol=1e-6)
        assert a.tobytes() == b.tobytes()

    build(("t", 2), lambda: trace(3.0))  # another signature: its own file
    assert traced == [2.0, 3.0] and len(list((tmp_path / sim.PROGRAMS_FOLDER).glob("t-*"))) == 2
    kept[0].write_bytes(b"not a program")
    again = build(("t", 1))
    assert traced == [2.0, 3.0, 2.0] and again[0].tobytes() == first[0].tobytes()
    assert kept[0].read_bytes() != b"not a program"
    monkeypatch.setattr(devices, "compilation_cache_in_use", lambda: None)
    build(("u", 1))
    assert traced[-1] == 2.0 and not list((tmp_path / sim.PROGRAMS_FOLDER).glob("u-*"))

    def refused(fn, **kwargs):
        raise ValueError("a custom call jax.export does not take")
    monkeypatch.setattr(devices, "compilation_cache_in_use", lambda: str(tmp_path))
    monkeypatch.setattr(jax.export, "export", refused)
    used = build(("v", 1))  # refused by jax.export: used as traced, nothing kept
    assert used[0].tobytes() == first[0].tobytes() and not list((tmp_path / sim.PROGRAMS_FOLDER).glob("v-*"))


def test_programs_queued_in_the_mjx_thread_can_be_dropped():
    """sim.cancel_pending_mjx (an interrupted sweep): what is queued and not started is
    cancelled, the running one finishes, and the next program gets a fresh thread."""
    import threading

    started, gate = threading.Event(), threading.Event()
    worker = sim._mjx_thread()
    running = worker.submit(lambda: (started.set(), gate.wait(30))[1])
    queued = worker.submit(lambda: "ran")
    assert started.wait(30)
    sim.cancel_pending_mjx()
    gate.set()
    assert running.result(timeout=30) is True and queued.cancelled()
    assert sim._mjx_thread() is not worker and sim._mjx_thread().submit(lambda: 1).result(timeout=30) == 1


@pytest.mark.parametrize("n_world", [1, sim.HFIELD_BLOCK + 1, 3 * sim.HFIELD_BLOCK - 5])
def test_hfield_batch_blocks_give_the_plain_formulas_bits(n_world):
    """Blocks of worlds computed in threads: the same float32 bits as the whole batch in one
    float64 expression, ends of the vertical map included, for float32 and float64 heights."""
    lo, hi = sim.Z_RANGE
    rng = np.random.default_rng(n_world)
    for dtype in (np.float32, np.float64):
        heights = rng.uniform(lo, hi, size=(n_world, 9, 7)).astype(dtype)
        heights.flat[:3] = [lo, hi, 0.0]
        plain = np.clip((heights.astype(np.float64) - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)
        got = sim.hfield_batch(heights)
        assert got.dtype == np.float32 and got.shape == (n_world, 63)
        np.testing.assert_array_equal(got.view(np.uint32), plain.reshape(n_world, -1).view(np.uint32))


@pytest.mark.parametrize("where", [0, sim.HFIELD_BLOCK, 3 * sim.HFIELD_BLOCK - 6])
def test_world_height_checks_over_blocks_find_any_bad_world(where):
    """The checks read a batch of many blocks in threads: a NaN, an Inf or a height off the
    vertical map in any one world is found, and the error names the whole batch's range."""
    lo, hi = sim.Z_RANGE
    heights = np.random.default_rng(where).uniform(lo, hi, size=(3 * sim.HFIELD_BLOCK - 5, 6, 6)).astype(np.float32)
    assert sim.check_world_heights(heights) is not None
    for bad in (np.nan, np.inf, -np.inf):
        z = heights.copy()
        z[where, 1, 4] = bad
        with pytest.raises(TerrainError, match="NaN/Inf"):
            sim.check_world_heights(z)
    z = heights.copy()
    z[where, 2, 3] = hi + 0.01
    z[-1, 0, 0] = lo
    with pytest.raises(TerrainError, match=rf"\[{lo:.4f}, {hi + 0.01:.4f}\] m fall outside"):
        sim.hfield_batch(z)


def test_the_mjx_runner_keys_and_keeps_its_program_by_the_swaps(monkeypatch):
    """The MJX swaps a runner traces with (SimConfig.mjx_*, as sim.MjxSwaps) are part of the
    kept program's signature, so a program kept without one is never served with it, and so
    is the form their "auto" resolves to (mjx_collision.xla_off_gpu); a model a swap refuses
    is refused before anything is traced or kept."""
    from foothold import mjx_newton, trials

    seen = []

    def kept(trace, specs, signature, model, mesh):
        seen.append(signature)
        raise RuntimeError("stop before tracing")

    monkeypatch.setattr(sim, "_kept_program", kept)
    model = trials.world_model(trials.TrialConfig(backend="mjx"))
    both = sim.MjxSwaps.of(sim.SimConfig(mjx_tree=True, mjx_newton=True), "jax")
    for swaps in (sim.MjxSwaps(), both):
        with pytest.raises(RuntimeError, match="stop before tracing"):
            sim._mjx_runner(model, 3, (2,), 4, "jax", swaps=swaps)
    assert seen[0][:-2] == seen[1][:-2] and seen[0][-2:] == (sim.MjxSwaps(), None) and seen[1][-2:] == (both, None)
    from foothold import mjx_collision

    with mjx_collision.xla_off_gpu(), pytest.raises(RuntimeError, match="stop before tracing"):
        sim._mjx_runner(model, 3, (2,), 4, "jax", swaps=both)  # "auto" is the XLA form there: its own program
    assert seen[2][:-1] == seen[1][:-1] and seen[2][-1] == "xla"
    seen.clear()
    elliptic = sim._copy_model(model)
    elliptic.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    with pytest.raises(mjx_newton.NewtonModelError, match="elliptic"):
        sim._mjx_runner(elliptic, 3, (2,), 4, "jax", swaps=sim.MjxSwaps(newton=True))
    assert not seen
