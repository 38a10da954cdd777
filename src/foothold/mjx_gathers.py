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

:func:`use` swaps both in for the duration of a ``with`` block, as ``mjx_collision.use`` does
for the collider: MJX looks them up while a step is traced, so trace inside the block; a
compiled program keeps them. The sums' order changes, so the results differ from MJX's own by
round-off (docs/design/physics.md §6 for the speed and the agreement with MuJoCo C).
"""

from __future__ import annotations

import contextlib
import threading

import jax
import jax.numpy as jp
import numpy as np
from mujoco.mjx._src import math, scan

from foothold import mjx_collision

# sha256 (16 hex digits, mjx_collision.fingerprint's digest) of the MJX source this module
# replaces pieces of: checked before every use, so a changed MJX is named instead of mistraced
AUDITED_FINGERPRINT = {
    "scan.body_tree": "661e34690f0a769b",
    "math.axis_angle_to_quat": "8b4c6664f2528351",
}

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
    return mjx_collision.fingerprint(AUDITED_FINGERPRINT, {"scan": scan, "math": math})


_CHECKED: list[bool] = []  # one successful check per process, before anything is patched


def check_mjx() -> None:
    """Raises ``mjx_collision.MJXChangedError`` naming each replaced MJX function whose source
    is not the audited one."""
    if _CHECKED:
        return
    found = fingerprint()
    changed = sorted(name for name, digest in AUDITED_FINGERPRINT.items() if found[name] != digest)
    if changed:
        raise mjx_collision.MJXChangedError(
            "foothold.mjx_gathers replaces parts of mujoco-mjx " + mjx_collision.AUDITED_MJX + " that changed: "
            + ", ".join(f"{n} ({found[n]})" for n in changed) + ". Check that scan.body_tree still sums "
            "children into parents with jax.ops.segment_sum of static ids and that axis_angle_to_quat "
            "still returns (cos, axis sin) of the half angle, then update AUDITED_FINGERPRINT.")
    _CHECKED.append(True)


@contextlib.contextmanager
def use(enabled: bool = True):
    """Inside the block (with ``enabled``), MJX's tree sums and hinge quaternions are traced
    as gathers and a concatenate; the names are restored when it ends, also on an error."""
    if not enabled:
        yield
        return
    check_mjx()
    with _LOCK:
        before = scan.jax, math.axis_angle_to_quat
        scan.jax, math.axis_angle_to_quat = _Jax(), axis_angle_to_quat
        try:
            yield
        finally:
            scan.jax, math.axis_angle_to_quat = before
