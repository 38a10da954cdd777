"""Stance trials: contract shapes, f and K4, statuses, NaN isolation, input errors; slow physics
acceptance (creep vs spread, terrain classes) and MJX against MuJoCo C."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from foothold import robot, sim, trials
from foothold.terrain import TerrainError

FLAT_SLIPPAGE_MAX = 0.02  # slippage / |f| of any foot on flat ground (sliding at the contact)
FLAT_SLIPPAGE_MEDIAN_MAX = 0.01  # ... their median: no rolling floor (centre displacement: 0.06)
PARITY_SPEARMAN_MIN = 0.9
PARITY_MEDIAN_DIFF_MAX = 0.2  # of the median slippage


def _batch(variants, rng, offset=0.015):
    n = len(variants)
    angle = rng.uniform(0, 2 * np.pi, n)
    return trials.primitive_batch(variants, rng.uniform(-offset, offset, (n, 6, 2)),
                                  np.stack([np.cos(angle), np.sin(angle)], axis=1))


VARIANTS = [("hill", 0.0, 0), ("peak", 0.03, 0), ("hole", 0.03, 0), ("slope", 0.02, 90)]


@pytest.fixture(scope="module")
def small_batch():
    return _batch(VARIANTS, np.random.default_rng(1))


@pytest.fixture(scope="module")
def c_result(small_batch):
    return trials.run_trials(small_batch, trials.TrialConfig(backend="c"))


def test_result_contract(small_batch, c_result):
    r, n = c_result, len(VARIANTS)
    assert r.p_start.shape == r.p_end.shape == r.f.shape == (n, 6, 3)
    assert r.slippage.shape == (n, 6) and r.features.shape == (n, 6, 4)
    assert r.status.shape == (n, 6) and r.status.dtype == np.int8
    config = trials.TrialConfig()
    assert r.steps_simulated == n * sum(config.phase_steps().values())
    for name in ("sliding", "sliding_path", "rest_offset", "cell_height"):
        assert getattr(r, name).shape == (n, 6), name
    assert r.target.shape == (n, 6, 3) and r.terrain_features.shape == (n, 6, 3)
    # slippage is the sliding at the contact over |f|; its path is at least as long
    np.testing.assert_allclose(r.slippage, r.sliding / np.linalg.norm(r.f, axis=-1), rtol=1e-5)
    assert np.all(r.sliding_path >= r.sliding - 1e-9)
    # every foot is sent to the centre of its cell, at the height where the sphere rests there
    cells = trials.world_xy_to_rc(small_batch.footholds)
    np.testing.assert_allclose(r.target[..., :2], trials.world_rc_to_xy(cells), atol=1e-9)
    np.testing.assert_allclose(r.target[..., 2], trials.resting_heights(small_batch.heights, r.target[..., :2]))
    np.testing.assert_allclose(r.rest_offset, np.linalg.norm(r.p_start - r.target, axis=-1), rtol=1e-6)
    # K4 = distance from the nominal foothold (of the foothold cell's centre), m
    np.testing.assert_allclose(
        r.features[..., 3], np.linalg.norm(r.target[..., :2] - robot.NOMINAL_XY, axis=-1), atol=1e-6)
    # on flat ground the feet start their loaded phase on their footholds (on a peak's flank
    # they may already have slid off while the robot settled: that is physics, not error)
    np.testing.assert_allclose(r.p_start[0, :, :2], r.target[0, :, :2], atol=0.003)


def test_f_is_minus_the_trunk_displacement(small_batch, c_result):
    d = np.concatenate([small_batch.direction, np.zeros((len(VARIANTS), 1))], axis=1)
    step = trials.TrialConfig().step_length
    for leg in range(6):
        # tripod B carries the trunk forward (f = -s d), tripod A carries it back (f = +s d)
        sign = 1.0 if leg in robot.TRIPODS[0] else -1.0
        np.testing.assert_allclose(c_result.f[:, leg], sign * step * d, atol=1e-12)


def test_flat_ground_hardly_slips(c_result):
    flat = c_result.slippage[0]  # the 0 cm hill is flat
    assert np.all(c_result.status[0] == trials.STATUS["ok"])
    assert np.all(flat < FLAT_SLIPPAGE_MAX) and np.median(flat) <= FLAT_SLIPPAGE_MEDIAN_MAX
    # the foot centres moved more than that: the feet rolled as the legs turned
    centre = np.linalg.norm(c_result.p_end[0] - c_result.p_start[0], axis=-1)
    assert np.median(centre) > 3 * np.median(c_result.sliding[0])
    assert np.all(c_result.features[0, :, :2] == 0)  # K1 = K2 = 0
    np.testing.assert_allclose(c_result.features[0, :, 2], np.pi / 2, atol=1e-5)


def test_nan_world_is_flagged_and_isolated(small_batch, c_result):
    qvel = np.zeros((len(VARIANTS), 24))
    qvel[2, 0] = np.nan
    r = trials.run_trials(small_batch, trials.TrialConfig(backend="c"), initial_qvel=qvel)
    assert np.all(r.status[2] == trials.STATUS["nonfinite"])
    keep = [0, 1, 3]
    np.testing.assert_array_equal(r.p_end[keep], c_result.p_end[keep])
    np.testing.assert_array_equal(r.status[keep], c_result.status[keep])


def test_nan_world_is_flagged_and_isolated_mjx(small_batch):
    sub = trials.TrialBatch(*(np.asarray(x)[:2] for x in small_batch))
    qvel = np.zeros((2, 24))
    qvel[1, 2] = np.inf
    config = trials.TrialConfig(backend="mjx")
    r = trials.run_trials(sub, config, initial_qvel=qvel)
    assert np.all(r.status[1] == trials.STATUS["nonfinite"])
    assert np.all(r.status[0] == trials.STATUS["ok"]) and np.all(np.isfinite(r.p_end[0]))
    assert np.all(r.slippage[0] < FLAT_SLIPPAGE_MAX)


def test_unreachable_and_fell_statuses(rng):
    flat = trials.primitive_batch([("hill", 0.0, 0)] * 2, np.zeros((2, 6, 2)), [[1.0, 0.0]] * 2)
    far = flat.footholds.copy()
    far[0, robot.LM] += [0.12, 0.0]  # 53 deg ahead of the middle leg: beyond the coxa range
    r = trials.run_trials(flat._replace(footholds=far), trials.TrialConfig(backend="c"))
    assert r.status[0, robot.LM] == trials.STATUS["unreachable"]
    assert np.all(r.status[1] == trials.STATUS["ok"])
    # servo compliance lets the trunk sag a few mm over its loaded feet: with a drop threshold
    # tighter than that sag every trial counts as fallen
    tight = trials.TrialConfig(backend="c", fell_drop=0.0005)
    r = trials.run_trials(flat, tight)
    assert np.all(r.status == trials.STATUS["fell"])


def test_bad_input_raises_before_simulating(small_batch):
    with pytest.raises(trials.TrialError, match="heights must be"):
        trials.run_trials(small_batch._replace(heights=small_batch.heights[:, :10]))
    with pytest.raises(trials.TrialError, match="unit"):
        trials.run_trials(small_batch._replace(direction=small_batch.direction * 2))
    with pytest.raises(trials.TrialError, match="footholds must lie"):
        trials.run_trials(small_batch._replace(footholds=small_batch.footholds + 0.2))
    with pytest.raises(TerrainError):
        trials.run_trials(small_batch._replace(heights=small_batch.heights + 0.08))
    with pytest.raises(trials.TrialError):
        trials.run_trials(small_batch, initial_qvel=np.zeros((1, 24)))
    with pytest.raises(trials.TrialError):
        trials.TrialConfig(step_length=-0.01)
    with pytest.raises(trials.TrialError):
        trials.TrialConfig(backend="ode")
    with pytest.raises(trials.TrialError, match="offsets"):
        trials.primitive_batch(VARIANTS, np.zeros((2, 6, 2)), np.zeros((4, 2)))


def test_primitive_batch_places_six_copies():
    from foothold.terrain import primitive

    b = trials.primitive_batch([("peak", 0.04, 0)], np.zeros((1, 6, 2)), [[1.0, 0.0]])
    rc = trials.world_xy_to_rc(robot.NOMINAL_XY)
    np.testing.assert_allclose(b.heights[0][rc[:, 0], rc[:, 1]], 0.04)
    assert b.heights[0].sum() == pytest.approx(6 * primitive("peak", 0.04, 0).sum(), rel=1e-5)


def test_primitive_batch_worlds_of_repeated_variants_are_their_own_copies():
    """A variant that repeats in a batch (each distinct world is built once) gives every world
    its six patches exactly, in worlds that share no memory."""
    from foothold.terrain import primitive

    variants = [("ridge", 0.02, 45), ("hole", 0.03, 0), ("ridge", 0.02, 45), ("step", 0.01, 90),
                ("hole", 0.03, 0), ("ridge", 0.02, 45)]
    b = trials.primitive_batch(variants, np.zeros((6, 6, 2)), [[1.0, 0.0]] * 6)
    rc = trials.world_xy_to_rc(trials.nominal_world_footholds())
    for world, (kind, height, rotation) in zip(b.heights, variants):
        patch = primitive(kind, height, rotation, cell=trials.WORLD_CELL)
        half = patch.shape[0] // 2
        expected = np.zeros(trials.WORLD_SHAPE, np.float32)
        for r, c in rc:
            expected[r - half:r + half + 1, c - half:c + half + 1] = patch
        np.testing.assert_array_equal(world, expected)
    b.heights[0] += 1.0
    assert np.array_equal(b.heights[2], b.heights[5]) and not np.array_equal(b.heights[0], b.heights[2])


# --- physics acceptance (slow) -------------------------------------------------------------

@pytest.mark.slow
def test_creep_is_small_against_the_spread_of_slippage(bench_common):
    """(a) no-motion creep median x 5 <= p90 - p10 of the sliding under motion, (b) convex cells
    (peaks, edges) and slopes facing away from f slip more than concave cells, and those more
    than flat ones, at p90 (classes of foothold.labels on the foot surface;
    benchmarks/trial_acceptance.py reports the full numbers)."""
    variants, batch = bench_common.sweep_sample(140, seed=1)
    config = trials.TrialConfig(backend="c")
    moving = trials.run_trials(batch, config)
    still = trials.run_trials(batch, dataclasses.replace(config, step_length=0.0))
    ok = (moving.status == 0) & (still.status == 0)
    slip_mm = moving.sliding[ok] * 1e3
    creep_mm = still.sliding[ok] * 1e3
    p10, p90 = np.percentile(slip_mm, [10, 90])
    assert p90 - p10 >= 5 * np.median(creep_mm)
    from foothold import labels

    cls = labels.classify(*(moving.features[..., j] for j in range(3)))
    p90_of = {c: np.percentile(moving.slippage[(cls == c) & ok], 90)
              for c in ("flat", "concave", "slope away from f", "convex")}
    assert min(p90_of["convex"], p90_of["slope away from f"]) > p90_of["concave"] > p90_of["flat"]


@pytest.mark.slow
def test_mjx_agrees_with_mujoco_c(bench_common):
    """(c) over the whole 280-trial acceptance sample (every primitive variant once, 0-4 cm):
    rank agreement of per-foot slippage, and no MJX world falls where MuJoCo C's stands (with
    foothold.mjx_collision; stock MJX 3.17 felled 29 of these worlds on steep cells)."""
    from scipy.stats import spearmanr

    _, batch = bench_common.sweep_sample(280)
    c = trials.run_trials(batch, trials.TrialConfig(backend="c"))
    mjx = trials.run_trials(batch, trials.TrialConfig(backend="mjx"))
    fell = trials.STATUS["fell"]
    assert ((mjx.status == fell) & (c.status != fell)).sum() == 0
    ok = (c.status == 0) & (mjx.status == 0)
    assert ok.sum() >= 0.9 * ok.size
    a, b = c.slippage[ok], mjx.slippage[ok]
    assert spearmanr(a, b).statistic >= PARITY_SPEARMAN_MIN
    assert np.median(np.abs(a - b)) <= PARITY_MEDIAN_DIFF_MAX * np.median(a)


@pytest.mark.parametrize("overrides", [{}, dict(mjx_contacts=4, mjx_collider="prisms")])
def test_rollout_uses_the_config_contact_settings(monkeypatch, overrides, bench_common):
    """The physics pass that the benchmarks time (trials.rollout) rolls out with the same MJX
    contact settings as run_trials (the TrialConfig defaults, or the overrides), not sim's
    generic ones."""
    seen = []
    real = sim.simulate

    def spy(*args, **kwargs):
        seen.append((kwargs["config"].mjx_contacts, kwargs["config"].mjx_collider))
        return real(*args, **kwargs)

    monkeypatch.setattr(sim, "simulate", spy)
    config = trials.TrialConfig(backend="c").with_overrides(**overrides)
    batch = trials.validate_batch(bench_common.make_batch(2))
    plan = trials.plan_trials(batch, config)
    model = trials.world_model(config)
    trials.rollout(model, sim.hfield_batch(batch.heights), plan, config, np.zeros((2, model.nv)))
    assert seen and set(seen) == {(config.sim.mjx_contacts, config.sim.mjx_collider)}


def test_trial_config_nests_its_physics():
    """TrialConfig holds one SimConfig (``sim``): the model and every backend read their physics
    from it; ``dt`` is sim's; ``with_overrides`` routes each name to the config that owns it."""
    config = trials.TrialConfig()
    assert config.sim == trials.STANCE_PHYSICS and config.dt == config.sim.dt
    assert (config.sim.joint_limits, config.sim.mjx_contacts, config.sim.mjx_collider) == (False, 2, "surface")
    changed = config.with_overrides(step_length=0.0, dt=0.001, mjx_contacts=4)
    assert changed.step_length == 0.0 and changed.dt == 0.001 and changed.sim.mjx_contacts == 4
    assert changed.sim.mjx_collider == config.sim.mjx_collider and config.sim.mjx_contacts == 2
    with pytest.raises(trials.TrialError, match="no field"):
        config.with_overrides(contacts=4)
    with pytest.raises(ValueError, match="mjx_contacts must be 2 or 4"):
        config.with_overrides(mjx_contacts=3)
    with pytest.raises(trials.TrialError, match="at least one time step"):
        config.with_overrides(hold_s=0.001)
    with pytest.raises(trials.TrialError, match="SimConfig"):
        trials.TrialConfig(sim={"dt": 0.002})  # type: ignore[arg-type]
    model = trials.world_model(config)
    assert model.opt.timestep == config.dt
    assert model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_LIMIT  # stance physics: no joint limits


