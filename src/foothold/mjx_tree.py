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
factorisation ran faster on a GPU but made XLA compile for a minute; physics.md §6.) On a GPU
:func:`kernels` computes the same factor and solve as one Pallas (Triton) kernel each.

:func:`use` swaps them (the kernels on a GPU, the XLA form elsewhere) in for
``jax.scipy.linalg.cho_factor`` and ``cho_solve`` as MJX's
``smooth``, ``forward`` and ``solver`` modules see them, for one model, in the thread inside a
``with`` block (as ``mjx_gathers.use`` does for the tree sums): trace inside the block; a
compiled program keeps them. :func:`check_model` refuses a model with a constraint that may
couple two branches (an equality, a tendon, a collision between two moving bodies of different
branches), since its Hessian would fill in. The sums' order changes, so the results differ from
MJX's own by round-off (physics.md §6 for the speed and the agreement with MuJoCo C).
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


# --- one GPU kernel per factorisation and per solve (Pallas on Triton) -----------------------
#
# The forms above are XLA programs of small tensors: vectorised over the chains they are a few
# dozen kernels per factor; unrolled entry by entry, XLA fuses them into hundreds of kernels and
# compiles for a minute (physics.md §6). The kernels below are the factor and the solve as one
# Triton kernel each: one world per GPU thread, the factor's entries in registers, mj_factorM's
# and mj_solveLD's loops unrolled at trace time over the tree's pattern, and the chains of a
# group eliminated side by side in small tensors (runs of a power of two of chains whose dofs
# step evenly: the hexapod's six legs are one run of eight, its first two chains masked), so
# that the unrolled program, and Triton's compile, stay small. The kernels read and write each entry of the
# batch's matrices as a row over the worlds, so that a program's load is one coalesced read.
# MJX's step is traced per world and batched by ``vmap``; a custom batching rule hands the
# whole batch to one launch. Off the GPU they run in Pallas' interpreter (for the tests), and
# :func:`use` keeps the XLA form there.

KERNEL_WARPS = 1  # warps of a Triton program: 32 worlds each (physics.md §6)


class _Run(NamedTuple):
    """``size`` chains of one length side by side: chain ``c``'s ``r``-th dof is
    ``dofs[r] + c * step``. The first ``lead`` chains only pad the run to a power of two (a
    Triton tensor's size): their lanes lie on earlier dofs and are masked out of every load
    (read as zeros, ones on their diagonal) and every store."""

    dofs: tuple[int, ...]
    size: int
    step: int
    lead: int = 0


def _runs(tree: Tree) -> tuple[_Run, ...]:
    """The tree's chains as runs of a power of two of chains whose dofs step evenly: one run of
    each such group, padded in front with masked chains where there are dofs enough before it
    (one run compiles far faster than several: physics.md §6), else the binary digits of the
    group's count; a group that does not step evenly, chain by chain."""
    runs = []
    for group in tree.groups:
        steps = np.diff(group, axis=0)
        even = len(group) > 1 and np.all(steps == steps[0, 0])
        step = int(steps[0, 0]) if even else 0
        lead = (1 << (len(group) - 1).bit_length()) - len(group) if even else 0
        if even and lead * step <= group[0, 0]:
            runs.append(_Run(tuple(int(d) - lead * step for d in group[0]), len(group) + lead, step, lead))
            continue
        c = 0
        while c < len(group):
            size = 1 << (len(group) - c).bit_length() - 1 if even else 1
            runs.append(_Run(tuple(int(d) for d in group[c]), size, step))
            c += size
    return tuple(runs)  # hashable: part of a kernel's key (_program)


def _real(run: _Run, shape):
    """The mask of a run's real chains over a view of ``shape`` (chains first)."""
    return jax.lax.broadcasted_iota(jp.int32, shape, 0) >= run.lead


