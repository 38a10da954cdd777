"""A corrected sphere-height-field collider for MJX-JAX (mujoco-mjx 3.17).

MJX collides a sphere with a height field prism by prism (``collision_convex._hfield_collision``)
through ``_sphere_convex``. That function decides whether the sphere centre lies inside the convex
body with ``dot(pt, pt_normal) > 0``: it assumes the body's centroid is at the origin of its frame.
Mesh geoms satisfy that; height-field prisms do not: they are built in the height field's frame,
up to half the world away from its origin. Wherever the closest feature is a steep or side face,
the sign then depends on where the prism lies: a sphere 3.8 mm into a steep face is reported
19.6 mm deep (centre-to-face distance plus radius), and where the closest point lies on an edge
the normal flips into the wall as well (docs/design/physics.md §5). The foot is shot off or into
the step; those were the MJX worlds that fell at a touchdown while MuJoCo C's did not.

:func:`use` replaces MJX's (HFIELD, SPHERE) entry, for the duration of a ``with`` block, by
:func:`hfield_sphere`, which is MJX's
own function with one change: the centre is inside the prism exactly when it lies behind every
face plane (the separating-axis test MJX already computes, without the radius). Everything else
(sub-grid of prisms, manifold of four points, the top-normal rule for normals that face down) is
MJX's, so speed and the other contact cases are unchanged. Only the sphere pair is replaced:
the robot's feet are the only geoms that touch the terrain.
"""

from __future__ import annotations

import contextlib
import threading

import jax
import jax.numpy as jp
from mujoco.mjx._src import collision_convex, collision_driver, math
from mujoco.mjx._src.types import GeomType

AUDITED_MJX = "3.17.0"  # the mujoco-mjx release whose _sphere_convex this module corrects
# Bump whenever a collider's output (contacts, depths, normals) changes for any input: the MJX-JAX
# engine tag of a sweep (foothold.sim.engine) carries it, so data made before refuse to resume.
COLLIDER_VERSION = 1


def _sphere_prism(sphere, convex):
    """``collision_convex._sphere_convex`` with the inside test done by face planes.

    Works in the convex's frame; returns (dist, pos, normal) in the world frame as MJX does.
    """
    faces = convex.face
    normals = convex.face_normal
    sphere_pos = convex.mat.T @ (sphere.pos - convex.pos)

    plane_dist = jax.vmap(lambda f, n: jp.dot(sphere_pos - f[0], n))(faces, normals)
    support = plane_dist - sphere.size[0]
    has_separating_axis = jp.any(support >= 0)
    centre_inside = jp.all(plane_dist <= 0)  # the fix: no assumption on where the body lies

    best_idx = support.argmax()
    face = faces[best_idx]
    face_normal = normals[best_idx]

    pt = collision_convex._project_pt_onto_plane(sphere_pos, face[0], face_normal)
    edge_p0 = jp.roll(face, 1, axis=0)
    edge_p1 = face
    side_normals = jax.vmap(jp.cross, in_axes=[0, None])(edge_p1 - edge_p0, face_normal)
    edge_dist = jax.vmap(lambda plane_pt, plane_norm, pt=pt: (pt - plane_pt).dot(plane_norm))(
        edge_p0, side_normals)
    pt_on_face = jp.all(edge_dist <= 0)

    degenerate_edge = jp.all(side_normals == 0, axis=1)
    behind = edge_dist < 0.0
    edge_dist = jp.where(degenerate_edge | behind, 1e12, edge_dist)
    idx = edge_dist.argmin()
    edge_pt = math.closest_segment_point(edge_p0[idx], edge_p1[idx], pt)
    pt = jp.where(pt_on_face, pt, edge_pt)

    pt_normal, d = math.normalize_with_norm(pt - sphere_pos)
    sign = jp.where(centre_inside, -1, 1)
    n = jp.where(pt_on_face | (d < 1e-6), -face_normal, sign * pt_normal)
    d *= sign

    spt = sphere_pos + n * sphere.size[0]
    dist = jp.where(has_separating_axis, 1.0, d - sphere.size[0])
    pos = (pt + spt) * 0.5
    return dist, convex.mat @ pos + convex.pos, convex.mat @ n


