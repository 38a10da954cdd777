"""MJX's dense factorisations as MuJoCo's tree-sparse LDLᵀ (foothold.mjx_tree)."""

import threading

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from mujoco.mjx._src import smooth, solver

from foothold import mjx_collision, mjx_tree, trials


def _stance_model():
    return trials.world_model(trials.TrialConfig(backend="mjx"))


def _tree_spd(parent, rng, terms=80):
    """A random symmetric positive definite matrix with the tree's pattern."""
    anc = mjx_tree.ancestors(parent)
    nv = len(parent)
    a = np.eye(nv) * 0.1
    for _ in range(terms):
        k = rng.integers(nv)
        v = np.zeros(nv)
        v[[k] + anc[k]] = rng.normal(size=len(anc[k]) + 1)
        a += np.outer(v, v)
    return a


def _mj_factor(a, parent):
    """mj_factorM in float64, entry by entry: D on the diagonal, L at the ancestors."""
    anc = mjx_tree.ancestors(parent)
    m = a.copy()
    for k in reversed(range(len(parent))):
        for i in anc[k]:
            tmp = m[k, i] / m[k, k]
            for j in [i] + anc[i]:
                m[i, j] -= tmp * m[k, j]
            m[k, i] = tmp
    out = np.zeros_like(m)
    for k in range(len(parent)):
        out[k, [k] + anc[k]] = m[k, [k] + anc[k]]
    return out


@pytest.mark.parametrize("parent", [
    None,  # the hexapod: a free joint's chain of 6 and six legs of 3 from its last dof
    [-1, 0, 1, 2, 2, 4, 2, 6, 7],  # a trunk of 3 and chains of 1, 2 and 3 dofs
    [-1, 0, 1, 2],  # one chain: all trunk
])
def test_factor_is_mj_factorM_and_solve_solves(parent):
    parent = list(_stance_model().dof_parentid) if parent is None else parent
    rng = np.random.default_rng(len(parent))
    tree = mjx_tree.tree_of(parent)
    a = _tree_spd(parent, rng)
    f = np.asarray(jax.jit(lambda a: mjx_tree.factor(a, tree))(jnp.asarray(a, jnp.float32)))
    ref = _mj_factor(a, parent)
    np.testing.assert_allclose(f, ref, rtol=2e-4, atol=2e-5 * np.abs(ref).max())
    assert np.all(f[ref == 0] == 0)  # nothing outside the pattern
    for b in (rng.normal(size=len(parent)), rng.normal(size=(len(parent), 3))):
        x = np.asarray(mjx_tree.solve(jnp.asarray(f), jnp.asarray(b, jnp.float32), tree))
        want = np.linalg.solve(a, b)
        np.testing.assert_allclose(x, want, rtol=1e-3, atol=1e-4 * np.abs(want).max())


def test_tree_of_the_hexapod_and_the_trees_it_refuses():
    tree = mjx_tree.tree_of(_stance_model().dof_parentid)
    assert tree.trunk == 6 and [g.tolist() for g in tree.groups] == [[[6 + 3 * leg + j for j in range(3)]
                                                                      for leg in range(6)]]
    with pytest.raises(mjx_tree.TreeModelError, match="2 trees"):
        mjx_tree.tree_of([-1, 0, -1, 2])
    with pytest.raises(mjx_tree.TreeModelError, match="dof 2 has 2 children on a branch"):
        mjx_tree.tree_of([-1, 0, 0, 1, 2, 2])
    with pytest.raises(mjx_tree.TreeModelError, match="must come before"):
        mjx_tree.tree_of([-1, 2, 0])


_TWO_ARMS = """
<mujoco><worldbody><geom type="plane" size="1 1 .1"/>
  <body><freejoint/><geom size=".05" contype="0" conaffinity="0"/>
    <body name="a" pos=".1 0 0"><joint axis="0 1 0"/><geom size=".02" contype="{ct}" conaffinity="1"/></body>
    <body pos="-.1 0 0"><joint axis="0 1 0"/><geom size=".02" contype="{ct}" conaffinity="1"/></body>
  </body></worldbody>{extra}</mujoco>"""


def test_check_model_refuses_constraints_that_couple_branches():
    mjx_tree.check_model(_stance_model())  # feet against the world only
    mjx_tree.check_model(mujoco.MjModel.from_xml_string(_TWO_ARMS.format(ct=0, extra="")))  # arms on the floor
    with pytest.raises(mjx_tree.TreeModelError, match="may collide, and their bodies lie on different branches"):
        mjx_tree.check_model(mujoco.MjModel.from_xml_string(_TWO_ARMS.format(ct=1, extra="")))  # and each other
    weld = _TWO_ARMS.format(ct=0, extra='<equality><weld body1="a"/></equality>')
    with pytest.raises(mjx_tree.TreeModelError, match="1 equality constraints"):
        mjx_tree.check_model(mujoco.MjModel.from_xml_string(weld))


