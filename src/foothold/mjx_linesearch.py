"""MJX-JAX's Newton line search (mujoco-mjx 3.17, pyramidal cones) as one Pallas kernel on a GPU.

Each of the Newton solver's iterations (``solver.solve``'s loop) searches along its direction
with ``solver._linesearch``: MJX evaluates the constraint cost's quadratic pieces at three
points per step of the search (``_LSPoint.create``), keeps a bracket, and runs
``ls_iterations`` steps as a ``lax.scan`` of ``lax.cond``s, which ``vmap`` turns into selects.
On a GPU that is a loop of small kernels, about half of a step's launches and an eighth of the
device's time (physics.md §6, ``benchmarks/gpu_step_profile.py``).

:func:`search` is that search for rows that are all non-negative (contacts' pyramid facets,
joint limits) written once over arrays whose first axis is the constraint rows: traced per
world it is the XLA form, and inside :func:`kernels`' Triton kernel it runs on a block of
``(rows, 32 worlds)`` per warp, the whole search (the first point, the bracket, every step)
in registers. The inputs MJX's search starts from (``J v``, ``M v``, the
Gauss quadratic, the tolerance) are computed as MJX computes them, and the step it returns is
applied as MJX applies it; only the search's own sums run in another order, so the results
differ from MJX's by round-off.

:func:`use` swaps it in for ``solver._linesearch`` in the thread inside a ``with`` block
(trace inside the block; a compiled program keeps it). :func:`check_model` refuses a model
whose rows MJX's search treats otherwise (elliptic cones, equality constraints, dof or tendon
friction loss) before anything is traced.
"""

from __future__ import annotations

import contextlib
import functools
import threading
from typing import NamedTuple

import jax
import jax.numpy as jp
import mujoco
import numpy as np
from mujoco.mjx._src import solver

from foothold import mjx_collision

# sha256 (16 hex digits, mjx_collision.fingerprint's digest) of the MJX code the search mirrors
# and of the loop that calls it: checked before every use, so a changed MJX is named
AUDITED_FINGERPRINT = {
    "solver._linesearch": "3552ac011bdd2685",
    "solver._LSPoint": "c64cc0734ff81ffc",
    "solver._while_loop_scan": "3a0c142a175150c7",
    "solver.solve": "15e8939f33c59a0e",
}

_AUDITED_MODULES = {"solver": solver}

_MJX_LINESEARCH = solver._linesearch

KERNEL_FORMS = ("auto", "xla", "pallas", "interpret")


class LinesearchModelError(ValueError):
    """A model whose constraint rows MJX's line search does not treat as non-negative rows."""


class _Point(NamedTuple):
    """A point of the search: step ``alpha``, the cost there and its first two derivatives."""

    alpha: object
    cost: object
    deriv_0: object
    deriv_1: object


def _where(c, a: _Point, b: _Point) -> _Point:
    return _Point(*(jp.where(c, x, y) for x, y in zip(a, b)))