def _prism_candidates(h, s, subgrid_size):
    """MJX's prism-by-prism candidates (``_hfield_collision``) over :func:`_sphere_prism`."""
    return collision_convex._hfield_collision(_sphere_prism, h, s, jp.max(s.size), subgrid_size)


def _select_contacts(h, dist, pos, n, ncon: int):
    """MJX's contact selection of ``hfield_sphere`` over candidate contacts in the height-field
    frame (4: its manifold of four points within 1 mm of the deepest; 2: the deepest and the
    farthest from it within 1 mm, so a foot in a groove or against a step keeps both walls),
    duplicates disabled, then back to the world frame."""
    mask = dist < jp.minimum(0, dist.min() + 1e-3)
    if ncon == 4:
        idx = collision_convex._manifold_points(pos, mask, jp.mean(n, axis=0))
    else:
        deepest = dist.argmin()
        farthest = jp.where(mask, jp.sum((pos - pos[deepest]) ** 2, axis=1), -1.0).argmax()
        idx = jp.array([deepest, farthest])
    dist, pos, n = dist[idx], pos[idx], n[idx]
    unique = jp.tril(idx == idx[:, None]).sum(axis=1) == 1
    dist = jp.where(unique, dist, 1)
    pos = jax.vmap(lambda p: h.mat @ p + h.pos)(pos)
    n = jax.vmap(lambda n: h.mat @ n)(n)
    return dist, pos, jax.vmap(math.make_frame)(n)


# --- a cheaper variant: the sphere against the top triangles only ------------------------------

def _closest_point_on_triangle(p, a, b, c):
    """Closest point to ``p`` on triangle (a, b, c) and whether it lies inside the triangle
    (not on an edge or vertex); Ericson, Real-Time Collision Detection, 5.1.5, branch-free."""
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c
    d1, d2 = ab @ ap, ac @ ap
    d3, d4 = ab @ bp, ac @ bp
    d5, d6 = ab @ cp, ac @ cp
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    def safe(num, den):
        return num / jp.where(jp.abs(den) > 1e-12, den, 1.0)

    denom = va + vb + vc
    inside_pt = a + ab * safe(vb, denom) + ac * safe(vc, denom)
    bc_pt = b + (c - b) * safe(d4 - d3, (d4 - d3) + (d5 - d6))
    ac_pt = a + ac * safe(d2, d2 - d6)
    ab_pt = a + ab * safe(d1, d1 - d3)
    # Ericson's regions in order of precedence, applied last to first
    pt, inside = inside_pt, jp.bool_(True)
    for cond, q in (((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), bc_pt),
                    ((vb <= 0) & (d2 >= 0) & (d6 <= 0), ac_pt),
                    ((d6 >= 0) & (d5 <= d6), c),
                    ((vc <= 0) & (d1 >= 0) & (d3 <= 0), ab_pt),
                    ((d3 >= 0) & (d4 <= d3), b),
                    ((d1 <= 0) & (d2 <= 0), a)):
        pt = jp.where(cond, q, pt)
        inside = inside & ~cond
    return pt, inside


