"""MJX's Newton direction as one kernel (foothold.mjx_newton)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from foothold import mjx_collision, mjx_newton, mjx_tree, sim, trials


def _problem(tree: mjx_tree.Tree, n: int, nefc: int, seed: int = 0):
    """``n`` worlds' Newton problems: M = Lᵀ diag L with L on the tree's pattern (MuJoCo's
    factor order: M is on the pattern, positive definite), rows on the trunk and one chain
    each, a quarter of them inactive."""
    rng = np.random.default_rng(seed)
    anc = mjx_tree.ancestors(tree.parent)
    low = np.tile(np.eye(tree.nv), (n, 1, 1))
    for k in range(tree.nv):
        low[:, k, anc[k]] = rng.normal(0, 0.5, (n, len(anc[k])))
    m = np.einsum("bik,bi,bij->bkj", low, rng.uniform(0.5, 2.0, (n, tree.nv)), low)
    chains = [c for group in tree.groups for c in group]
    j = np.zeros((n, nefc, tree.nv))
    for r in range(nefc):
        dofs = list(range(tree.trunk)) + list(chains[r * len(chains) // nefc])
        j[:, r, dofs] = rng.normal(size=(n, len(dofs)))
    w = rng.uniform(0, 2, (n, nefc)) * (rng.uniform(size=(n, nefc)) > 0.25)
    g = rng.normal(size=(n, tree.nv))
    return m, j, w, g


@pytest.fixture(scope="module")
def stance_tree():
    model = trials.world_model(trials.TrialConfig(backend="mjx"))
    return model, mjx_tree.tree_of(model.dof_parentid)


def test_the_kernel_solves_the_newton_system(stance_tree):
    """37 worlds (a partial last program) of the stance tree's 24 dofs and 48 rows, in Pallas'
    interpreter: the direction solves (M + Jᵀ diag(w) J) x = grad to float32 round-off, as the
    XLA form does; padding worlds stay finite and a world with no active row solves M x = grad."""
    _, tree = stance_tree
    m, j, w, g = _problem(tree, 37, 48)
    w[0] = 0.0
    ref = np.linalg.solve(m + np.einsum("brk,br,bri->bki", j, w, j), g[..., None])[..., 0]
    f32 = [jnp.asarray(x, jnp.float32) for x in (m, j, w, g)]
    out = np.asarray(jax.vmap(mjx_newton.kernels(tree.parent, 48, interpret=True))(*f32))
    xla = np.asarray(jax.vmap(lambda *x: mjx_newton.direction(*x, tree))(*f32))
    scale = np.abs(ref).max(axis=1, keepdims=True)
    assert np.all(np.abs(out - ref) / scale < 2e-5) and np.all(np.abs(xla - ref) / scale < 2e-5)
    np.testing.assert_allclose(out[0], np.linalg.solve(m[0], g[0]), rtol=1e-4, atol=1e-5 * scale[0, 0])
    assert np.all(np.isfinite(out))


@pytest.fixture(scope="module")
def stance(pressed_stance):
    """The pressed stance worlds' step as MJX traces it, with mjx_tree's XLA factorisations
    (their round-off alone, for scale) and with the direction swapped (the XLA form)."""
    model, physics, mx, d, plain, _ = pressed_stance
    with mjx_collision.use(physics.mjx_contacts, physics.mjx_collider):
        with mjx_tree.use(model, "xla"):
            tree = jax.jit(jax.vmap(mjx.step, in_axes=(None, 0)))(mx, d)
        with mjx_newton.use(model, "xla"):
            ours = jax.jit(jax.vmap(mjx.step, in_axes=(None, 0)))(mx, d)
    return plain, tree, ours


def test_a_step_with_the_direction_swapped_keeps_mjx_state(stance):
    """One vmapped step of 37 worlds traced inside ``use``: MJX's state to float32 round-off.
    The sums' order is the only change; in the stiffest worlds the solver amplifies it, about as
    much as it does ``mjx_tree``'s factorisations' (4.3e-3 and 1.6e-3 of qvel in two worlds
    here, against 2.0e-3 and 1.2e-3; 2.1e-4 in three more, 7.3e-5 in the rest)."""
    plain, tree, ours = stance
    assert int(np.sum(np.any(plain._impl.efc_force != 0, axis=1))) >= 30  # the worlds press into the ground
    for name, atol in (("qpos", 1e-5), ("qvel", 5e-3), ("qacc", 5e-3 / 0.002)):  # qvel's over one 2 ms step
        np.testing.assert_allclose(getattr(ours, name), getattr(plain, name), rtol=1e-4, atol=atol, err_msg=name)
    ours_off = np.abs(np.asarray(ours.qvel) - np.asarray(plain.qvel)).max(axis=1)
    tree_off = np.abs(np.asarray(tree.qvel) - np.asarray(plain.qvel)).max(axis=1)
    assert ours_off.max() <= 4 * tree_off.max() and np.median(ours_off) <= 4 * np.median(tree_off) + 1e-6
    assert np.sum(ours_off > 1e-4) <= 6  # the rest agree to 1e-4
    assert np.all(np.isfinite(ours.qacc))


def test_check_model_refuses_a_hessian_the_kernel_does_not_build():
    model = trials.world_model(trials.TrialConfig(backend="mjx"))
    mjx_newton.check_model(model)
    body = "<worldbody><body><freejoint/><geom size='0.1'/></body></worldbody>"
    for option, match in (("cone='elliptic'", "elliptic"), ("solver='CG'", "CG solver")):
        bad = mujoco.MjModel.from_xml_string(f"<mujoco><option {option}/>{body}</mujoco>")
        with pytest.raises(mjx_newton.NewtonModelError, match=match):
            mjx_newton.check_model(bad)
    two = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><freejoint/><geom size='0.1'/>"
        "<body pos='0.3 0 0'><joint type='hinge'/><geom size='0.1'/></body>"
        "<body pos='-0.3 0 0'><joint type='hinge'/><geom size='0.1'/></body></body></worldbody></mujoco>")
    with pytest.raises(mjx_newton.NewtonModelError, match="different branches"):
        mjx_newton.check_model(two)


def test_the_option_is_a_bool_off_by_default_and_one_of_the_swaps():
    assert sim.SimConfig().mjx_newton is False
    assert sim.SimConfig(mjx_newton=1).mjx_newton is True
    with pytest.raises(ValueError, match="mjx_newton must be True or False"):
        sim.SimConfig(mjx_newton="yes")
    config = trials.TrialConfig().with_overrides(mjx_newton=1).sim
    assert sim.MjxSwaps.of(config, "jax").newton and not sim.MjxSwaps.of(config, "warp").newton


def test_the_kernel_lowers_for_a_gpu_as_the_custom_call_sim_keeps(stance_tree):
    """Lowered for CUDA (no GPU needed), the direction is one Triton custom call of the target
    sim._kept_program lets jax.export keep, and no loop is left."""
    from jax import export

    _, tree = stance_tree
    program = jax.jit(jax.vmap(mjx_newton.kernels(tree.parent, 48)))
    args = (jnp.zeros((64, 24, 24)), jnp.zeros((64, 48, 24)), jnp.zeros((64, 48)), jnp.zeros((64, 24)))
    text = program.trace(*args).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count(f"@{sim.TRITON_CUSTOM_CALL}") == 1 and "stablehlo.while" not in text
    # the rows are a loop in the kernel, not unrolled: its size (and Triton's compile) does not
    # grow with them (unrolled, 48 rows made a module of 808 kB)
    more = jax.jit(jax.vmap(mjx_newton.kernels(tree.parent, 96)))
    more_args = (args[0], jnp.zeros((64, 96, 24)), jnp.zeros((64, 96)), args[3])
    assert len(more.trace(*more_args).lower(lowering_platforms=("cuda",)).as_text()) < 1.05 * len(text)
    assert len(text) < 300_000
    kept = export.export(program, platforms=("cuda",),
                         disabled_checks=[export.DisabledSafetyCheck.custom_call(sim.TRITON_CUSTOM_CALL)])(*args)
    assert export.deserialize(kept.serialize()).platforms == ("cuda",)


def test_each_kernel_of_a_step_is_one_triton_program_for_xla_to_compile(pressed_stance):
    """A step with the three kernel swaps, lowered for CUDA: MJX factorises and solves at two
    sites and calls the Newton direction before its solver loop and in it, yet each kernel is
    one jitted Pallas call (mjx_tree._program: traced and lowered once, called from each site)
    and its custom calls carry one config (its IR, locations included: mjx_tree.one_source),
    so that XLA, whose Triton kernel cache is keyed by that config, compiles each once."""
    from foothold import mjx_linesearch

    model, physics, mx, d, _, _ = pressed_stance
    with (mjx_collision.use(physics.mjx_contacts, physics.mjx_collider), mjx_tree.use(model, "pallas"),
          mjx_linesearch.use(model, "pallas"), mjx_newton.use(model, "pallas")):
        lowered = jax.jit(jax.vmap(mjx.step, in_axes=(None, 0))).trace(mx, d).lower(lowering_platforms=("cuda",))
    calls = mjx_tree.triton_calls(lowered)
    names = [name for name, _ in calls]
    assert sorted(set(names)) == ["_factor_kernel", "_kernel", "_newton_kernel", "_solve_kernel"]
    assert len(set(calls)) == 4  # one config per kernel
    text = lowered.as_text()
    assert text.count("call @_factor_kernel(") == 2 and names.count("_factor_kernel") == 1  # two sites, one program
