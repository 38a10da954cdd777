"""MJX-JAX's dense Cholesky factorisations (mujoco-mjx 3.17) as MuJoCo C's tree-sparse LDLᵀ.

For a model of fewer than 60 dofs MJX keeps the mass matrix dense and factorises it, and the
Newton solver's Hessian ``M + Jᵀ D J``, with ``jax.scipy.linalg.cho_factor`` and solves with
``cho_solve``: three factorisations per step (the mass matrix, the Euler step's implicit damping,
the solver's first Hessian) and one more per Newton iteration. On a GPU each is a batched
cuSOLVER call of several kernels plus two triangular solves; over a stance trial's step of
16,384 worlds on one H100 they took a third of the device's time (physics.md §6,
``benchmarks/gpu_step_profile.py``).

In a kinematic tree the mass matrix is sparse: ``M[i, j]`` is zero unless one of the dofs is an
ancestor of the other. A constraint row whose Jacobian lies on one branch (a contact between a
body and the world, a joint limit, a dof's friction) adds ``Jᵀ D J`` terms on that branch
only, so the Hessian has the same pattern, and its ``L D Lᵀ`` factor in MuJoCo's dof order has
no fill-in (``mj_factorM``: rows from the last dof to the first, each eliminated into its
ancestors). :func:`factor` and :func:`solve` compute that factor and solve with it entry by
entry, unrolled over the model's dof tree when traced: a few hundred multiplies and adds per
world (about 600 for the hexapod's 24 dofs), elementwise over the batch, which XLA fuses instead of
launching a solver. The factor is stored in the ``(nv, nv)`` array that MJX keeps its
Cholesky factor in (``Data.qLD``): ``D`` on the diagonal, ``L[k, i]`` at ``(k, i)`` for each
ancestor ``i`` of ``k``, zeros elsewhere; only :func:`solve` reads it.

:func:`use` swaps both in for ``jax.scipy.linalg.cho_factor`` and ``cho_solve`` as MJX's
``smooth``, ``forward`` and ``solver`` modules see them, for one model, in the thread inside a
``with`` block (as ``mjx_gathers.use`` does for the tree sums): trace inside the block; a
compiled program keeps them. :func:`check_model` refuses a model with a constraint that may
couple two branches (an equality, a tendon, a collision between two moving bodies of different
branches), since its Hessian would fill in. The sums' order changes, so the results differ from
MJX's own by round-off (physics.md §6 for the speed and the agreement with MuJoCo C).
"""

from __future__ import annotations

import contextlib
import threading

import jax
import jax.numpy as jp
import mujoco
import numpy as np
from mujoco.mjx._src import forward, smooth, solver

from foothold import mjx_collision

# sha256 (16 hex digits, mjx_collision.fingerprint's digest) of the MJX functions that call
# cho_factor / cho_solve: checked before every use, so a changed MJX is named instead of mistraced
AUDITED_FINGERPRINT = {
    "smooth.factor_m": "233c60d1975a5cfe",
    "smooth.solve_m": "acf49634192adda1",
    "forward.euler": "ffa3d9697221bd3a",
    "forward.implicit": "1bc866b540fb02cb",
    "solver._update_gradient": "47fd0bb3d3369dde",
}


class TreeModelError(ValueError):
    """A model whose constraints may couple two branches of its dof tree."""


def ancestors(parent) -> list[list[int]]:
    """For each dof, its ancestors from its parent to the root (``dof_parentid``, -1 at a root)."""
    parent = [int(p) for p in parent]
    out = []
    for k in range(len(parent)):
        chain, i = [], parent[k]
        while i >= 0:
            if i >= k or len(chain) > len(parent):
                raise TreeModelError(f"dof {k} has parent {parent[k]}: a dof's parent must come before it")
            chain.append(i)
            i = parent[i]
        out.append(chain)
    return out


def factor(a, tree: list[list[int]]):
    """The tree-sparse ``L D Lᵀ`` factor of the symmetric positive definite ``(nv, nv)`` matrix
    ``a`` whose pattern is the tree's (``a[k, i]`` zero unless one is an ancestor of the other),
    as MuJoCo's ``mj_factorM`` computes it, in an ``(nv, nv)`` array: ``D`` on the diagonal,
    ``L[k, i]`` below it at the ancestors, zeros elsewhere. Reads the lower triangle."""
    nv = len(tree)
    e = {(k, i): a[k, i] for k in range(nv) for i in [k] + tree[k]}
    for k in reversed(range(nv)):
        for i in tree[k]:
            tmp = e[k, i] / e[k, k]
            for j in [i] + tree[i]:
                e[i, j] = e[i, j] - tmp * e[k, j]
            e[k, i] = tmp
    zero = jp.zeros((), a.dtype)
    return jp.stack([jp.stack([e.get((k, i), zero) for i in range(nv)]) for k in range(nv)])


def solve(f, b, tree: list[list[int]]):
    """``x`` with ``a x = b`` for ``f = factor(a, tree)``, as MuJoCo's ``mj_solveLD``; ``b`` is
    ``(nv,)`` or ``(nv, n)``."""
    nv = len(tree)
    x = [b[k] for k in range(nv)]
    for k in reversed(range(nv)):  # x <- inv(Lᵀ) x, each dof into its ancestors
        for i in tree[k]:
            x[i] = x[i] - f[k, i] * x[k]
    x = [x[k] / f[k, k] for k in range(nv)]
    for k in range(nv):  # x <- inv(L) x, from the root down
        for i in tree[k]:
            x[k] = x[k] - f[k, i] * x[i]
    return jp.stack(x)