def _sphere_surface(h, s, subgrid_size):
    """Sphere against the two top triangles of every cell of MJX's sub-grid (height-field
    frame). The height field's surface is the union of these triangles, so the closest point
    on them is the closest surface point; the prism sides MJX and MuJoCo C also test are
    inside the terrain except at its border. Returns (dist, pos, normal) per triangle,
    normal from the terrain to the sphere."""
    centre = h.mat.T @ (s.pos - h.pos)
    radius = s.size[0]
    dx = 2.0 * h.size[0] / (h.ncol - 1)
    dy = 2.0 * h.size[1] / (h.nrow - 1)
    cmin = jp.floor((centre[0] - radius + h.size[0]) / dx)
    cmin = jp.clip(cmin, -(h.ncol - 1), h.ncol - 1).astype(int)
    rmin = jp.floor((centre[1] - radius + h.size[1]) / dy)
    rmin = jp.clip(rmin, -(h.nrow - 1), h.nrow - 1).astype(int)
    rs = jp.repeat(jp.arange(subgrid_size[1]), subgrid_size[0])
    cs = jp.tile(jp.arange(subgrid_size[0]), subgrid_size[1])

    def vertex(ci, ri):
        return jp.array([dx * ci - h.size[0], dy * ri - h.size[1], h.data[ci, ri] * h.size[2]])

    @jax.vmap
    def cell(r, c):
        ri = jp.clip(rmin + r, 0, h.nrow - 2)
        ci = jp.clip(cmin + c, 0, h.ncol - 2)
        p1, p2 = vertex(ci, ri), vertex(ci + 1, ri + 1)
        # MJX's split of a cell: (p1, p2, (ci, ri + 1)) and (p1, (ci + 1, ri), p2)
        return jp.stack([jp.stack([p1, p2, vertex(ci, ri + 1)]), jp.stack([p1, vertex(ci + 1, ri), p2])])

    tri = cell(rs, cs).reshape(-1, 3, 3)

    @jax.vmap
    def closest(t):
        a, b, c = t
        n_tri = jp.cross(b - a, c - a)
        n_tri = n_tri * jp.sign(n_tri[2]) / jp.maximum(jp.linalg.norm(n_tri), 1e-12)  # upward
        pt, _ = _closest_point_on_triangle(centre, a, b, c)
        # the centre lies under the surface where it is below the triangle straight over or under it
        u, v, w = _barycentric_xy(centre[:2], a[:2], b[:2], c[:2])
        over = (u >= 0) & (v >= 0) & (w >= 0)
        under = over & (centre[2] < u * a[2] + v * b[2] + w * c[2])
        return pt, n_tri, under

    pt, n_tri, under = closest(tri)
    under = jp.any(under)  # the terrain is a height function: one test decides for every triangle
    n, d = jax.vmap(math.normalize_with_norm)(centre - pt)
    d_near = d.min()
    # centre above the surface: each triangle's own gap and the direction from it to the centre
    # (its normal where that direction is degenerate or points down). Under it: the way out is
    # to the nearest surface point, depth d_near + radius; farther triangles rank as shallower.
    n_above = jp.where(((d < 1e-6) | (n[:, 2] < 1e-6))[:, None], n_tri, n)
    n_under = jp.where((d < 1e-6)[:, None], n_tri, -n)
    n = jp.where(under, n_under, n_above)
    dist = jp.where(under, d - 2.0 * d_near, d) - radius
    pos = 0.5 * (pt + centre - n * radius)
    return dist, pos, n


def _barycentric_xy(p, a, b, c):
    """Barycentric coordinates of the 2-D point ``p`` in triangle (a, b, c)."""
    v0, v1, v2 = b - a, c - a, p - a
    den = v0[0] * v1[1] - v1[0] * v0[1]
    den = jp.where(jp.abs(den) > 1e-12, den, 1e-12)
    v = (v2[0] * v1[1] - v1[0] * v2[1]) / den
    w = (v0[0] * v2[1] - v2[0] * v0[1]) / den
    return 1.0 - v - w, v, w


def _make_collider(candidates, ncon: int):
    """An MJX (HFIELD, SPHERE) collider: ``candidates`` (dist, pos, normal per prism or triangle,
    height-field frame) reduced to ``ncon`` contacts by :func:`_select_contacts`."""
    @collision_convex.collider(ncon=ncon)
    def hfield_sphere(h, s, subgrid_size):
        return _select_contacts(h, *candidates(h, s, subgrid_size), ncon)

    return hfield_sphere


# collider name -> contacts per sphere-hfield pair -> collider. "prisms": MJX's test with the
# inside fix; "surface": the top triangles only. 4 contacts is MJX's count; 2 halves the contact
# rows of the constraint problem (docs/design/physics.md §6).
_TABLES = {name: {ncon: _make_collider(candidates, ncon) for ncon in (4, 2)}
           for name, candidates in (("prisms", _prism_candidates), ("surface", _sphere_surface))}
COLLIDERS = _TABLES["prisms"]
hfield_sphere = COLLIDERS[4]


# --- using the collider: a scoped table entry, guarded by a fingerprint of MJX --------------

# The sphere-height-field entry of MJX's private collision table that the colliders above replace.
KEY = (GeomType.HFIELD, GeomType.SPHERE)