def search(jaref, jv, efc_d, quad_gauss, gtol, ls_iterations: int, loop: bool = False):
    """MJX's zoom line search (``solver._linesearch`` from its ``p0`` to its step, pyramidal
    cones, no equality or friction-loss rows) over rows along axis 0 of ``jaref``, ``jv`` and
    ``efc_d`` (``Jaref``, ``J search``, ``efc_D``); ``quad_gauss``: the three coefficients of the
    Gauss term's quadratic, ``gtol``: MJX's gradient tolerance. Returns ``(alpha, improved)``:
    the step and whether it lowers the cost, shaped like ``gtol`` (a world's scalar, or a
    vector of worlds along the last axis). ``loop``: the search's steps as a loop (the kernel's
    form: LLVM and ptxas compile a fifth of the code, physics.md §6), else unrolled (the XLA
    form: no loop inside the Newton loop)."""
    dtype = jaref.dtype
    quad = ((0.5 * jaref * jaref) * efc_d, (jv * jaref) * efc_d, (0.5 * jv * jv) * efc_d)
    minval = jp.asarray(mujoco.mjMINVAL, dtype)

    def point(alpha) -> _Point:  # _LSPoint.create
        active = (jaref + alpha * jv < 0).astype(dtype)
        q0, q1, q2 = (g + jp.sum(q * active, axis=0) for g, q in zip(quad_gauss, quad))
        cost = alpha * alpha * q2 + alpha * q1 + q0
        return _Point(alpha, cost, 2 * alpha * q2 + q1, 2 * q2 + jp.where(q2 == 0, minval, 0.0))

    p0 = point(jp.zeros_like(gtol))
    rows_0 = jp.maximum(p0.cost - quad_gauss[0], 0.0)
    rows_2 = jp.maximum(0.5 * p0.deriv_1 - quad_gauss[2], 0.0)
    dmag = 2.0 * jp.sqrt(rows_0 * rows_2) + jp.abs(quad_gauss[1])
    gtol_accept = jp.maximum(gtol, 8 * float(np.finfo(np.dtype(dtype)).eps) * dmag)

    def converged(p: _Point):
        return (jp.abs(p.deriv_0) < gtol_accept) & (p.cost < p0.cost)

    def in_bracket(x, y):
        return ((x < y) & (y < 0)) | ((x > y) & (y > 0))

    def go_on(lo, hi, swap, ls_iter: int):  # the scan's cond
        return ~((ls_iter >= ls_iterations) | ~swap | converged(lo) | converged(hi))

    def body(lo: _Point, hi: _Point):
        lo_next = point(lo.alpha - lo.deriv_0 / lo.deriv_1)
        hi_next = point(hi.alpha - hi.deriv_0 / hi.deriv_1)
        mid = point(0.5 * (lo.alpha + hi.alpha))
        swaps = []
        for cand in (lo_next, mid, hi_next):
            swaps.append(in_bracket(lo.deriv_0, cand.deriv_0))
            lo = _where(swaps[-1], cand, lo)
        swaps.append(in_bracket(hi.deriv_0, hi_next.deriv_0) | ((hi.deriv_0 < 0) & (hi_next.deriv_0 > 0)))
        hi = _where(swaps[-1], hi_next, hi)
        for cand in (mid, lo_next):
            swaps.append(in_bracket(hi.deriv_0, cand.deriv_0))
            hi = _where(swaps[-1], cand, hi)
        swap = functools.reduce(lambda a, b: a | b, swaps)
        # the lowest-cost converged candidate (jp.argmin's first minimum over lo_next, hi_next, mid)
        best, best_cost, done = lo_next, None, None
        for cand in (lo_next, hi_next, mid):
            ok = converged(cand)
            cost = jp.where(ok, cand.cost, jp.inf)
            if best_cost is None:
                best_cost, done = cost, ok
                continue
            lower = cost < best_cost
            best, best_cost, done = _where(lower, cand, best), jp.where(lower, cost, best_cost), done | ok
        return _where(done, best, lo), _where(done, best, hi), swap & ~done

    lo = point(p0.alpha - p0.deriv_0 / p0.deriv_1)
    lesser = lo.deriv_0 < p0.deriv_0
    lo, hi = _where(lesser, lo, p0), _where(lesser, p0, lo)
    swap = jp.ones_like(gtol, dtype=bool)
    going = go_on(lo, hi, swap, 0)

    def iteration(ls_iter, carry):  # _while_loop_scan: a step while the last one asks for more
        lo, hi, swap, going = carry
        lo_next, hi_next, swap_next = body(lo, hi)
        lo, hi, swap = _where(going, lo_next, lo), _where(going, hi_next, hi), jp.where(going, swap_next, swap)
        return lo, hi, swap, going & go_on(lo, hi, swap, ls_iter)

    carry = (lo, hi, swap, going)
    if loop:
        carry = jax.lax.fori_loop(1, ls_iterations + 1, iteration, carry)
    else:
        for ls_iter in range(1, ls_iterations + 1):
            carry = iteration(ls_iter, carry)
    lo, hi, swap, going = carry
    improved = (lo.cost < p0.cost) | (hi.cost < p0.cost)
    return jp.where(lo.cost < hi.cost, lo.alpha, hi.alpha), improved


# The kernel reads a block of 32 worlds' rows (a warp per program);
# the batch is laid out as rows over the worlds (XLA transposes it), so a row of a program's
# worlds is one coalesced load, as in mjx_tree's kernels.


def _rows_padded(nefc: int) -> int:
    return 1 << max(nefc - 1, 0).bit_length()  # Triton's blocks have power-of-two sizes


def _kernel(x_ref, o_ref, *, rows, ls_iterations, block):
    from jax.experimental import pallas as pl

    cols = pl.ds(pl.program_id(0) * block, block)
    jaref, jv, efc_d = (x_ref[pl.ds(k * rows, rows), cols] for k in range(3))
    quad_gauss = [x_ref[3 * rows + k, cols] for k in range(3)]
    alpha, improved = search(jaref, jv, efc_d, quad_gauss, x_ref[3 * rows + 3, cols], ls_iterations, loop=True)
    o_ref[0, cols] = alpha
    o_ref[1, cols] = improved.astype(alpha.dtype)


@functools.lru_cache(maxsize=None)
def kernels(nefc: int, ls_iterations: int, interpret: bool = False):
    """The search of ``nefc`` rows and ``ls_iterations`` steps as one Pallas kernel: a function
    of one world's ``(jaref, jv, efc_d, quad_gauss, gtol)`` returning ``(alpha, improved)``, which
    ``vmap`` batches into one launch; ``interpret`` runs it in Pallas' interpreter."""
    from foothold import mjx_tree

    rows = _rows_padded(nefc)

    def batch(jaref, jv, efc_d, quad_gauss, gtol):
        n = jaref.shape[0]
        pad = jp.zeros((n, rows - nefc), jaref.dtype)
        # one (3 rows + 8, worlds) input: the rows padded with zeros add nothing to the sums
        x = jp.concatenate([jaref, pad, jv, pad, efc_d, pad, quad_gauss, gtol[:, None],
                            jp.zeros((n, 4), jaref.dtype)], axis=1).T
        out = mjx_tree._launch(functools.partial(_kernel, rows=rows, ls_iterations=ls_iterations), [x],
                               [np.zeros(x.shape[0], np.float32)], 2, interpret)
        return out[0], out[1] > 0.5

    return mjx_tree.per_world(batch)


