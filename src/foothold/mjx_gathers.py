"""MJX-JAX's step with gathers where it scatters (mujoco-mjx 3.17), for deterministic GPU builds.

The sweeps ask XLA for deterministic GPU kernels (``collect.request_deterministic_xla``), and in
that mode XLA rewrites every scatter whose updates may land on the same element into a slower,
ordered form. The stance world's ``mjx.step`` lowers to 65 scatters, and all their indices are
known when it is traced. Two sources hold 52 of them:

- ``scan.body_tree`` sums child bodies into their parents with ``jax.ops.segment_sum`` (the
  backward passes of the kinematic tree): :func:`fixed_segment_sum` computes each parent's sum
  as one gather per child slot and a chain of adds instead (32 scatters);
- ``math.axis_angle_to_quat`` builds each hinge's quaternion with ``jp.insert``, which lowers to
  a scatter: a concatenate gives the same numbers (20 scatters).

Of the 13 scatters left, 6 are marked ``unique_indices`` by JAX itself (an integer or a slice).
Of the other 7, five index with numpy arrays (the three sensor stages' addresses, the pyramid's
force rows, the mass matrix's sparsity mask), a transmission writes one traced position, and
the contact forces are added into their bodies at traced, repeated rows. While the block's
thread traces, :func:`_scatter_update` marks a scatter ``unique_indices`` where its positions
are distinct or it writes one position (the same numbers, and a scatter that XLA need not make
deterministic), and sums the updates of an ``add`` at repeated rows as a masked sum. So no
scatter of the step is left for XLA to rewrite.

:func:`use` swaps both in for the duration of a ``with`` block, as ``mjx_collision.use`` does
for the collider: MJX looks them up while a step is traced, so trace inside the block; a
compiled program keeps them. The sums' order changes, so the results differ from MJX's own by
round-off (docs/design/physics.md §6 for the speed and the agreement with MuJoCo C).
"""

from __future__ import annotations

import contextlib
import functools
import threading

import jax
import jax.numpy as jp
import numpy as np
try:
    from jax._src.ops import scatter as jax_scatter  # private: the .at[] updates' common path
except ImportError:  # another jax layout: its scatters stay as they are (the gathers above still apply)
    jax_scatter = None
from mujoco.mjx._src import math, scan

from foothold import mjx_collision

# sha256 (16 hex digits, mjx_collision.fingerprint's digest) of the MJX source this module
# replaces pieces of: checked before every use, so a changed MJX is named instead of mistraced
AUDITED_FINGERPRINT = {
    "scan.body_tree": "661e34690f0a769b",
    "math.axis_angle_to_quat": "8b4c6664f2528351",
}

_AUDITED_MODULES = {"scan": scan, "math": math}  # the names AUDITED_FINGERPRINT uses

_LOCK = threading.RLock()  # one patching block at a time: the patched names are module globals


def fixed_segment_sum(x, segment_ids, num_segments: int, **unused):
    """``jax.ops.segment_sum(x, segment_ids, num_segments)`` for static (numpy) ``segment_ids``,
    by gathers and adds in a fixed order, without a scatter. Ids outside ``[0, num_segments)``
    are dropped, as ``segment_sum`` drops them."""
    if unused or not isinstance(segment_ids, np.ndarray):  # a traced id array or another option
        return jax.ops.segment_sum(x, segment_ids, num_segments, **unused)
    ids = np.asarray(segment_ids).ravel()
    rows = [np.flatnonzero(ids == k) for k in range(num_segments)]
    width = max([len(r) for r in rows] + [1])
    table = np.full((num_segments, width), x.shape[0], np.int32)  # x.shape[0]: a row of zeros
    for k, r in enumerate(rows):
        table[k, :len(r)] = r
    padded = jp.concatenate([x, jp.zeros((1,) + x.shape[1:], x.dtype)])
    out = padded[table[:, 0]]
    for j in range(1, width):
        out = out + padded[table[:, j]]
    return out


def _static_positions(idx, shape) -> np.ndarray | None:
    """The flat positions of the elements ``x[idx]`` selects, where ``idx`` holds no JAX array
    (numpy arrays, integers, slices, None, Ellipsis); None where it does or numpy refuses it."""
    parts = idx if isinstance(idx, tuple) else (idx,)
    for p in parts:
        bounds = (p.start, p.stop, p.step) if isinstance(p, slice) else (p,)
        if any(isinstance(b, jax.Array) for b in bounds):  # a tracer is a jax.Array too
            return None
    try:
        return np.arange(int(np.prod(shape)), dtype=np.int64).reshape(shape)[idx]
    except (IndexError, TypeError, ValueError):
        return None


_ORIGINAL_SCATTER_UPDATE = getattr(jax_scatter, "_scatter_update", None)
_OWNER: list[int] = []  # the thread inside the block: other threads trace jax's own scatters