def test_use_swaps_the_factorisations_in_its_thread_only_and_restores_them():
    model = _stance_model()
    before = smooth.jax, solver.jax
    a = jnp.asarray(_tree_spd(list(model.dof_parentid), np.random.default_rng(1)), jnp.float32)
    seen = {}
    with mjx_tree.use(model):
        assert smooth.jax.scipy.linalg.cho_factor is mjx_tree.cho_factor
        ours, _ = solver.jax.scipy.linalg.cho_factor(a)
        other = threading.Thread(target=lambda: seen.update(f=solver.jax.scipy.linalg.cho_factor(a)[0]))
        other.start()
        other.join()
        assert solver.jax.scipy.linalg.cho_factor(jnp.eye(3))[0].shape == (3, 3)  # another size: jax's own
    assert (smooth.jax, solver.jax) == before
    np.testing.assert_allclose(ours, mjx_tree.factor(a, mjx_tree.tree_of(model.dof_parentid)))
    np.testing.assert_allclose(seen["f"], jax.scipy.linalg.cho_factor(a)[0], rtol=1e-6)  # jax's own there
    with mjx_tree.use(None):
        assert smooth.jax is jax


def test_stance_step_keeps_its_physics_and_its_cholesky_calls_go():
    """One step of the stance world from a standing pose, traced inside the block: MJX's
    state to float32 round-off, and no Cholesky or triangular solve left in the program."""
    config = trials.TrialConfig(backend="mjx")
    model, physics = trials.world_model(config), config.sim
    mx = mjx.put_model(model)
    with mjx_collision.use(physics.mjx_contacts, physics.mjx_collider):
        d = mjx.make_data(mx).replace(qpos=jnp.asarray(model.qpos0, jnp.float32))
        plain = jax.jit(lambda m, d: mjx.step(m, d))
        text_plain, out_plain = plain.lower(mx, d).as_text(), plain(mx, d)
        with mjx_tree.use(model):
            tree = jax.jit(lambda m, d: mjx.step(m, d))
            text_tree, out_tree = tree.lower(mx, d).as_text(), tree(mx, d)
    assert "cholesky" in text_plain and "cholesky" not in text_tree and "triangular_solve" not in text_tree
    for name in ("qpos", "qvel", "qacc"):
        np.testing.assert_allclose(getattr(out_tree, name), getattr(out_plain, name), rtol=1e-3, atol=1e-4,
                                   err_msg=name)


def test_a_changed_mjx_is_refused_before_anything_is_swapped(monkeypatch):
    mjx_tree.check_mjx()
    assert mjx_tree.fingerprint() == mjx_tree.AUDITED_FINGERPRINT
    monkeypatch.setattr(mjx_tree, "_CHECKED", [])
    monkeypatch.setattr(mjx_tree, "AUDITED_FINGERPRINT", dict(mjx_tree.AUDITED_FINGERPRINT,
                                                              **{"solver._update_gradient": "0" * 16}))
    before = solver.jax
    with pytest.raises(mjx_collision.MJXChangedError, match=r"changed: solver\._update_gradient"):
        with mjx_tree.use(_stance_model()):
            pass
    assert solver.jax is before


def test_the_option_is_a_bool_in_the_physics_config_and_off_by_default():
    from foothold import sim

    assert not sim.SimConfig().mjx_tree and not trials.STANCE_PHYSICS.mjx_tree
    assert sim.SimConfig(mjx_tree=1).mjx_tree is True
    with pytest.raises(ValueError, match="mjx_tree must be True or False"):
        sim.SimConfig(mjx_tree=2)
    assert trials.TrialConfig().with_overrides(mjx_tree=1).sim.mjx_tree is True


def test_the_hexapods_legs_are_one_run_of_chains_side_by_side_padded_to_eight():
    tree = mjx_tree.tree_of(_stance_model().dof_parentid)
    # two masked chains in front, on the trunk's dofs 0..5
    assert mjx_tree._runs(tree) == (mjx_tree._Run((0, 1, 2), 8, 3, lead=2),)
    # without dofs enough before the chains, the binary digits of their count
    assert mjx_tree._runs(mjx_tree.tree_of([-1, 0, 0, 0])) == (mjx_tree._Run((0,), 4, 1, lead=1),)
    short = mjx_tree.tree_of([-1, 0, 1, 0, 3, 0, 5])  # a trunk of one, three chains of two
    assert mjx_tree._runs(short) == (mjx_tree._Run((1, 2), 2, 2), mjx_tree._Run((5, 6), 1, 2))
    uneven = mjx_tree.tree_of([-1, 0, 1, 2, 2, 4, 2, 6, 7])  # chains of 1, 2 and 3: one by one
    assert [(r.dofs, r.size) for r in mjx_tree._runs(uneven)] == [((3,), 1), ((4, 5), 1), ((6, 7, 8), 1)]


