"""MJX's tree sums and hinge quaternions without scatters (foothold.mjx_gathers)."""

import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx
from mujoco.mjx._src import math, scan

from foothold import mjx_collision, mjx_gathers, sim, trials


def _scatters(fn, *args) -> int:
    return sum("scatter" in line for line in jax.jit(fn).lower(*args).as_text().splitlines())


def _scatter_ops(fn, *args) -> tuple[int, int]:
    """(scatters, scatters not marked unique_indices) in fn's lowered StableHLO."""
    ops = [line for line in jax.jit(fn).lower(*args).as_text().splitlines() if "stablehlo.scatter" in line]
    return len(ops), sum("unique_indices = true" not in line for line in ops)


def test_fixed_segment_sum_is_segment_sum_without_a_scatter():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(9, 3, 2)), jnp.float32)
    for ids in (np.array([0, 0, 1, 3, 3, 3, 2, 5, 0]), np.array([4, 4, 4, 4, 4, 4, 4, 4, 4]),
                np.array([0, 1, 2, 3, 4, 5, 6, 7, 8]), np.array([-1, 0, 9, 1, 1, 2, 2, 2, 7])):
        for n in (1, 5, 9):
            want = jax.ops.segment_sum(x, ids, n)  # out-of-range ids are dropped
            got = mjx_gathers.fixed_segment_sum(x, ids, n)
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6, err_msg=f"{ids} {n}")
    assert _scatters(lambda x: mjx_gathers.fixed_segment_sum(x, ids, 9), x) == 0
    assert _scatters(lambda x: jax.ops.segment_sum(x, ids, 9), x) > 0
    traced = jnp.asarray([0, 1, 1, 0, 2, 2, 0, 1, 2])  # not static: MJX's segment_sum as it is
    np.testing.assert_allclose(mjx_gathers.fixed_segment_sum(x, traced, 3), jax.ops.segment_sum(x, traced, 3),
                               rtol=1e-6, atol=1e-6)


def test_hinge_quaternion_is_mjx_s_numbers():
    rng = np.random.default_rng(1)
    for _ in range(20):
        axis = jnp.asarray(rng.normal(size=3), jnp.float32)
        angle = jnp.float32(rng.uniform(-4, 4))
        assert np.array_equal(mjx_gathers.axis_angle_to_quat(axis, angle), math.axis_angle_to_quat(axis, angle))


def test_use_swaps_mjx_s_names_for_the_block_only():
    before = scan.jax, math.axis_angle_to_quat
    with mjx_gathers.use():
        assert math.axis_angle_to_quat is mjx_gathers.axis_angle_to_quat
        assert scan.jax.ops.segment_sum is mjx_gathers.fixed_segment_sum
        assert scan.jax.numpy is jnp  # everything else is jax's own
    assert (scan.jax, math.axis_angle_to_quat) == before
    with pytest.raises(KeyError):
        with mjx_gathers.use():
            raise KeyError("inside")
    assert (scan.jax, math.axis_angle_to_quat) == before
    with mjx_gathers.use(False):
        assert (scan.jax, math.axis_angle_to_quat) == before


def test_stance_step_loses_its_tree_and_quaternion_scatters_and_keeps_its_physics():
    """The stance world's mjx.step traced inside the block has 12 of MJX's 65 scatters, each
    marked unique_indices, and one step from a standing pose gives MJX's state to float32
    round-off."""
    config = trials.TrialConfig(backend="mjx")
    model = trials.world_model(config)
    mx = mjx.put_model(model)
    physics = config.sim
    with mjx_collision.use(physics.mjx_contacts, physics.mjx_collider):  # its contact count too
        d = mjx.make_data(mx).replace(qpos=jnp.asarray(model.qpos0, jnp.float32))
        plain = jax.jit(lambda m, d: mjx.step(m, d))
        n_plain, out_plain = _scatters(plain, mx, d), plain(mx, d)
        with mjx_gathers.use():
            fixed = jax.jit(lambda m, d: mjx.step(m, d))
            n_fixed, out_fixed = _scatters(fixed, mx, d), fixed(mx, d)
        ops_plain, ops_fixed = _scatter_ops(plain, mx, d), _scatter_ops(fixed, mx, d)
    assert (n_plain, n_fixed) == (65, 12)
    assert ops_plain == (65, 59) and ops_fixed == (12, 0)  # all left are marked unique: none to make deterministic
    for name in ("qpos", "qvel", "qacc", "xpos", "qfrc_bias"):
        np.testing.assert_allclose(getattr(out_fixed, name), getattr(out_plain, name), rtol=1e-4, atol=1e-5,
                                   err_msg=name)


