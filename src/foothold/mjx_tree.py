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
ancestors). :func:`factor` and :func:`solve` compute that factor and solve with it for a tree
of a trunk (the free joint's chain) and chains hung from its end (the legs): each chain is
eliminated into a small dense matrix of the trunk and itself, vectorised over the chains of one
length, their updates of the trunk are summed, and the trunk goes last (:class:`Tree`). The
factor is stored in the ``(nv, nv)`` array that MJX keeps its Cholesky factor in
(``Data.qLD``): ``D`` on the diagonal, ``L[k, i]`` at ``(k, i)`` for each ancestor ``i`` of
``k``, zeros elsewhere; only :func:`solve` reads it. (Unrolled entry by entry, the same
factorisation ran faster on a GPU but made XLA compile for a minute; physics.md §6.)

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
from typing import NamedTuple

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


_AUDITED_MODULES = {"smooth": smooth, "forward": forward, "solver": solver}


class TreeModelError(ValueError):
    """A model whose constraints may couple two branches of its dof tree."""


def ancestors(parent) -> list[list[int]]:
    """For each dof, its ancestors from its parent to the root (``dof_parentid``, -1 at a root)."""
    parent = [int(p) for p in parent]
    out = []
    for k in range(len(parent)):
        chain, i = [], parent[k]
        while i >= 0:
            if i >= k:
                raise TreeModelError(f"dof {k} has parent {parent[k]}: a dof's parent must come before it")
            chain.append(i)
            i = parent[i]
        out.append(chain)
    return out


class Tree(NamedTuple):
    """A dof tree as a trunk and chains: dofs ``0 .. trunk - 1`` are a chain from the one root
    (each the parent of the next) that ends at the first dof with more than one child, and
    every other dof lies on a chain (each dof one child at most) hung from that last dof.
    ``groups`` holds the chains by length, each an array of shape (chains, length) of dof
    indices from the trunk outwards. ``parent`` is ``dof_parentid``."""

    parent: tuple[int, ...]
    trunk: int
    groups: tuple[np.ndarray, ...]

    @property
    def nv(self) -> int:
        return len(self.parent)


def tree_of(parent) -> Tree:
    """The :class:`Tree` of ``dof_parentid``; :class:`TreeModelError` for a forest or a tree
    whose branches branch again."""
    parent = tuple(int(p) for p in parent)
    nv = len(parent)
    ancestors(parent)  # parents before children
    roots = [k for k in range(nv) if parent[k] < 0]
    if roots != [0][:nv]:
        raise TreeModelError(f"the dofs form {len(roots)} trees (roots {roots}); mjx_tree needs one")
    children = [[] for _ in range(nv)]
    for k in range(1, nv):
        children[parent[k]].append(k)
    trunk = 1 if nv else 0
    while trunk < nv and children[trunk - 1] == [trunk]:
        trunk += 1
    chains = []
    for j in range(trunk):
        for c in children[j]:
            if c < trunk:
                continue
            chain = [c]
            while children[chain[-1]]:
                if len(children[chain[-1]]) > 1:
                    raise TreeModelError(f"dof {chain[-1]} has {len(children[chain[-1]])} children on a branch: "
                                         "mjx_tree needs the branches of the trunk to be chains")
                chain.append(children[chain[-1]][0])
            chains.append(chain)
    lengths = sorted({len(c) for c in chains})
    groups = tuple(np.array([c for c in chains if len(c) == n], np.int32) for n in lengths)
    return Tree(parent, trunk, groups)


def _eliminate(a, first: int):
    """Rows ``a.shape[-1] - 1`` down to ``first`` of the dense ``(..., p, p)`` matrix ``a``
    eliminated into the rows before them (``mj_factorM`` where every earlier dof is an
    ancestor): each row's ``L`` below the diagonal, its ``D`` on it, the earlier rows' lower
    triangle updated. The upper triangle is left stale."""
    p = a.shape[-1]
    cols = np.arange(p)
    for k in reversed(range(first, p)):
        d = a[..., k, k]
        l = a[..., k, :] * (cols < k) / d[..., None]
        a = a - d[..., None, None] * l[..., :, None] * l[..., None, :]
        a = jp.where((cols == k)[:, None] & (cols < k)[None, :], l[..., None, :], a)
    return a


def _local(tree: Tree, group: np.ndarray) -> np.ndarray:
    """(chains, trunk + length) dof indices of each chain's local matrix: the trunk, then the chain."""
    return np.concatenate([np.broadcast_to(np.arange(tree.trunk), (len(group), tree.trunk)), group], axis=1)


def factor(a, tree: Tree):
    """The tree-sparse ``L D Lᵀ`` factor of the symmetric positive definite ``(nv, nv)`` matrix
    ``a`` whose pattern is the tree's (``a[k, i]`` zero unless one is an ancestor of the other),
    as MuJoCo's ``mj_factorM`` computes it, in an ``(nv, nv)`` array: ``D`` on the diagonal,
    ``L[k, i]`` below it at the ancestors, zeros elsewhere. Reads the lower triangle.

    Each chain is eliminated into a local matrix of the trunk and the chain (vectorised over
    the chains of a length), their updates of the trunk are summed, and the trunk is
    eliminated last: in exact arithmetic ``mj_factorM``'s numbers, with the updates of the
    trunk summed in another order."""
    t, nv = tree.trunk, tree.nv
    trunk = a[:t, :t]
    sources, pieces, offset = [], [], 0
    for group in tree.groups:
        idx = _local(tree, group)
        p = idx.shape[1]
        outside = ~((np.arange(p) < t)[:, None] & (np.arange(p) < t)[None, :])  # the trunk block starts at 0
        local = _eliminate(a[idx[:, :, None], idx[:, None, :]] * outside, t)
        trunk = trunk + jp.sum(local[:, :t, :t], axis=0)
        pieces.append(local.reshape(-1))
        sources.append((group, idx, p, offset))
        offset += local.size
    trunk = _eliminate(trunk, 0)
    flat = jp.concatenate([trunk.reshape(-1)] + pieces + [jp.zeros(1, a.dtype)])
    table = np.full((nv, nv), flat.shape[0] - 1, np.int32)  # zeros outside the pattern
    base = t * t
    for k in range(t):
        table[k, :k + 1] = k * t + np.arange(k + 1)
    for group, idx, p, offset in sources:
        for g, chain in enumerate(group):
            for r, k in enumerate(chain):
                row = base + offset + (g * p + t + r) * p
                table[k, idx[g, :t + r + 1]] = row + np.arange(t + r + 1)
    for k, anc in enumerate(ancestors(tree.parent)):  # only the pattern: a zero L elsewhere
        keep = np.zeros(nv, bool)
        keep[[k] + anc] = True
        table[k, ~keep] = flat.shape[0] - 1
    return flat[table]


def solve(f, b, tree: Tree):
    """``x`` with ``a x = b`` for ``f = factor(a, tree)``, as MuJoCo's ``mj_solveLD``; ``b`` is
    ``(nv,)`` or ``(nv, n)``."""
    if b.ndim == 2:
        return jax.vmap(lambda col: solve(f, col, tree), in_axes=1, out_axes=1)(b)
    t = tree.trunk
    lower = np.tril(np.ones((t, t), bool), -1)
    trunk_l = f[:t, :t] * lower
    x_trunk = b[:t]
    chains = []
    for group in tree.groups:  # x <- inv(Lᵀ) x over the chains, from their tips
        idx = _local(tree, group)
        p = idx.shape[1]
        cols = np.arange(p)
        l = f[idx[:, :, None], idx[:, None, :]] * np.tril(np.ones((p, p), bool), -1)
        x = b[idx] * (cols >= t)
        for k in reversed(range(t, p)):
            x = x - l[:, k, :] * x[:, k:k + 1]
        x_trunk = x_trunk + jp.sum(x[:, :t], axis=0)
        chains.append((idx, l, x[:, t:]))
    cols = np.arange(t)
    for k in reversed(range(t)):  # ... and the trunk
        x_trunk = x_trunk - trunk_l[k] * x_trunk[k]
    diag = jp.diagonal(f)
    x_trunk = x_trunk / diag[:t]
    for k in range(t):  # x <- inv(L) x from the root
        x_trunk = jp.where(cols == k, x_trunk - jp.sum(trunk_l[k] * x_trunk), x_trunk)
    parts = [x_trunk]
    for idx, l, x_chain in chains:
        p = idx.shape[1]
        cols = np.arange(p)
        x = jp.concatenate([jp.broadcast_to(x_trunk, (len(idx), t)), x_chain / diag[idx[:, t:]]], axis=1)
        for k in range(t, p):
            x = jp.where(cols == k, x - jp.sum(l[:, k, :] * x, axis=1, keepdims=True), x)
        parts.append(x[:, t:].reshape(-1))
    order = np.concatenate([np.arange(t)] + [idx[:, t:].reshape(-1) for idx, _, _ in chains])
    return jp.concatenate(parts)[np.argsort(order)]


def check_model(model: mujoco.MjModel) -> None:
    """Raises :class:`TreeModelError` unless every constraint row ``model`` can produce lies on
    one branch of its dof tree: no equality constraints, tendons or flexes, and each geom pair
    that may collide (by ``contype`` / ``conaffinity`` or an explicit pair) has a body welded to
    the world or two bodies on one chain. Joint limits and dof friction are rows of one dof."""
    tree_of(model.dof_parentid)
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
    return mjx_collision.fingerprint(AUDITED_FINGERPRINT, _AUDITED_MODULES)


_CHECKED: list[bool] = []  # one successful check per process, before anything is patched


def check_mjx() -> None:
    """Raises ``mjx_collision.MJXChangedError`` naming each MJX function around the replaced
    factorisations whose source is not the audited one."""
    if _CHECKED:
        return
    changed = mjx_collision.changed(AUDITED_FINGERPRINT, _AUDITED_MODULES)
    if changed:
        raise mjx_collision.MJXChangedError(
            "foothold.mjx_tree replaces the factorisations of mujoco-mjx " + mjx_collision.AUDITED_MJX
            + " in functions that changed: " + ", ".join(changed)
            + ". Check that each still factorises a dense (nv, nv) inertia-like matrix with "
            "jax.scipy.linalg.cho_factor and uses the factor only through cho_solve, then update "
            "AUDITED_FINGERPRINT.")
    _CHECKED.append(True)


_LOCK = threading.RLock()  # one patching block at a time: the patched names are module globals
_ACTIVE: list[tuple[int, int, Tree]] = []  # (thread, nv, tree) of the block in force


def _in_force(a) -> Tree | None:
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
    tree = tree_of(model.dof_parentid)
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