def test_resting_height_of_a_sphere_on_a_plane():
    """A sphere resting on a plane of slope m has its centre r·sqrt(1 + m²) above the plane."""
    slope = 0.5
    x = trials.WORLD_ORIGIN[0] + np.arange(trials.WORLD_SHAPE[1]) * trials.WORLD_CELL
    heights = np.broadcast_to(slope * x, trials.WORLD_SHAPE)[None].astype(np.float32)
    xy = np.array([[[0.0, 0.0], [0.1, 0.05]]])
    expected = slope * xy[..., 0] + robot.FOOT_RADIUS * np.sqrt(1 + slope**2)
    np.testing.assert_allclose(trials.resting_heights(heights, xy), expected, atol=1e-6)


def test_off_cell_marks_the_feet_resting_above_their_target():
    """The status off_cell belongs exactly to the feet whose centre rests, when their loaded
    phase starts, higher than ``rest_tolerance`` above the height where the sphere touches their
    cell (held up by other ground); feet on flat ground rest on theirs."""
    b = trials.primitive_batch([("hill", 0.0, 0), ("peak", 0.04, 0)], np.zeros((2, 6, 2)), [[1.0, 0.0]] * 2)
    r = trials.run_trials(b, trials.TrialConfig(backend="c", rest_tolerance=1e-5))
    above = r.p_start[..., 2] - r.target[..., 2]
    np.testing.assert_array_equal(r.status == trials.STATUS["off_cell"], above > 1e-5)
    assert np.all(r.status[0] == trials.STATUS["ok"])