def _scatter_update(x, idx, y, scatter_op, indices_are_sorted, unique_indices, *args, **kwargs):
    """``jax._src.ops.scatter._scatter_update`` (every ``.at[idx].set/add/mul/...``), with the
    scatter marked ``unique_indices`` where a numpy index's positions are distinct or an index of
    the leading axis has one element, and an ``add`` at repeated rows of the leading axis done as
    a masked sum. Other threads, other indices and other options go to JAX's own."""
    jax_s_own = functools.partial(_ORIGINAL_SCATTER_UPDATE, x, idx, y, scatter_op, indices_are_sorted)
    if unique_indices or not _OWNER or _OWNER[-1] != threading.get_ident():
        return jax_s_own(unique_indices, *args, **kwargs)
    shape = np.shape(x)
    positions = _static_positions(idx, shape)
    if positions is not None and (positions.size == 0 or np.unique(positions).size == positions.size):
        return jax_s_own(positions.size > 0, *args, **kwargs)  # distinct positions, or none at all
    rows = (isinstance(idx, (np.ndarray, jax.Array)) and idx.ndim == 1 and len(shape) >= 1
            and jp.issubdtype(idx.dtype, jp.integer))  # an index of the leading axis
    if rows and idx.size == 1:
        return jax_s_own(True, *args, **kwargs)  # one position
    plain = (not args and set(kwargs) <= {"mode", "out_sharding", "normalize_indices"} and kwargs.get("mode") is None
             and kwargs.get("out_sharding") is None and kwargs.get("normalize_indices", True) is True)
    if rows and plain and scatter_op is jax.lax.scatter_add and jp.result_type(x, y) == jp.result_type(x):
        # each row's sum over a one-hot mask, a reduction instead of a scatter (ids out of range dropped)
        x, idx = jp.asarray(x), jp.asarray(idx)
        updates = jp.broadcast_to(jp.asarray(y, x.dtype), (idx.size,) + shape[1:])
        ids = jp.where(idx < 0, idx + shape[0], idx)
        hit = (ids[None, :] == jp.arange(shape[0])[:, None]).reshape((shape[0], idx.size) + (1,) * (len(shape) - 1))
        return x + jp.sum(jp.where(hit, updates[None], jp.zeros((), x.dtype)), axis=1)
    return jax_s_own(False, *args, **kwargs)


def axis_angle_to_quat(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """``math.axis_angle_to_quat`` with a concatenate instead of ``jp.insert``."""
    s, c = jp.sin(angle * 0.5), jp.cos(angle * 0.5)
    return jp.concatenate([c[None], axis * s])


class _Ops:  # jax.ops as scan.py sees it inside the block: segment_sum by gathers
    segment_sum = staticmethod(fixed_segment_sum)

    def __getattr__(self, name):
        return getattr(jax.ops, name)


class _Jax:  # the name ``jax`` in scan.py inside the block: jax itself but for ops.segment_sum
    ops = _Ops()

    def __getattr__(self, name):
        return getattr(jax, name)


def fingerprint() -> dict[str, str]:
    """The digests of AUDITED_FINGERPRINT's functions as found in the installed mujoco-mjx."""
    return mjx_collision.fingerprint(AUDITED_FINGERPRINT, _AUDITED_MODULES)


_CHECKED: list[bool] = []  # one successful check per process, before anything is patched


def check_mjx() -> None:
    """Raises ``mjx_collision.MJXChangedError`` naming each replaced MJX function whose source
    is not the audited one."""
    mjx_collision.audit(
        _CHECKED, AUDITED_FINGERPRINT, _AUDITED_MODULES, "foothold.mjx_gathers replaces the tree sums and quaternions",
        "Check that scan.body_tree still sums children into parents with jax.ops.segment_sum of static ids "
        "and that axis_angle_to_quat still returns (cos, axis sin) of the half angle")


@contextlib.contextmanager
def use(enabled: bool = True):
    """Inside the block (with ``enabled``), MJX's tree sums and hinge quaternions are traced
    as gathers and a concatenate; the names are restored when it ends, also on an error."""
    if not enabled:
        yield
        return
    check_mjx()
    with _LOCK:
        before = scan.jax, math.axis_angle_to_quat, getattr(jax_scatter, "_scatter_update", None)
        scan.jax, math.axis_angle_to_quat = _Jax(), axis_angle_to_quat
        if before[2] is not None:
            jax_scatter._scatter_update = _scatter_update
        _OWNER.append(threading.get_ident())
        try:
            yield
        finally:
            _OWNER.pop()
            scan.jax, math.axis_angle_to_quat = before[:2]
            if before[2] is not None:
                jax_scatter._scatter_update = before[2]