def load_run(view, run: _Run, diagonal: bool = False, interpret: bool = False):
    """A view of a run's entries (chains, worlds) as values, its padding chains' lanes not read
    but zeros (ones for a ``diagonal`` entry, so that their pivots stay finite). Pallas'
    interpreter has no strided masked load: there the lanes are read and replaced."""
    if not run.lead:
        return view[...]
    other = 1.0 if diagonal else 0.0
    if interpret:
        return jp.where(_real(run, view.shape), view[...], other)
    from jax.experimental.pallas import triton as pltriton

    return pltriton.load(view, mask=_real(run, view.shape), other=other)


def store_run(view, value, run: _Run, interpret: bool = False) -> None:
    """Writes a run's entries (chains, worlds) to a view, its padding chains' lanes left as they
    are (in Pallas' interpreter: read and written back)."""
    if not run.lead:
        view[...] = value
    elif interpret:
        view[...] = jp.where(_real(run, view.shape), value, view[...])
    else:
        from jax.experimental.pallas import triton as pltriton

        pltriton.store(view, value, mask=_real(run, view.shape))


def _entries(ref, rows, nv: int, run: _Run, k: int, i: int, col_step: int):
    """The ref's view of entries ``(run.dofs[k] + c * step, i + c * col_step)`` of the worlds'
    flattened ``(nv, nv)`` matrices (a ref of (nv * nv, worlds)), one row per chain of the run."""
    from jax.experimental import pallas as pl

    return ref.at[pl.ds(run.dofs[k] * nv + i, run.size, run.step * nv + col_step), rows]


def _run_views(ref, rows, nv: int, trunk: int, run: _Run):
    """The views of a run's entries: ``x[r, i]`` its ``r``-th dofs' row at trunk column ``i``,
    ``y[r, q]`` at its own ``q``-th dofs (``q <= r``)."""
    n = len(run.dofs)
    x = {(r, i): _entries(ref, rows, nv, run, r, i, 0) for r in range(n) for i in range(trunk)}
    y = {(r, q): _entries(ref, rows, nv, run, r, run.dofs[q], run.step) for r in range(n) for q in range(r + 1)}
    return x, y


def load_run_entries(ref, rows, nv: int, trunk: int, run: _Run, interpret: bool = False):
    """A run's entries ``x``, ``y`` (:func:`_run_views`) as values (:func:`load_run`)."""
    x, y = _run_views(ref, rows, nv, trunk, run)
    return ({key: load_run(view, run, interpret=interpret) for key, view in x.items()},
            {(r, q): load_run(view, run, r == q, interpret) for (r, q), view in y.items()})


def _eliminate_run(x, y, n: int, t: int) -> dict:
    """Eliminates a run's chains (their entries ``x``, ``y`` as :func:`_run_views` names them,
    each (chains, worlds)) in place, from their tips into their trunk block (``mj_factorM``),
    and returns the chains' terms of the trunk block, each (chains, worlds): what
    :func:`_eliminate_trunk` subtracts, summed over the chains."""
    update = {}
    for r in reversed(range(n)):  # mj_factorM from the chain's tip
        inv_d = 1.0 / y[r, r]
        for q in reversed(range(r)):
            tmp = y[r, q] * inv_d
            for q2 in range(q + 1):
                y[q, q2] = y[q, q2] - tmp * y[r, q2]
            for i in range(t):
                x[q, i] = x[q, i] - tmp * x[r, i]
            y[r, q] = tmp
        for i in reversed(range(t)):
            tmp = x[r, i] * inv_d
            for j in range(i + 1):
                term = tmp * x[r, j]
                update[i, j] = update[i, j] + term if (i, j) in update else term
            x[r, i] = tmp
    return update


def _eliminate_trunk(tr, t: int) -> None:
    """Factorises the trunk block ``tr`` (entries ``(k, i)``, ``i <= k``) in place, once the
    chains' terms are subtracted from it: the trunk is a chain from the root."""
    for k in reversed(range(t)):
        inv_d = 1.0 / tr[k, k]
        for i in reversed(range(k)):
            tmp = tr[k, i] * inv_d
            for j in range(i + 1):
                tr[i, j] = tr[i, j] - tmp * tr[k, j]
            tr[k, i] = tmp