def check_model(model: mujoco.MjModel) -> None:
    """Raises :class:`LinesearchModelError` unless every constraint row ``model`` can produce is
    a non-negative row of a pyramidal cone MJX's search treats as :func:`search` does."""
    problems = []
    if model.opt.cone != mujoco.mjtCone.mjCONE_PYRAMIDAL:
        problems.append("an elliptic friction cone")
    if model.neq:
        problems.append(f"{model.neq} equality constraints")
    friction_loss = not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_FRICTIONLOSS
    if friction_loss and (np.any(model.dof_frictionloss > 0) or np.any(model.tendon_frictionloss > 0)):
        problems.append("dof or tendon friction loss")
    if problems:
        raise LinesearchModelError("mjx_linesearch needs pyramidal contacts and limits only; the model has "
                                   + " and ".join(problems) + " (use MJX's own line search)")


def fingerprint() -> dict[str, str]:
    """The digests of AUDITED_FINGERPRINT's functions as found in the installed mujoco-mjx."""
    return mjx_collision.fingerprint(AUDITED_FINGERPRINT, _AUDITED_MODULES)


_CHECKED: list[bool] = []  # one successful check per process


def check_mjx() -> None:
    """Raises ``mjx_collision.MJXChangedError`` naming each MJX function of the search whose
    source is not the audited one."""
    mjx_collision.audit(
        _CHECKED, AUDITED_FINGERPRINT, _AUDITED_MODULES, "foothold.mjx_linesearch replaces the line search",
        "Check that foothold.mjx_linesearch.search still computes what _linesearch does for pyramidal rows")


_LOCK = threading.RLock()  # one patching block at a time: the patched name is a module global
_ACTIVE: list[tuple[int, str]] = []  # (thread, form) of the block in force


def _in_force() -> str | None:
    """The form of the block in force in this thread, or None."""
    found = mjx_collision.in_force(_ACTIVE)
    return None if found is None else found[0]


def _linesearch(m, d, ctx):
    """``solver._linesearch`` as MJX's solver sees it inside :func:`use`: :func:`search` in the
    block's thread, MJX's own elsewhere (or for data with rows it does not treat)."""
    impl = d._impl
    friction_loss = (m._impl.dof_hasfrictionloss.any() or m._impl.tendon_hasfrictionloss.any()) and not (
        m.opt.disableflags & solver.DisableBit.FRICTIONLOSS)
    form = _in_force()
    if form is None or impl.nefc == 0 or impl.ne or impl.nf or friction_loss or m.opt.cone != solver.ConeType.PYRAMIDAL:
        return _MJX_LINESEARCH(m, d, ctx)
    # MJX's inputs to the search, as _linesearch computes them
    smag = solver.math.norm(ctx.search) * solver._trace_m(m, d)
    gtol = m.opt.tolerance * m.opt.ls_tolerance * smag
    mv = solver.support.mul_m(m, d, ctx.search)
    jv = impl.efc_J @ ctx.search
    quad_gauss = jp.stack((
        ctx.gauss,
        jp.dot(ctx.search, ctx.Ma) - jp.dot(ctx.search, d.qfrc_smooth),
        0.5 * jp.dot(ctx.search, mv),
    ))
    ls_iterations = int(m.opt.ls_iterations)
    if form == "xla":
        alpha, improved = search(ctx.Jaref, jv, impl.efc_D, quad_gauss, gtol, ls_iterations)
    else:
        fn = kernels(int(impl.nefc), ls_iterations, interpret=form == "interpret")
        alpha, improved = fn(ctx.Jaref, jv, impl.efc_D, quad_gauss, jp.asarray(gtol, ctx.Jaref.dtype))
    # move to the new solution if improved, as MJX does
    qacc = ctx.qacc + improved * ctx.search * alpha
    ma = ctx.Ma + improved * mv * alpha
    jaref = ctx.Jaref + improved * jv * alpha
    return ctx.replace(qacc=qacc, Ma=ma, Jaref=jaref)


@contextlib.contextmanager
def use(model: mujoco.MjModel | None, form: str = "auto"):
    """Inside the block (for a ``model``; None: MJX's own), MJX's Newton solver traces its line
    search as :func:`search`; the name is restored when the block ends, also on an error.
    ``form``: ``"xla"`` :func:`search` as XLA ops, ``"pallas"`` :func:`kernels` compiled by
    Triton, ``"interpret"`` the kernel in Pallas' interpreter, ``"auto"`` the kernel when JAX's
    default backend is a GPU and MJX's own search otherwise."""
    form = mjx_collision.kernel_form(form, KERNEL_FORMS)
    if model is None:
        yield
        return
    check_mjx()
    check_model(model)
    if form is None:
        yield
        return
    with mjx_collision.swapped(solver, "_linesearch", _linesearch, _LOCK, _ACTIVE, (form,)):
        yield