def check_model(model: mujoco.MjModel) -> None:
    """Raises :class:`TreeModelError` unless every constraint row ``model`` can produce lies on
    one branch of its dof tree: no equality constraints, tendons or flexes, and each geom pair
    that may collide (by ``contype`` / ``conaffinity`` or an explicit pair) has a body welded to
    the world or two bodies on one chain. Joint limits and dof friction are rows of one dof."""
    ancestors(model.dof_parentid)
    for what, n in (("equality constraints", model.neq), ("tendons", model.ntendon), ("flexes", model.nflex)):
        if n:
            raise TreeModelError(f"the model has {n} {what}, which may couple branches of its tree: "
                                 "mjx_tree needs every constraint on one branch (use MJX's dense factorisation)")
    parent, weld = model.body_parentid, model.body_weldid

    def chain(b):
        out = {int(b)}
        while b:
            b = parent[b]
            out.add(int(b))
        return out

    def name(g):
        return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom {g}"

    pairs = [(int(g1), int(g2)) for g1, g2 in zip(model.pair_geom1, model.pair_geom2)]
    ct, ca = model.geom_contype, model.geom_conaffinity
    for g1 in range(model.ngeom):
        for g2 in range(g1 + 1, model.ngeom):
            if (ct[g1] & ca[g2]) or (ct[g2] & ca[g1]):
                pairs.append((g1, g2))
    for g1, g2 in pairs:
        b1, b2 = int(model.geom_bodyid[g1]), int(model.geom_bodyid[g2])
        if weld[b1] == 0 or weld[b2] == 0 or b1 in chain(b2) or b2 in chain(b1):
            continue
        raise TreeModelError(f"{name(g1)} and {name(g2)} may collide, and their bodies lie on different "
                             "branches of the tree: their contact would couple them (use MJX's dense factorisation)")


def fingerprint() -> dict[str, str]:
    """The digests of AUDITED_FINGERPRINT's functions as found in the installed mujoco-mjx."""
    return mjx_collision.fingerprint(AUDITED_FINGERPRINT, {"smooth": smooth, "forward": forward, "solver": solver})


_CHECKED: list[bool] = []  # one successful check per process, before anything is patched


def check_mjx() -> None:
    """Raises ``mjx_collision.MJXChangedError`` naming each MJX function around the replaced
    factorisations whose source is not the audited one."""
    if _CHECKED:
        return
    found = fingerprint()
    changed = sorted(name for name, digest in AUDITED_FINGERPRINT.items() if found[name] != digest)
    if changed:
        raise mjx_collision.MJXChangedError(
            "foothold.mjx_tree replaces the factorisations of mujoco-mjx " + mjx_collision.AUDITED_MJX
            + " in functions that changed: " + ", ".join(f"{n} ({found[n]})" for n in changed)
            + ". Check that each still factorises a dense (nv, nv) inertia-like matrix with "
            "jax.scipy.linalg.cho_factor and uses the factor only through cho_solve, then update "
            "AUDITED_FINGERPRINT.")
    _CHECKED.append(True)


_LOCK = threading.RLock()  # one patching block at a time: the patched names are module globals
_ACTIVE: list[tuple[int, int, list]] = []  # (thread, nv, tree) of the block in force


def _in_force(a) -> list | None:
    if not _ACTIVE:
        return None
    thread, nv, tree = _ACTIVE[-1]
    if thread != threading.get_ident() or tuple(a.shape) != (nv, nv):
        return None
    return tree


def cho_factor(a, lower=False, overwrite_a=False, check_finite=True):
    """``jax.scipy.linalg.cho_factor`` as MJX sees it inside :func:`use`: the tree factor for
    the block's model's ``(nv, nv)`` matrices in the block's thread, jax's own otherwise."""
    tree = _in_force(a)
    if tree is None:
        return jax.scipy.linalg.cho_factor(a, lower, overwrite_a, check_finite)
    return factor(a, tree), False


def cho_solve(c_and_lower, b, overwrite_b=False, check_finite=True):
    """``jax.scipy.linalg.cho_solve`` for :func:`cho_factor`'s factors."""
    c, _ = c_and_lower
    tree = _in_force(c)
    if tree is None:
        return jax.scipy.linalg.cho_solve(c_and_lower, b, overwrite_b, check_finite)
    return solve(c, b, tree)


class _Linalg:
    cho_factor = staticmethod(cho_factor)
    cho_solve = staticmethod(cho_solve)

    def __getattr__(self, name):
        return getattr(jax.scipy.linalg, name)


class _Scipy:
    linalg = _Linalg()

    def __getattr__(self, name):
        return getattr(jax.scipy, name)


class _Jax:  # the name ``jax`` in MJX's smooth, forward and solver inside the block
    scipy = _Scipy()

    def __getattr__(self, name):
        return getattr(jax, name)


_MODULES = (smooth, forward, solver)


@contextlib.contextmanager
def use(model: mujoco.MjModel | None):
    """Inside the block (for a ``model``; None: MJX's own), MJX's dense factorisations of that
    model's ``(nv, nv)`` matrices are traced as :func:`factor` and :func:`solve`; the names
    are restored when it ends, also on an error."""
    if model is None:
        yield
        return
    check_mjx()
    check_model(model)
    tree = ancestors(model.dof_parentid)
    with _LOCK:
        before = [module.jax for module in _MODULES]
        for module in _MODULES:
            module.jax = _Jax()
        _ACTIVE.append((threading.get_ident(), int(model.nv), tree))
        try:
            yield
        finally:
            _ACTIVE.pop()
            for module, name in zip(_MODULES, before):
                module.jax = name