def _factor_kernel(a_ref, _zeros_ref, f_ref, *, trunk, runs, nv, interpret, block):
    from jax.experimental import pallas as pl

    rows = pl.ds(pl.program_id(0) * block, block)
    t = trunk
    tr = {(k, i): a_ref[k * nv + i, rows] for k in range(t) for i in range(k + 1)}
    for run in runs:  # each chain eliminated into its trunk block, the chains of a run side by side
        x, y = load_run_entries(a_ref, rows, nv, t, run, interpret)
        for (i, j), term in _eliminate_run(x, y, len(run.dofs), t).items():
            tr[i, j] = tr[i, j] - jp.sum(term, axis=0)
        for values, views in zip((x, y), _run_views(f_ref, rows, nv, t, run)):
            for key, view in views.items():
                store_run(view, values[key], run, interpret)
    _eliminate_trunk(tr, t)
    for (k, i), v in tr.items():  # f_ref is zero outside the pattern
        f_ref[k * nv + i, rows] = v


def _solve_column(xt, load, store, lt, inv_dt, chains, t: int):
    """``mj_solveLD`` of one column with the factor in registers: ``xt`` the column's trunk
    entries (each (worlds,)), ``load(j)`` the entries (each (chains, worlds)) of the chains of
    the ``j``-th run of ``chains`` (``(run, lx, ly, inv_d)``); ``lt`` and ``inv_dt`` the trunk's
    factor. ``store(j, r, x)`` is given the ``r``-th dofs of the ``j``-th run's solution as each
    is found; returns the trunk's."""
    xs = []
    for j, (run, lx, ly, _) in enumerate(chains):  # x <- inv(Lᵀ) x, from the chains' tips ...
        n = len(run.dofs)
        x = load(j)
        pushed = [None] * t
        for r in reversed(range(n)):
            for q in range(r):
                x[q] = x[q] - ly[r, q] * x[r]
            for i in range(t):
                term = lx[r, i] * x[r]
                pushed[i] = term if pushed[i] is None else pushed[i] + term
        for i in range(t):
            xt[i] = xt[i] - jp.sum(pushed[i], axis=0)
        xs.append(x)
    for k in reversed(range(t)):  # ... and the trunk
        for i in range(k):
            xt[i] = xt[i] - lt[k, i] * xt[k]
    xt = [v * d for v, d in zip(xt, inv_dt)]
    for k in range(t):  # x <- inv(D) x, then inv(L) x from the root
        for i in range(k):
            xt[k] = xt[k] - lt[k, i] * xt[i]
    for j, ((run, lx, ly, inv_d), x) in enumerate(zip(chains, xs)):
        n = len(run.dofs)
        x = [v * d for v, d in zip(x, inv_d)]
        for r in range(n):
            for i in range(t):
                x[r] = x[r] - lx[r, i] * xt[i][None, :]
            for q in range(r):
                x[r] = x[r] - ly[r, q] * x[q]
            store(j, r, x[r])
    return xt


def _solve_kernel(f_ref, b_ref, x_ref, *, trunk, runs, nv, n_cols, interpret, block):
    from jax.experimental import pallas as pl

    rows = pl.ds(pl.program_id(0) * block, block)
    t = trunk
    lt = {(k, i): f_ref[k * nv + i, rows] for k in range(t) for i in range(k)}
    inv_dt = [1.0 / f_ref[k * nv + k, rows] for k in range(t)]
    chains = []
    for run in runs:
        lx, ly = load_run_entries(f_ref, rows, nv, t, run, interpret)
        chains.append((run, lx, ly, [1.0 / ly[r, r] for r in range(len(run.dofs))]))

    for c in range(n_cols):  # column by column of b
        solve_column_refs(b_ref, x_ref, c, n_cols, rows, lt, inv_dt, chains, t, interpret)


