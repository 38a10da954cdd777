"""The ground a sphere foot stands on: the surface its centre can reach (SPEC §4).

A grid map has 5 mm cells; the robot's foot is a sphere of radius r = 8 mm. A foot sent to the
bottom of a 4 cm-wide bowl or to the cell at the base of a wall cannot reach that cell: it comes
to rest on the flanks or the wall, and a sample labelled with the cell's own K1..K3 would carry
the wall's slippage under the hole's features. What the foot stands on is the *foot surface*

    S(x) = C(x) - r,    C(x) = lowest height of a sphere centre above x that does not enter the
                               terrain = max over terrain points p within r of x of
                               p_z + sqrt(r² - |p_xy - x|²)

(the terrain eroded by the foot, seen from above: the locus of the sphere's lowest point). A foot
sent to cell x with its centre at C(x) touches the terrain, and :func:`foot_surface` gives S at
every cell centre. Features computed on S describe what the foot touches (a wall next to a
cell shows in that cell's K1..K3); on flat ground and on slopes S equals the terrain.

The terrain between cell centres is MuJoCo's height-field surface: each square of four cell
centres split into two triangles along the diagonal from (row, col) to (row + 1, col + 1), the
split of MuJoCo C and MJX. C(x) is exact for it: over each triangle within reach, the maximum of
plane height + sqrt(r² - d²) is either the interior stationary point (plane height at x +
r sqrt(1 + |∇z|²)) or lies on one of its edges (a one-dimensional concave maximum in closed
form); the disc's rim never holds it. Border: edge (replicate) padding, as the feature maps.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from foothold import robot
from foothold.terrain import validate_cell, validate_heights


def _edge_max(p0, a, b, radius):
    """max over the segment a-b (3-D points, (..., 3)) within ``radius`` of the xy point p0 of
    z + sqrt(r² - d²); -inf where the segment does not come that close."""
    u = a[..., :2] - p0
    e = b[..., :2] - a[..., :2]
    length_sq = jnp.maximum(jnp.sum(e * e, axis=-1), 1e-20)
    length = jnp.sqrt(length_sq)
    t0 = -jnp.sum(u * e, axis=-1) / length_sq  # closest approach of the segment's line to p0
    perp_sq = jnp.sum(u * u, axis=-1) - length_sq * t0 * t0
    half_sq = radius * radius - perp_sq
    half = jnp.sqrt(jnp.maximum(half_sq, 0.0))  # half-chord of the disc along the line, m
    slope = (b[..., 2] - a[..., 2]) / length
    t_star = t0 + half * slope / jnp.sqrt(1.0 + slope * slope) / length
    lo = jnp.maximum(0.0, t0 - half / length)
    hi = jnp.minimum(1.0, t0 + half / length)
    t = jnp.clip(t_star, lo, hi)
    d = u + t[..., None] * e
    value = a[..., 2] + t * (b[..., 2] - a[..., 2]) + jnp.sqrt(
        jnp.maximum(radius * radius - jnp.sum(d * d, axis=-1), 0.0))
    return jnp.where((half_sq >= 0) & (lo <= hi), value, -jnp.inf)


def _triangle_max(p0, a, b, c, radius):
    """max over triangle (a, b, c) within ``radius`` of p0 (xy) of z + sqrt(r² - d²)."""
    ab, ac = b - a, c - a
    normal = jnp.cross(ab, ac)
    nz = jnp.where(jnp.abs(normal[..., 2]) > 1e-20, normal[..., 2], 1e-20)
    grad = -normal[..., :2] / nz[..., None]  # plane z = a_z + grad . (p - a_xy)
    lift = jnp.sqrt(1.0 + jnp.sum(grad * grad, axis=-1))
    p_star = p0 + radius * grad / lift[..., None]  # where the plane is tangent to the sphere
    # barycentric coordinates of p_star in the triangle's xy projection
    v2 = p_star - a[..., :2]
    den = ab[..., 0] * ac[..., 1] - ac[..., 0] * ab[..., 1]
    den = jnp.where(jnp.abs(den) > 1e-20, den, 1e-20)
    v = (v2[..., 0] * ac[..., 1] - ac[..., 0] * v2[..., 1]) / den
    w = (ab[..., 0] * v2[..., 1] - v2[..., 0] * ab[..., 1]) / den
    inside = (v >= 0) & (w >= 0) & (v + w <= 1)
    plane_at_p0 = a[..., 2] + jnp.sum(grad * (p0 - a[..., :2]), axis=-1)
    interior = jnp.where(inside, plane_at_p0 + radius * lift, -jnp.inf)
    edges = jnp.maximum(jnp.maximum(_edge_max(p0, a, b, radius), _edge_max(p0, b, c, radius)),
                        _edge_max(p0, c, a, radius))
    return jnp.maximum(interior, edges)


def _reach(cell: float, radius: float) -> int:
    return max(1, math.ceil(radius / cell))


@functools.partial(jax.jit, static_argnames="reach")
def _centre_heights_at(z: jax.Array, cell: jax.Array, radius: jax.Array, rc: jax.Array,
                       reach: int) -> jax.Array:
    """C at cells ``rc (..., 2)`` of grid z: the maximum over the triangles of the squares
    within ``reach`` cells, in cell units (xy of the cell centre = 0, heights / cell)."""
    rows, cols = z.shape
    pad = reach + 1
    zp = jnp.pad(z / cell, pad, mode="edge")
    r = jnp.clip(rc[..., 0], 0, rows - 1) + pad
    c = jnp.clip(rc[..., 1], 0, cols - 1) + pad
    # lower-left corners (dr, dc) of the squares within reach of the disc, as a leading axis
    corners = np.array([(dr, dc) for dr in range(-reach, reach) for dc in range(-reach, reach)])
    extra = (1,) * r.ndim

    def vertex(i, j):
        dr = jnp.asarray(corners[:, 0] + i).reshape((-1,) + extra)
        dc = jnp.asarray(corners[:, 1] + j).reshape((-1,) + extra)
        height = zp[r[None] + dr, c[None] + dc]  # (squares, ...)
        xy = jnp.broadcast_to(jnp.stack([dc, dr], axis=-1).astype(z.dtype), height.shape + (2,))
        return jnp.concatenate([xy, height[..., None]], axis=-1)

    p00, p01, p10, p11 = vertex(0, 0), vertex(0, 1), vertex(1, 0), vertex(1, 1)
    p0 = jnp.zeros(p00.shape[:-1] + (2,), z.dtype)  # the cell centre is the origin
    rho = radius / cell
    # MuJoCo's split along (row, col) -> (row + 1, col + 1)
    best = jnp.maximum(_triangle_max(p0, p00, p11, p10, rho), _triangle_max(p0, p00, p01, p11, rho))
    return jnp.max(best, axis=0) * cell


def centre_heights(z, cell: float, radius: float = robot.FOOT_RADIUS) -> jax.Array:
    """C(x) (z's shape, m): the lowest height of the centre of a sphere of ``radius`` above
    each cell centre that keeps it out of the terrain (resting on it). Jitted."""
    z = validate_heights(z, min_size=1)
    cell = validate_cell(cell)
    if not (np.isfinite(radius) and 0 < radius <= 0.05):
        raise ValueError(f"foot radius must be in (0, 0.05] m, got {radius}")
    rc = np.stack(np.meshgrid(np.arange(z.shape[0]), np.arange(z.shape[1]), indexing="ij"), axis=-1)
    return centre_heights_at(z, cell, rc, radius)


def centre_heights_at(z, cell: float, rc, radius: float = robot.FOOT_RADIUS) -> jax.Array:
    """C at the cells ``rc`` (..., 2) = (row, col) of grid z (shape rc.shape[:-1], m): the same
    per-cell maximum as :func:`centre_heights`, for a few cells of a large grid (cells off the
    grid are clipped onto it). Traceable: no checks on traced inputs."""
    return _centre_heights_at(jnp.asarray(z, jnp.float32), jnp.float32(cell),
                              jnp.float32(radius), jnp.asarray(rc, jnp.int32), _reach(cell, radius))


def foot_surface(z, cell: float, radius: float = robot.FOOT_RADIUS) -> jax.Array:
    """S = C - r (z's shape, m): the height of the lowest point of a sphere foot resting above
    each cell; equals z on flat ground and planes, lies above it in holes, grooves and at the
    base of walls, and rounds off tips and edges."""
    return centre_heights(z, cell, radius) - jnp.float32(radius)