def test_the_trials_rollout_leaves_a_deterministic_gpu_build_no_scatter_to_order():
    """The stance trials run with the gathers (trials.STANCE_PHYSICS): the rollout program a
    sweep compiles, lowered for the trials' default physics, has only scatters marked unique."""
    from foothold import devices

    physics = trials.TrialConfig(backend="mjx").sim
    assert physics.mjx_gathers and not sim.SimConfig().mjx_gathers  # other scenes keep MJX's own
    model, n_steps = trials.world_model(trials.TrialConfig(backend="mjx")), 3
    specs = [jax.ShapeDtypeStruct((2, *shape), jnp.float32) for shape in
             ((model.nhfielddata,), (model.nq,), (model.nv,), (n_steps, model.nu))]
    program = sim._rollout_program(model, n_steps, (n_steps - 1,), "jax", physics.mjx_contacts,
                                   physics.mjx_collider, devices.batch_mesh(), sim.MjxSwaps(gathers=physics.mjx_gathers))
    scatters, not_unique = _scatter_ops(program, *specs)
    assert scatters > 0 and not_unique == 0


def test_a_changed_mjx_is_refused_before_anything_is_swapped(monkeypatch):
    mjx_gathers.check_mjx()
    assert mjx_gathers.fingerprint() == mjx_gathers.AUDITED_FINGERPRINT
    monkeypatch.setattr(mjx_gathers, "_CHECKED", [])
    monkeypatch.setattr(mjx_gathers, "AUDITED_FINGERPRINT", dict(mjx_gathers.AUDITED_FINGERPRINT,
                                                                 **{"scan.body_tree": "0" * 16}))
    before = scan.jax, math.axis_angle_to_quat
    with pytest.raises(mjx_collision.MJXChangedError, match=r"changed: scan\.body_tree"):
        with mjx_gathers.use():
            pass
    assert (scan.jax, math.axis_angle_to_quat) == before


def test_sim_config_refuses_a_non_boolean_gathers_flag():
    assert sim.SimConfig(mjx_gathers=1) == sim.SimConfig(mjx_gathers=True)  # --set mjx_gathers=1
    assert sim.SimConfig(mjx_gathers=1).mjx_gathers is True
    for bad in (2, "yes", "1", None, 0.5):
        with pytest.raises(ValueError, match="mjx_gathers must be True or False"):
            sim.SimConfig(mjx_gathers=bad)


def _inside(fn, *args):
    """fn(*args) jitted and traced inside the block: (its value, (scatters, not unique))."""
    with mjx_gathers.use():
        return jax.jit(fn)(*args), _scatter_ops(fn, *args)


def test_static_indices_scatter_as_unique_or_as_a_masked_sum_with_jax_s_numbers():
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(7, 3)), jnp.float32)
    y = jnp.asarray(rng.normal(size=(5, 3)), jnp.float32)
    distinct, repeated = np.array([4, 0, 6, 2, 1]), np.array([3, 0, 3, 6, 3])
    got, ops = _inside(lambda x, y: x.at[distinct].set(y), x, y)
    assert ops == (1, 0) and np.array_equal(got, x.at[distinct].set(y))  # marked unique, same numbers
    got, ops = _inside(lambda x, y: x.at[distinct].add(y), x, y)
    assert ops == (1, 0) and np.array_equal(got, x.at[distinct].add(y))
    got, ops = _inside(lambda x, y: x.at[repeated].add(y), x, y)  # row 3 three times: a masked sum
    assert ops == (0, 0)
    np.testing.assert_allclose(got, x.at[repeated].add(y), rtol=1e-6, atol=1e-6)
    got, ops = _inside(lambda x: x.at[(np.array([0, 1]), np.array([2, 2]))].set(1.0), x)  # a tuple of arrays
    assert ops == (1, 0) and np.array_equal(got, x.at[(np.array([0, 1]), np.array([2, 2]))].set(1.0))
    got, ops = _inside(lambda x, y: x.at[repeated].set(y), x, y)  # a repeated set: jax's own
    assert ops == (1, 1)
    with mjx_gathers.use():  # jax's own again outside the block's thread
        result = []
        worker = threading.Thread(target=lambda: result.append(_scatter_ops(lambda x, y: x.at[distinct].set(y), x, y)))
        worker.start()
        worker.join()
    assert result == [(1, 1)]
    assert _scatter_ops(lambda x, y: x.at[distinct].set(y), x, y) == (1, 1)  # and after the block


def test_traced_indices_scatter_as_unique_or_as_a_masked_sum_with_jax_s_numbers():
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(6, 2)), jnp.float32)
    y = jnp.asarray(rng.normal(size=(8, 2)), jnp.float32)
    ids = jnp.asarray([5, 0, 5, -1, 2, 9, 0, -7])  # repeats, a negative id (row 5) and out-of-range ids (dropped)
    got, ops = _inside(lambda x, y, i: x.at[i].add(y), x, y, ids)
    assert ops == (0, 0)
    np.testing.assert_allclose(got, x.at[ids].add(y), rtol=1e-6, atol=1e-6)
    one = jnp.asarray([4])
    got, ops = _inside(lambda x, y, i: x.at[i].set(y[:1]), x, y, one)  # one position: unique
    assert ops == (1, 0) and np.array_equal(got, x.at[one].set(y[:1]))
    got, ops = _inside(lambda x, y, i: x.at[i].set(y), x, y, ids)  # a traced set of many: jax's own
    assert ops == (1, 1)