# MJX's private functions this module copies, calls or feeds (name -> sha256 of the source,
# first 16 hex digits, as read from mujoco-mjx AUDITED_MJX). collision_driver.collision and
# make_condim read the table and size each pair's contacts by the collider's ncon.
AUDITED_FINGERPRINT = {
    "collision_convex._sphere_convex": "f80e7a12224f88b8",
    "collision_convex._hfield_collision": "b8c35847bd071a06",
    "collision_convex._project_pt_onto_plane": "2d1f536f9e37a06c",
    "collision_convex._manifold_points": "a862e6df89f11439",
    "collision_convex.collider": "cd18cef6d842ca90",
    "collision_convex.hfield_sphere": "32e4b584fe8393e0",
    "collision_driver.collision": "7575d7a2465e5510",
    "collision_driver.make_condim": "49eb13781963c425",
    "math.closest_segment_point": "5698e49efdf8f49a",
    "math.normalize_with_norm": "43e9fd4e92e46580",
    "math.make_frame": "931c8cf50e9edb2b",
}


class MJXChangedError(RuntimeError):
    """The installed mujoco-mjx is not the one this module was audited against: its release or
    the source of a private function the colliders rely on differs."""


def fingerprint(names=None, modules=None) -> dict[str, str]:
    """sha256 (16 hex digits) of the source of each function named in ``names`` (default
    AUDITED_FINGERPRINT: ``module.function`` of ``mujoco.mjx._src``), as found in the installed
    mujoco-mjx; ``modules`` maps the module names used to the modules."""
    import hashlib
    import inspect

    modules = modules or {"collision_convex": collision_convex, "collision_driver": collision_driver, "math": math}
    found = {}
    for name in AUDITED_FINGERPRINT if names is None else names:
        module, _, attr = name.partition(".")
        fn = getattr(modules[module], attr, None)
        if fn is None:
            found[name] = "missing"
            continue
        # a function wrapped by collision_convex.collider: the wrapped one (no functools.wraps there)
        fn = inspect.getclosurevars(fn).nonlocals.get("collision_fn", fn) if inspect.isfunction(fn) else fn
        try:
            source = inspect.getsource(fn)
        except (OSError, TypeError):
            found[name] = "no source"
            continue
        found[name] = hashlib.sha256(source.encode()).hexdigest()[:16]
    return found


_CHECKED: list[bool] = []  # one successful check per process


def changed(audited: dict[str, str], modules: dict | None = None) -> list[str]:
    """``"module.function (digest)"`` for each function of ``audited`` (name: audited digest)
    whose source in the installed mujoco-mjx is not the audited one; ``modules`` as for
    :func:`fingerprint`."""
    found = fingerprint(audited, modules)
    return [f"{name} ({found[name]})" for name in sorted(audited) if found[name] != audited[name]]


def audit(checked: list, audited: dict[str, str], modules: dict, replaces: str, advice: str) -> None:
    """The check of a module that swaps parts of MJX (``mjx_gathers``, ``mjx_tree``,
    ``mjx_linesearch``): raises :class:`MJXChangedError` naming each function of ``audited``
    whose installed source is not the audited one, saying what the module ``replaces`` and
    ``advice`` on what to check before updating its fingerprint. Runs once per process: a
    successful check is appended to ``checked`` (the module's own list)."""
    if checked:
        return
    moved = changed(audited, modules)
    if moved:
        raise MJXChangedError(f"{replaces} of mujoco-mjx {AUDITED_MJX}, in functions that changed: "
                              + ", ".join(moved) + f". {advice}, then update AUDITED_FINGERPRINT.")
    checked.append(True)


_XLA_OFF_GPU: list[bool] = []  # one entry per xla_off_gpu block in force (process-wide)


@contextlib.contextmanager
def xla_off_gpu():
    """Inside the block (in every thread), :func:`kernel_form` resolves ``"auto"`` off a GPU to
    the kernel swaps' XLA forms instead of MJX's own: how their arithmetic is checked on a CPU
    through a sweep's own path (``benchmarks/swap_agreement.py``). Trace inside the block."""
    _XLA_OFF_GPU.append(True)
    try:
        yield
    finally:
        _XLA_OFF_GPU.pop()