def test_prepare_trials_builds_nothing_for_mujoco_c():
    config = trials.TrialConfig(backend="c")
    assert trials.prepare_trials(4, config) is None
    with pytest.raises(ValueError, match="MuJoCo C needs none"):
        sim.prepare_mjx(trials.world_model(config), 4, 950, trials.trial_marks(config), config.sim, backend="c")
    mjx = trials.TrialConfig(backend="mjx")
    with pytest.raises(ValueError, match="fall outside the 950 steps"):  # before anything is built
        sim.prepare_mjx(trials.world_model(mjx), 4, 950, (0, 950), mjx.sim)


def test_waiting_for_the_trace_raises_a_build_that_failed_before_it(monkeypatch):
    """``ProgramBuild.wait_traced`` (what ``collect`` waits on before planning) returns the
    build's error when the build fails before its trace is lowered, instead of waiting for
    ever; and a program already in memory counts as traced."""
    def broken(*args, **kwargs):
        raise sim.BackendError("no program today")

    monkeypatch.setattr(sim, "_mjx_runner", broken)
    config = trials.TrialConfig(backend="mjx")
    build = trials.prepare_trials(4, config)
    with pytest.raises(sim.BackendError, match="no program today"):
        build.wait_traced()
    assert build.built.exception() is build.traced.exception()

    monkeypatch.setattr(sim, "_mjx_runner", lambda *args, **kwargs: "in memory")  # never settles it
    build = trials.prepare_trials(4, config)
    build.wait_traced()
    assert build.built.result() == "in memory"

    import concurrent.futures
    import threading  # a build dropped before it started (an interrupted sweep) does not leave it waiting

    gate = threading.Event()
    sim._mjx_thread().submit(gate.wait)  # holds the MJX thread so the build stays queued
    build = trials.prepare_trials(4, config)
    sim.cancel_pending_mjx()
    gate.set()
    assert build.traced.done()  # else the wait below would never end
    with pytest.raises(concurrent.futures.CancelledError):
        build.wait_traced()
    assert build.built.cancelled()