def solve_column_refs(b_ref, x_ref, c: int, n_cols: int, rows, lt, inv_dt, chains, t: int, interpret: bool) -> None:
    """:func:`_solve_column` of column ``c`` of the worlds' ``(nv, n_cols)`` right-hand sides in
    ``b_ref`` (a ref of (nv * n_cols, worlds)), written to the same entries of ``x_ref``; the
    factor (``lt``, ``inv_dt``, ``chains``) as :func:`_solve_column` takes it."""
    from jax.experimental import pallas as pl

    def entries(ref, run, r):
        return ref.at[pl.ds(run.dofs[r] * n_cols + c, run.size, run.step * n_cols), rows]

    def load(j):
        run = chains[j][0]
        return [load_run(entries(b_ref, run, r), run, interpret=interpret) for r in range(len(run.dofs))]

    def store(j, r, value):
        store_run(entries(x_ref, chains[j][0], r), value, chains[j][0], interpret)

    xt = _solve_column([b_ref[k * n_cols + c, rows] for k in range(t)], load, store, lt, inv_dt, chains, t)
    for k in range(t):
        x_ref[k * n_cols + c, rows] = xt[k]


def _source_of_kernels():
    """One traceback for every op of foothold's Pallas kernels (see :func:`one_source`), or
    None where this jax has no way to give one (the kernels are then traced at their callers'
    stacks, as jax does by default)."""
    try:
        from jax._src import source_info_util
    except ImportError:  # pragma: no cover - a jax without the module
        return None
    if not (hasattr(source_info_util, "user_context") and hasattr(source_info_util, "current")):
        return None  # pragma: no cover
    return source_info_util.current().traceback


_KERNEL_SOURCE = _source_of_kernels()  # taken once, at import: the same object for every kernel trace


def one_source(kernel):
    """``kernel`` traced with every op at one source location (:data:`_KERNEL_SOURCE`) instead
    of at the Python stack it is called from. XLA compiles a Triton kernel once per distinct
    custom-call config, and the config holds the kernel's IR with its locations: the same
    kernel traced at two call sites (MJX's solver computes the Newton direction before its loop
    and in it; a vmapped loop body is traced again with its caller's traceback) would otherwise
    differ in its locations only and be compiled twice (physics.md §6). The price: an error
    raised while a kernel is traced carries that one traceback (``_source_of_kernels`` at
    import) as its "stack trace before transformation", not the kernel's line; its own
    traceback still runs through the kernel."""
    if _KERNEL_SOURCE is None:
        return kernel  # pragma: no cover
    from jax._src import source_info_util

    def traced(*args, **kwargs):
        with source_info_util.user_context(_KERNEL_SOURCE):
            return kernel(*args, **kwargs)

    # the kernel's name (a partial's function's), which names its Triton function and profile rows
    traced.__name__ = traced.__qualname__ = getattr(kernel, "func", kernel).__name__
    return traced