@pytest.mark.parametrize("parent", [
    None,  # the hexapod: one run of its six legs and two masked chains
    [-1, 0, 1, 1, 3, 1, 5, 1, 7],  # a trunk of 2, one chain of 1 and three of 2 (a run of four, one masked)
    [-1, 0, 1, 0, 3, 0, 5],  # a trunk of 1 and three chains of 2 without room in front (a run of two, then one)
    [-1, 0, 1, 2],  # all trunk
])
def test_the_kernels_are_mj_factorM_and_mj_solveLD_over_a_batch(parent):
    """The Pallas kernels (in Pallas' interpreter) under vmap, over a batch that leaves a partial
    last program: mj_factorM's factor, zeros outside the pattern, and solves of vectors and of
    matrices; unbatched calls give the same."""
    parent = tuple(_stance_model().dof_parentid) if parent is None else tuple(parent)
    rng = np.random.default_rng(len(parent))
    a = np.stack([_tree_spd(list(parent), rng) for _ in range(37)])
    kernels = mjx_tree.kernels(parent, interpret=True)
    f = np.asarray(jax.jit(jax.vmap(kernels.factor))(jnp.asarray(a, jnp.float32)))
    ref = np.stack([_mj_factor(m, list(parent)) for m in a])
    np.testing.assert_allclose(f, ref, rtol=2e-4, atol=2e-5 * np.abs(ref).max())
    assert np.all(f[ref == 0] == 0)
    for b in (rng.normal(size=(37, len(parent))), rng.normal(size=(37, len(parent), 3))):
        x = np.asarray(jax.jit(jax.vmap(kernels.solve))(jnp.asarray(f), jnp.asarray(b, jnp.float32)))
        want = np.linalg.solve(a, b[..., None] if b.ndim == 2 else b)
        np.testing.assert_allclose(x, want[..., 0] if b.ndim == 2 else want, rtol=1e-3,
                                   atol=1e-4 * np.abs(want).max())
    one = np.asarray(kernels.solve(kernels.factor(jnp.asarray(a[0], jnp.float32)), jnp.asarray(b[0], jnp.float32)))
    np.testing.assert_allclose(one, x[0], rtol=1e-5, atol=1e-6 * np.abs(x[0]).max())


def test_a_vmapped_stance_step_with_the_kernels_keeps_its_physics():
    """Two worlds' step traced inside ``use(model, "interpret")``: the kernels inside MJX's
    batched Newton loop, no Cholesky left, and MJX's state to float32 round-off."""
    config = trials.TrialConfig(backend="mjx")
    model, physics = trials.world_model(config), config.sim
    mx = mjx.put_model(model)
    qpos = jnp.asarray(np.stack([model.qpos0, model.qpos0]), jnp.float32).at[1, 2].add(-0.01)
    with mjx_collision.use(physics.mjx_contacts, physics.mjx_collider):
        d = jax.vmap(lambda q: mjx.make_data(mx).replace(qpos=q))(qpos)
        step = jax.jit(jax.vmap(mjx.step, in_axes=(None, 0)))
        plain = step(mx, d)
        with mjx_tree.use(model, "interpret"):
            kernel = jax.jit(jax.vmap(mjx.step, in_axes=(None, 0)))
            text, out = kernel.lower(mx, d).as_text(), kernel(mx, d)
    assert "cholesky" not in text and "triangular_solve" not in text
    for name in ("qpos", "qvel", "qacc"):
        np.testing.assert_allclose(getattr(out, name), getattr(plain, name), rtol=1e-3, atol=1e-4, err_msg=name)
    with pytest.raises(ValueError, match="form must be one of"):
        with mjx_tree.use(model, "cuda"):
            pass


def test_the_kernels_lower_for_a_gpu_as_the_custom_call_sim_keeps():
    """Lowered for CUDA (no GPU needed), the kernels are Triton custom calls of the target
    sim._kept_program lets jax.export keep, and only that lets it export them."""
    from jax import export

    from foothold import sim

    kernels = mjx_tree.kernels(tuple(_stance_model().dof_parentid))
    program = jax.jit(jax.vmap(lambda a, b: kernels.solve(kernels.factor(a), b)))
    args = (jnp.zeros((64, 24, 24)), jnp.zeros((64, 24)))
    text = program.trace(*args).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count(f"@{sim.TRITON_CUSTOM_CALL}") == 2 and "cholesky" not in text
    with pytest.raises(ValueError, match="custom calls whose targets have no compatibility guarantees"):
        export.export(program, platforms=("cuda",))(*args)
    kept = export.export(program, platforms=("cuda",),
                         disabled_checks=[export.DisabledSafetyCheck.custom_call(sim.TRITON_CUSTOM_CALL)])(*args)
    assert export.deserialize(kept.serialize()).platforms == ("cuda",)