def kernel_form(form: str, forms: tuple[str, ...]) -> str | None:
    """The form a kernel swap (``mjx_linesearch``, ``mjx_newton``) traces with: ``form`` itself,
    or for ``"auto"`` the Pallas kernel on a GPU and None (MJX's own) elsewhere (the XLA form
    inside :func:`xla_off_gpu`); ValueError for a form not in ``forms``."""
    if form not in forms:
        raise ValueError(f"form must be one of {forms}, got {form!r}")
    if form == "auto":
        if jax.default_backend() == "gpu":
            return "pallas"
        return "xla" if _XLA_OFF_GPU else None
    return form


@contextlib.contextmanager
def swapped(module, name: str, replacement, lock, active: list, entry):
    """Inside the block, ``module.name`` is ``replacement`` and ``(thread, *entry)`` is the last
    of ``active`` (the swap's record of the block in force, with the block's thread: what
    :func:`in_force` reads); both are undone when it ends, also on an error. ``lock`` (the
    swap's) holds one block at a time: the name is a module global."""
    with lock:
        before = getattr(module, name)
        setattr(module, name, replacement)
        active.append((threading.get_ident(), *entry))
        try:
            yield
        finally:
            active.pop()
            setattr(module, name, before)


def in_force(active: list):
    """What a kernel swap's block in force in this thread recorded (the ``entry`` that
    :func:`swapped` put last in ``active``), or None outside its blocks and in other threads."""
    if not active or active[-1][0] != threading.get_ident():
        return None
    return active[-1][1:]


def check_mjx() -> None:
    """Raises :class:`MJXChangedError` unless the installed mujoco-mjx is AUDITED_MJX with the
    audited source of every private function the colliders rely on (and MJX's own table entry
    for sphere-height-field pairs), naming each one that changed."""
    if _CHECKED:
        return
    from importlib.metadata import version

    problems = []
    release = version("mujoco-mjx")
    if release != AUDITED_MJX:
        problems.append(f"release {release} (audited: {AUDITED_MJX})")
    if KEY not in collision_driver._COLLISION_FUNC:
        problems.append("collision_driver._COLLISION_FUNC has no (HFIELD, SPHERE) entry")
    moved = changed(AUDITED_FINGERPRINT)
    if moved:
        problems.append("changed since the audit: " + ", ".join(moved))
    if problems:
        raise MJXChangedError(
            "foothold.mjx_collision corrects mujoco-mjx " + AUDITED_MJX + "; the installed one differs: "
            + "; ".join(problems) + ". Check whether collision_convex._sphere_convex still assumes a "
            "centred body and whether the functions named still do what this module expects, then "
            "update AUDITED_MJX, AUDITED_FINGERPRINT (foothold.mjx_collision.fingerprint()) and, if "
            "the colliders' output changes, COLLIDER_VERSION.")
    _CHECKED.append(True)


def collider_function(contacts: int = 4, collider: str = "prisms"):
    """The MJX (HFIELD, SPHERE) collider with ``contacts`` points per pair: ``collider``
    "prisms" is MJX's prism-by-prism test with the inside fix, "surface" the sphere against the
    top triangles only (:func:`_sphere_surface`)."""
    if contacts not in COLLIDERS:
        raise ValueError(f"contacts per foot must be one of {sorted(COLLIDERS)}, got {contacts}")
    if collider not in _TABLES:
        raise ValueError(f"collider must be one of {sorted(_TABLES)}, got {collider!r}")
    return _TABLES[collider][contacts]


@contextlib.contextmanager
def use(contacts: int = 4, collider: str = "prisms"):
    """Routes MJX's sphere-height-field pairs to :func:`collider_function` ``(contacts,
    collider)`` inside the ``with`` block and restores the entry that was there before (MJX's
    own, or an enclosing block's) when it ends, also on an error. Checks MJX first
    (:func:`check_mjx`).

    MJX reads the table while tracing a step: trace inside the block (a jitted function that
    enters it in its body does); functions traced earlier keep the collider they were traced
    with, and a compiled function keeps it after the block.
    """
    fn = collider_function(contacts, collider)
    check_mjx()
    table = collision_driver._COLLISION_FUNC
    previous = table[KEY]
    table[KEY] = fn
    try:
        yield fn
    finally:
        table[KEY] = previous


def active(contacts: int = 4, collider: str = "prisms") -> bool:
    """Whether MJX routes sphere-height-field pairs to that collider right now."""
    return collision_driver._COLLISION_FUNC.get(KEY) is collider_function(contacts, collider)
