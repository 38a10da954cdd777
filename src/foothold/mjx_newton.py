"""MJX-JAX's Newton direction (mujoco-mjx 3.17, pyramidal cones) as one Pallas kernel on a GPU.

At the start of the Newton solver and after each of its line searches, ``solver._update_gradient``
builds the Hessian ``H = M + Jᵀ diag(D · active) J`` of the constraint problem (a batched
matrix product, cuBLAS on a GPU), symmetrises it, factorises it and solves ``H x = grad`` for
the direction (``Mgrad``). On a GPU that is a product, a few fusions and the factor and the
solve (``mjx_tree``'s kernels with ``mjx_tree=1``), each reading and writing the batch's
``(nv, nv)`` matrices in device memory: about a sixth of a step of the stance world
(physics.md §6, ``benchmarks/gpu_step_profile.py``).

:func:`kernels` does it in one Triton kernel per call, for a dof tree that ``mjx_tree`` treats
(a trunk and chains hung from its end): each program (one warp) takes 32 worlds, sums each
constraint row's ``D J[r, k] J[r, i]`` into the Hessian's entries on the tree's pattern (the
only ones its factor reads: ``mjx_tree``) in a loop over the rows (unrolled, the kernel was
eight times larger; physics.md §6), eliminates them as ``mjx_tree``'s factor kernel
does and solves with the factor as its solve kernel does, all in registers; only the direction
is written. ``M`` and ``J`` do not change in the solver's loop, so XLA lays them out for the
kernel once per step. :func:`direction` is the same computation as XLA ops (the product and
``mjx_tree``'s XLA factor and solve). The sums run in another order than MJX's, so the results
differ from MJX's by round-off.

:func:`use` swaps it in for ``solver._update_gradient`` in the thread inside a ``with`` block
(trace inside the block; a compiled program keeps it). :func:`check_model` refuses a model
whose Hessian it does not build (an elliptic cone, a solver other than Newton, constraints
that couple the tree's branches: ``mjx_tree.check_model``) before anything is traced.
"""

from __future__ import annotations

import contextlib
import functools
import threading

import jax
import jax.numpy as jp
import mujoco
import numpy as np
from mujoco.mjx._src import solver

from foothold import mjx_collision, mjx_tree

# sha256 (16 hex digits, mjx_collision.fingerprint's digest) of the MJX code the kernel replaces
# and of the code that calls it: checked before every use, so a changed MJX is named
AUDITED_FINGERPRINT = {
    "solver._update_gradient": "47fd0bb3d3369dde",
    "solver.Context": "078cf3f75b76cc23",
    "solver.solve": "15e8939f33c59a0e",
}

_AUDITED_MODULES = {"solver": solver}

_MJX_UPDATE_GRADIENT = solver._update_gradient

KERNEL_FORMS = ("auto", "xla", "pallas", "interpret")


class NewtonModelError(ValueError):
    """A model whose Newton Hessian :func:`kernels` does not build."""


def direction(m_dense, efc_j, weights, grad, tree: mjx_tree.Tree):
    """One world's Newton direction ``inv(M + Jᵀ diag(weights) J) grad`` as XLA ops: MJX's
    product and symmetrisation, then ``mjx_tree``'s factor and solve."""
    h = m_dense + (efc_j.T * weights) @ efc_j
    return mjx_tree.solve(mjx_tree.factor((h + h.T) * 0.5, tree), grad, tree)


