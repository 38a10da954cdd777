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

:func:`install` replaces MJX's (HFIELD, SPHERE) entry by :func:`hfield_sphere`, which is MJX's
own function with one change: the centre is inside the prism exactly when it lies behind every
face plane (the separating-axis test MJX already computes, without the radius). Everything else
(sub-grid of prisms, manifold of four points, the top-normal rule for normals that face down) is
MJX's, so speed and the other contact cases are unchanged. Only the sphere pair is replaced:
the robot's feet are the only geoms that touch the terrain.
"""

from __future__ import annotations

import jax
import jax.numpy as jp
from mujoco.mjx._src import collision_convex, collision_driver, math
from mujoco.mjx._src.types import GeomType

AUDITED_MJX = "3.17.0"  # the mujoco-mjx release whose _sphere_convex this module corrects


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


def _make_hfield_sphere(ncon: int):
    @collision_convex.collider(ncon=ncon)
    def hfield_sphere(h, s, subgrid_size):
        """MJX's ``hfield_sphere`` over :func:`_sphere_prism`. ``ncon`` 4: MJX's own manifold
        of four points among the prism contacts within 1 mm of the deepest; 2: the deepest and,
        of those within 1 mm of it, the one farthest from it (a foot in a groove or against a
        step keeps both walls)."""
        rbound = jp.max(s.size)
        dist, pos, n = collision_convex._hfield_collision(_sphere_prism, h, s, rbound, subgrid_size)

        n_mean = jp.mean(n, axis=0)
        mask = dist < jp.minimum(0, dist.min() + 1e-3)
        if ncon == 4:
            idx = collision_convex._manifold_points(pos, mask, n_mean)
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

    return hfield_sphere


# Contacts per sphere-hfield pair -> collider. 4 is MJX's count; 2 halves the contact rows of the
# constraint problem (docs/design/physics.md §6).
COLLIDERS = {4: _make_hfield_sphere(4), 2: _make_hfield_sphere(2)}
hfield_sphere = COLLIDERS[4]


def install(contacts: int = 4) -> None:
    """Routes MJX's sphere-height-field pairs to the corrected collider with ``contacts`` points
    per pair (idempotent).

    MJX reads the table while tracing a step: call it inside the function being traced (or just
    before tracing it); functions traced earlier keep the collider they were traced with.
    Refuses an MJX release other than the audited one, whose private functions may differ.
    """
    if contacts not in COLLIDERS:
        raise ValueError(f"contacts per foot must be one of {sorted(COLLIDERS)}, got {contacts}")
    from importlib.metadata import version

    found = version("mujoco-mjx")
    if found != AUDITED_MJX:
        raise RuntimeError(
            f"foothold.mjx_collision corrects mujoco-mjx {AUDITED_MJX}; found {found}. "
            "Check whether collision_convex._sphere_convex still assumes a centred body, "
            "then update AUDITED_MJX.")
    collision_driver._COLLISION_FUNC[(GeomType.HFIELD, GeomType.SPHERE)] = COLLIDERS[contacts]


def installed(contacts: int = 4) -> bool:
    return collision_driver._COLLISION_FUNC.get((GeomType.HFIELD, GeomType.SPHERE)) is COLLIDERS[contacts]