def _launch(kernel, inputs, pads, out_rows: int, interpret: bool, zeroed: bool = False):
    """``kernel`` over the columns (the worlds) of ``inputs`` (each (entries, batch)) in programs
    of ``32 * KERNEL_WARPS`` columns, so that a world's entry is one coalesced load for the
    program's worlds; a partial last program is padded with the columns ``pads``. ``zeroed``:
    the output starts as zeros (an input the kernel writes in place). ``kernel``: a function or
    a ``functools.partial`` of one with hashable keywords (:func:`_program`'s key)."""
    block = 32 * KERNEL_WARPS
    batch = inputs[0].shape[1]
    padded = -(-batch // block) * block
    if padded != batch:
        inputs = [jp.concatenate([x, jp.broadcast_to(jp.asarray(pad, x.dtype)[:, None], (x.shape[0], padded - batch))],
                                 axis=1) for x, pad in zip(inputs, pads)]
    func, keywords = (kernel.func, kernel.keywords) if isinstance(kernel, functools.partial) else (kernel, {})
    program = _program(func, tuple(sorted(keywords.items())), out_rows, padded, bool(zeroed), bool(interpret))
    out = program(*inputs)
    return out[:, :batch] if padded != batch else out


@functools.lru_cache(maxsize=None)
def _program(func, keywords: tuple, out_rows: int, padded: int, zeroed: bool, interpret: bool):
    """The jitted Pallas call of ``func(**keywords)`` on ``padded`` columns: one per kernel and
    shape in a process, so that a kernel launched at several sites of a program (MJX factorises
    and solves at two, and its solver computes the Newton direction before its loop and in it)
    is traced and lowered once and called from each (XLA then inlines the calls and compiles
    the one Triton program once)."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as pltriton

    block = 32 * KERNEL_WARPS

    def run(*inputs):
        if zeroed:
            inputs = (*inputs, jp.zeros((out_rows, padded), inputs[0].dtype))
        return pl.pallas_call(
            one_source(functools.partial(func, block=block, **dict(keywords))),
            out_shape=jax.ShapeDtypeStruct((out_rows, padded), inputs[0].dtype),
            grid=(padded // block,),
            input_output_aliases={len(inputs) - 1: 0} if zeroed else {},
            compiler_params=pltriton.CompilerParams(num_warps=KERNEL_WARPS, num_stages=1),
            interpret=interpret,
        )(*inputs)

    run.__name__ = run.__qualname__ = func.__name__
    return jax.jit(run)


def triton_configs(lowered) -> list:
    """The backend config (an MLIR dictionary: the kernel's ``name``, its ``ir`` bytecode,
    ``num_warps``, ...) of each Triton custom call of a program ``lowered`` for CUDA
    (``jit(...).trace(...).lower(lowering_platforms=("cuda",))``), in the module's order."""
    from jax._src.lib.mlir import ir

    from foothold import sim

    configs = []

    def walk(op):
        for region in op.regions:
            for block in region.blocks:
                for inner in block.operations:
                    if (inner.operation.name == "stablehlo.custom_call"
                            and ir.StringAttr(inner.attributes["call_target_name"]).value == sim.TRITON_CUSTOM_CALL):
                        configs.append(inner.attributes["mhlo.backend_config"])
                    walk(inner.operation)

    walk(lowered.compiler_ir("stablehlo").operation)
    return configs


def triton_calls(lowered) -> list[tuple[str, str]]:
    """(kernel name, config string) of each Triton custom call of ``lowered``
    (:func:`triton_configs`): the string XLA keys its Triton kernel cache by, so that the
    distinct strings are the programs it compiles."""
    from jax._src.lib.mlir import ir

    return [(ir.StringAttr(config["name"]).value, str(config)) for config in triton_configs(lowered)]


class Kernels(NamedTuple):
    """The kernels of one tree: ``factor(a)`` and ``solve(f, b)`` as :func:`factor` and
    :func:`solve`, per world; ``vmap`` batches each into one launch."""

    factor: object
    solve: object


@functools.lru_cache(maxsize=None)
def kernels(parent: tuple[int, ...], interpret: bool = False) -> Kernels:
    """The Pallas kernels of the tree of ``dof_parentid`` ``parent``; ``interpret`` runs them in
    Pallas' interpreter (any backend) instead of compiling them with Triton (a GPU)."""
    tree = tree_of(parent)
    nv, shape = tree.nv, dict(trunk=tree.trunk, runs=_runs(tree), nv=tree.nv, interpret=interpret)
    eye = np.eye(nv, dtype=np.float32).reshape(-1)  # padding rows: a factor and a solve of them stay finite

    def factor_batch(a):  # the kernels see the worlds' entries as rows: XLA transposes around them
        batch = a.shape[0]
        f = _launch(functools.partial(_factor_kernel, **shape), [a.reshape(batch, nv * nv).T], [eye],
                    nv * nv, interpret, zeroed=True)
        return f.T.reshape(batch, nv, nv)

    def solve_batch(f, b):
        batch, vector = f.shape[0], b.ndim == 2
        b = b[..., None] if vector else b
        n = b.shape[-1]
        x = _launch(functools.partial(_solve_kernel, n_cols=n, **shape),
                    [f.reshape(batch, nv * nv).T, b.reshape(batch, nv * n).T], [eye, np.zeros(nv * n, np.float32)],
                    nv * n, interpret)
        x = x.T.reshape(batch, nv, n)
        return x[..., 0] if vector else x

    return Kernels(per_world(factor_batch), per_world(solve_batch))


def per_world(batch):
    """A function of one world's arrays from ``batch``, a function of arrays with a leading
    batch axis: called alone it runs ``batch`` on a batch of one; under ``vmap`` it runs
    ``batch`` once on the whole batch (arguments without the batch axis broadcast to it), so
    that a kernel of a batch is one launch (``custom_vmap``)."""

    @jax.custom_batching.custom_vmap
    def one(*args):
        return jax.tree_util.tree_map(lambda x: x[0], batch(*(x[None] for x in args)))

    @one.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = [x if b else jp.broadcast_to(x, (axis_size, *x.shape)) for x, b in zip(args, in_batched)]
        out = batch(*args)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return one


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
    mjx_collision.audit(
        _CHECKED, AUDITED_FINGERPRINT, _AUDITED_MODULES, "foothold.mjx_tree replaces the factorisations",
        "Check that each still factorises a dense (nv, nv) inertia-like matrix with "
        "jax.scipy.linalg.cho_factor and uses the factor only through cho_solve")


_LOCK = threading.RLock()  # one patching block at a time: the patched names are module globals
_ACTIVE: list[tuple[int, int, Tree, Kernels | None]] = []  # (thread, nv, tree, kernels) of the block in force


def _in_force(a) -> tuple[Tree, Kernels | None] | None:
    if not _ACTIVE:
        return None
    thread, nv, tree, kernel = _ACTIVE[-1]
    if thread != threading.get_ident() or tuple(a.shape) != (nv, nv):
        return None
    return tree, kernel


def cho_factor(a, lower=False, overwrite_a=False, check_finite=True):
    """``jax.scipy.linalg.cho_factor`` as MJX sees it inside :func:`use`: the tree factor for
    the block's model's ``(nv, nv)`` matrices in the block's thread, jax's own otherwise."""
    found = _in_force(a)
    if found is None:
        return jax.scipy.linalg.cho_factor(a, lower, overwrite_a, check_finite)
    tree, kernel = found
    return (factor(a, tree) if kernel is None else kernel.factor(a)), False


def cho_solve(c_and_lower, b, overwrite_b=False, check_finite=True):
    """``jax.scipy.linalg.cho_solve`` for :func:`cho_factor`'s factors."""
    c, _ = c_and_lower
    found = _in_force(c)
    if found is None:
        return jax.scipy.linalg.cho_solve(c_and_lower, b, overwrite_b, check_finite)
    tree, kernel = found
    return solve(c, b, tree) if kernel is None else kernel.solve(c, b)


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


KERNEL_FORMS = ("auto", "xla", "pallas", "interpret")


@contextlib.contextmanager
def use(model: mujoco.MjModel | None, form: str = "auto"):
    """Inside the block (for a ``model``; None: MJX's own), MJX's dense factorisations of that
    model's ``(nv, nv)`` matrices are traced as the tree factor and its solve; the names are
    restored when it ends, also on an error. ``form``: ``"xla"`` :func:`factor` and
    :func:`solve`, ``"pallas"`` :func:`kernels` compiled by Triton, ``"interpret"`` the kernels
    in Pallas' interpreter, ``"auto"`` the kernels when JAX's default backend is a GPU and the
    XLA form otherwise."""
    if form not in KERNEL_FORMS:
        raise ValueError(f"form must be one of {KERNEL_FORMS}, got {form!r}")
    if model is None:
        yield
        return
    check_mjx()
    check_model(model)
    tree = tree_of(model.dof_parentid)
    if form == "auto":
        form = "pallas" if jax.default_backend() == "gpu" else "xla"
    kernel = None if form == "xla" else kernels(tree.parent, interpret=form == "interpret")
    with _LOCK:
        before = [module.jax for module in _MODULES]
        for module in _MODULES:
            module.jax = _Jax()
        _ACTIVE.append((threading.get_ident(), int(model.nv), tree, kernel))
        try:
            yield
        finally:
            _ACTIVE.pop()
            for module, name in zip(_MODULES, before):
                module.jax = name