def _newton_kernel(m_ref, j_ref, w_ref, g_ref, x_ref, *, trunk, runs, nv, nefc, interpret, block):
    from jax.experimental import pallas as pl

    cols = pl.ds(pl.program_id(0) * block, block)
    t = trunk
    # the Hessian's entries on the pattern: M's, then each row's D J[r, k] J[r, i] added
    tr = {(k, i): m_ref[k * nv + i, cols] for k in range(t) for i in range(k + 1)}
    xy = [mjx_tree.load_run_entries(m_ref, cols, nv, t, run, interpret) for run in runs]

    def add_row(r, carry):  # one row's terms; a loop, not unrolled: the kernel stays small to compile
        tr, xy = carry  # fresh per trace: updated in place
        w = w_ref[r, cols]
        jt = [j_ref[r * nv + k, cols] for k in range(t)]
        wjt = [w * v for v in jt]
        for k, i in tr:
            tr[k, i] = tr[k, i] + wjt[k] * jt[i]
        for run, (x, y) in zip(runs, xy):  # a run's chains side by side, as mjx_tree's kernels take them
            jc = [mjx_tree.load_run(j_ref.at[pl.ds(r * nv + d, run.size, run.step), cols], run, interpret=interpret)
                  for d in run.dofs]
            wjc = [w[None, :] * v for v in jc]
            for q, i in x:
                x[q, i] = x[q, i] + wjc[q] * jt[i][None, :]
            for q, q2 in y:
                y[q, q2] = y[q, q2] + wjc[q] * jc[q2]
        return tr, xy

    tr, xy = jax.lax.fori_loop(0, nefc, add_row, (tr, xy))
    chains = []
    for run, (x, y) in zip(runs, xy):  # mjx_tree's factor kernel, in registers
        for (i, j), term in mjx_tree._eliminate_run(x, y, len(run.dofs), t).items():
            tr[i, j] = tr[i, j] - jp.sum(term, axis=0)
        chains.append((run, x, y, [1.0 / y[r, r] for r in range(len(run.dofs))]))
    mjx_tree._eliminate_trunk(tr, t)
    lt = {(k, i): v for (k, i), v in tr.items() if i < k}
    inv_dt = [1.0 / tr[k, k] for k in range(t)]

    mjx_tree.solve_column_refs(g_ref, x_ref, 0, 1, cols, lt, inv_dt, chains, t, interpret)


@functools.lru_cache(maxsize=None)
def kernels(parent: tuple[int, ...], nefc: int, interpret: bool = False):
    """The Newton direction of the tree of ``dof_parentid`` ``parent`` with ``nefc`` constraint
    rows as one Pallas kernel: a function of one world's ``(M, efc_J, weights, grad)`` (dense
    ``M``; ``weights`` ``D · active``) returning ``inv(M + Jᵀ diag(weights) J) grad``, which
    ``vmap`` batches into one launch; ``interpret`` runs it in Pallas' interpreter."""
    tree = mjx_tree.tree_of(parent)
    nv = tree.nv
    shape = dict(trunk=tree.trunk, runs=mjx_tree._runs(tree), nv=nv, nefc=int(nefc), interpret=interpret)
    eye = np.eye(nv, dtype=np.float32).reshape(-1)  # padding worlds: M = I, no rows, grad 0

    def batch(m_dense, efc_j, weights, grad):
        n = m_dense.shape[0]
        # the worlds' entries as rows, so that a row of 32 worlds is one coalesced load
        inputs = [m_dense.reshape(n, nv * nv).T, efc_j.reshape(n, nefc * nv).T, weights.T, grad.T]
        pads = [eye, np.zeros(nefc * nv, np.float32), np.zeros(nefc, np.float32), np.zeros(nv, np.float32)]
        x = mjx_tree._launch(functools.partial(_newton_kernel, **shape), inputs, pads, nv, interpret)
        return x.T

    return mjx_tree.per_world(batch)


