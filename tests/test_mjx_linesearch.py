"""MJX's Newton line search as one kernel (foothold.mjx_linesearch)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from mujoco.mjx._src import solver

from foothold import mjx_collision, mjx_linesearch, trials


@pytest.fixture(scope="module")
def stance(pressed_stance):
    return pressed_stance


def _step_in(form, stance):
    model, physics, mx, d, *_ = stance
    with mjx_collision.use(physics.mjx_contacts, physics.mjx_collider):
        with mjx_linesearch.use(model, form):
            step = jax.jit(jax.vmap(mjx.step, in_axes=(None, 0)))
            return step.lower(mx, d).as_text(), step(mx, d)


@pytest.mark.parametrize("form", ["xla", "interpret"])
def test_the_search_keeps_the_step_of_mjx_and_its_inner_loop_goes(form, stance):
    """One vmapped step of 37 worlds traced inside ``use``: MJX's state to float32 round-off
    (the sums' order is the only change), and MJX's scan of conds is gone from the program: the
    Newton loop is the only loop of the XLA form (its steps unrolled); the interpreter adds its
    grid loop and the kernel's loop over the search's steps."""
    *_, plain, plain_text = stance
    assert int(np.sum(np.any(plain._impl.efc_force != 0, axis=1))) >= 30  # the worlds press into the ground
    text, out = _step_in(form, stance)
    loops = text.count("stablehlo.while")
    assert loops == (1 if form == "xla" else 3) and plain_text.count("stablehlo.while") == 2
    for name in ("qpos", "qvel", "qacc"):
        np.testing.assert_allclose(getattr(out, name), getattr(plain, name), rtol=1e-4, atol=1e-3, err_msg=name)
    assert np.all(np.isfinite(out.qacc))


def test_search_is_mjx_linesearch_for_one_world():
    """``search`` on one world's rows from MJX's first Newton context: the step MJX's
    ``_linesearch`` takes, and an improving one."""
    config = trials.TrialConfig(backend="mjx")
    model, physics = trials.world_model(config), config.sim
    mx = mjx.put_model(model)
    qpos = jnp.asarray(model.qpos0, jnp.float32).at[2].add(-0.108)
    with mjx_collision.use(physics.mjx_contacts, physics.mjx_collider):
        d = jax.jit(mjx.forward)(mx, mjx.make_data(mx).replace(qpos=qpos))

        @jax.jit
        def both(m, d):
            ctx = solver.Context.create(m, d.replace(qacc=d.qacc_smooth))
            theirs = solver._linesearch(m, d, ctx)
            with mjx_linesearch.use(model, "xla"):
                ours = solver._linesearch(m, d, ctx)
            return ctx, theirs, ours

        ctx, theirs, ours = both(mx, d)
    assert float(jnp.abs(theirs.qacc - ctx.qacc).max()) > 1.0  # the search moved
    np.testing.assert_allclose(ours.qacc, theirs.qacc, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(ours.Jaref, theirs.Jaref, rtol=1e-5, atol=1e-4)


def test_the_kernel_at_a_bracket_it_cannot_improve_stays_put():
    """Rows all inactive along the line and no Gauss slope: MJX's search keeps the point
    (``improved`` false); padded worlds (zeros) give finite outputs."""
    fn = mjx_linesearch.kernels(5, 3, interpret=True)
    rows = np.ones((3, 5), np.float32)
    quad_gauss = np.array([[1.0, 0.0, 1.0], [0.0, -1.0, 0.5], [0.0, 0.0, 0.0]], np.float32)
    alpha, improved = jax.vmap(fn)(rows, rows, rows, quad_gauss, np.zeros(3, np.float32))
    ref = [mjx_linesearch.search(jnp.asarray(rows[k]), jnp.asarray(rows[k]), jnp.asarray(rows[k]),
                                 jnp.asarray(quad_gauss[k]), jnp.float32(0.0), 3) for k in range(3)]
    np.testing.assert_allclose(alpha, [float(a) for a, _ in ref], rtol=1e-6)
    assert list(np.asarray(improved)) == [bool(i) for _, i in ref]
    assert not improved[0] and improved[1] and np.isclose(alpha[1], 1.0)  # min of -a + a^2/2 + cost of rows
    assert np.all(np.isfinite(alpha))


def test_check_model_refuses_rows_the_search_does_not_treat():
    model = trials.world_model(trials.TrialConfig(backend="mjx"))
    mjx_linesearch.check_model(model)
    elliptic = mujoco.MjModel.from_xml_string("<mujoco><option cone='elliptic'/><worldbody/></mujoco>")
    with pytest.raises(mjx_linesearch.LinesearchModelError, match="elliptic"):
        mjx_linesearch.check_model(elliptic)
    lossy = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><joint type='hinge' frictionloss='0.1'/><geom size='0.1'/></body>"
        "</worldbody></mujoco>")
    with pytest.raises(mjx_linesearch.LinesearchModelError, match="friction loss"):
        mjx_linesearch.check_model(lossy)
    weld = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body name='b'><freejoint/><geom size='0.1'/></body></worldbody>"
        "<equality><weld body1='b'/></equality></mujoco>")
    with pytest.raises(mjx_linesearch.LinesearchModelError, match="1 equality constraints"):
        mjx_linesearch.check_model(weld)


def test_the_option_is_a_bool_in_the_physics_config_and_off_by_default():
    from foothold import sim

    assert not sim.SimConfig().mjx_linesearch and not trials.STANCE_PHYSICS.mjx_linesearch
    assert sim.SimConfig(mjx_linesearch=1).mjx_linesearch is True
    with pytest.raises(ValueError, match="mjx_linesearch must be True or False"):
        sim.SimConfig(mjx_linesearch="yes")
    assert trials.TrialConfig().with_overrides(mjx_linesearch=1).sim.mjx_linesearch is True


def test_the_kernel_lowers_for_a_gpu_as_the_custom_call_sim_keeps():
    """Lowered for CUDA (no GPU needed), the search is one Triton custom call of the target
    sim._kept_program lets jax.export keep, and no loop is left."""
    from jax import export

    from foothold import sim

    program = jax.jit(jax.vmap(mjx_linesearch.kernels(48, 5)))
    args = (jnp.zeros((64, 48)), jnp.zeros((64, 48)), jnp.zeros((64, 48)), jnp.zeros((64, 3)), jnp.zeros(64))
    text = program.trace(*args).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count(f"@{sim.TRITON_CUSTOM_CALL}") == 1 and "stablehlo.while" not in text
    kept = export.export(program, platforms=("cuda",),
                         disabled_checks=[export.DisabledSafetyCheck.custom_call(sim.TRITON_CUSTOM_CALL)])(*args)
    assert export.deserialize(kept.serialize()).platforms == ("cuda",)