def check_model(model: mujoco.MjModel) -> None:
    """Raises :class:`NewtonModelError` unless ``model``'s Newton Hessian is the one
    :func:`kernels` builds: Newton's solver, pyramidal cones, and constraints on one branch of
    its dof tree each (``mjx_tree.check_model``)."""
    problems = []
    if model.opt.solver != mujoco.mjtSolver.mjSOL_NEWTON:
        problems.append(f"the {mujoco.mjtSolver(model.opt.solver).name} solver")
    if model.opt.cone != mujoco.mjtCone.mjCONE_PYRAMIDAL:
        problems.append("an elliptic friction cone")
    if problems:
        raise NewtonModelError("mjx_newton needs Newton's solver and pyramidal cones; the model has "
                               + " and ".join(problems) + " (use MJX's own Newton step)")
    try:
        mjx_tree.check_model(model)
    except mjx_tree.TreeModelError as err:
        raise NewtonModelError(f"mjx_newton builds the Hessian on the dof tree's pattern: {err}") from err


def fingerprint() -> dict[str, str]:
    """The digests of AUDITED_FINGERPRINT's functions as found in the installed mujoco-mjx."""
    return mjx_collision.fingerprint(AUDITED_FINGERPRINT, _AUDITED_MODULES)


_CHECKED: list[bool] = []  # one successful check per process


def check_mjx() -> None:
    """Raises ``mjx_collision.MJXChangedError`` naming each MJX function around the Newton
    direction whose source is not the audited one."""
    mjx_collision.audit(
        _CHECKED, AUDITED_FINGERPRINT, _AUDITED_MODULES, "foothold.mjx_newton replaces the Newton direction",
        "Check that _update_gradient still solves (M + J' diag(D active) J) Mgrad = grad for pyramidal cones "
        "and that the solver still calls it by name")


_LOCK = threading.RLock()  # one patching block at a time: the patched name is a module global
_ACTIVE: list[tuple[int, str, mjx_tree.Tree]] = []  # (thread, form, tree) of the block in force


def _in_force() -> tuple[str, mjx_tree.Tree] | None:
    """The form and tree of the block in force in this thread, or None."""
    return mjx_collision.in_force(_ACTIVE)


def _update_gradient(m, d, ctx):
    """``solver._update_gradient`` as MJX's solver sees it inside :func:`use`: the gradient as
    MJX computes it and the direction from :func:`kernels` (or :func:`direction`) in the
    block's thread; MJX's own elsewhere, and for data without constraint rows."""
    found = _in_force()
    if (found is None or d._impl.nefc == 0 or m.opt.solver != solver.SolverType.NEWTON
            or m.opt.cone != solver.ConeType.PYRAMIDAL):
        return _MJX_UPDATE_GRADIENT(m, d, ctx)
    form, tree = found
    grad = ctx.Ma - d.qfrc_smooth - ctx.qfrc_constraint  # as MJX's
    m_dense = solver.support.full_m(m, d)
    weights = d._impl.efc_D * ctx.active
    if form == "xla":
        mgrad = direction(m_dense, d._impl.efc_J, weights, grad, tree)
    else:
        fn = kernels(tree.parent, int(d._impl.nefc), interpret=form == "interpret")
        mgrad = fn(m_dense, d._impl.efc_J, weights.astype(grad.dtype), grad)
    return ctx.replace(grad=grad, Mgrad=mgrad)


@contextlib.contextmanager
def use(model: mujoco.MjModel | None, form: str = "auto"):
    """Inside the block (for a ``model``; None: MJX's own), MJX's Newton solver traces its
    direction as :func:`kernels` (or :func:`direction`); the name is restored when the block
    ends, also on an error. ``form``: ``"xla"`` :func:`direction`, ``"pallas"`` the kernel
    compiled by Triton, ``"interpret"`` the kernel in Pallas' interpreter, ``"auto"`` the kernel
    when JAX's default backend is a GPU and MJX's own direction otherwise."""
    form = mjx_collision.kernel_form(form, KERNEL_FORMS)
    if model is None:
        yield
        return
    check_mjx()
    check_model(model)
    if form is None:
        yield
        return
    entry = (form, mjx_tree.tree_of(model.dof_parentid))
    with mjx_collision.swapped(solver, "_update_gradient", _update_gradient, _LOCK, _ACTIVE, entry):
        yield
