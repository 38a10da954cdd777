"""Sliding of sphere feet at their contacts (paper §4's slippage; SPEC §4).

A sphere foot is fixed to its tibia, so it turns as the leg turns. On flat ground a turn of dθ
moves the sphere's centre by about r·dθ while the point in contact stays put: the foot rolls, it
does not slide. The displacement of the centre therefore overstates sliding (by about 0.06 of |f|
in a 4 cm stance trial). What the paper's "how far the foot slid" means for a sphere is the
sliding of the contact: the velocity, relative to the (static) ground, of the sphere's material
point at the contact, tangential to the surface, integrated over time.

With n the contact normal (terrain -> foot centre) the material point at the contact is c − r n,
so its velocity is

    v_point = v_c + ω × (−r n) = v_c − r ω × n,      sliding velocity v_s = v_point − (v_point·n) n

with v_c the centre's velocity and ω the foot body's angular velocity (world frame). The normal is
that of the foot's deepest contact (MuJoCo C: the ``foot_<leg>_contact`` sensor of
``mjcf/ragno.xml``; MJX-JAX: the deepest of the foot's contact slots).

Soft contacts chatter while they slide: a sliding sphere leaves and retakes the ground by
0.2-0.4 mm every few steps, in C and MJX alike (measured: in the stance trials a loaded foot has
no contact in 1-3 isolated steps out of ten as it slides; gaps of more than 10 steps are 0.3 %
of all, real hops). Counting only the steps with a contact would miss most of a sliding foot's
sliding. A foot therefore counts as touching for ``CONTACT_HOLD_S`` after its last contact, with
that contact's normal (:func:`hold_contacts`). :func:`slip_velocity` is the formula; both
engines call it and the hold, MuJoCo C over recorded sensors on the host, MJX-JAX inside the
jitted rollout.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from foothold import robot

CONTACT_HOLD_S = 0.02  # s a foot counts as touching after its last contact (10 steps at 2 ms)


class FootContacts(NamedTuple):
    """Kinematics and contact of feet at one or more time steps (world frame)."""

    vel: jax.Array  # (..., n, 3) foot centre velocity, m/s
    angvel: jax.Array  # (..., n, 3) angular velocity of the foot's body, rad/s
    normal: jax.Array  # (..., n, 3) unit normal of the deepest contact, terrain -> foot centre
    touching: jax.Array  # (..., n) bool


def slip_velocity(feet: FootContacts, radius: float = robot.FOOT_RADIUS) -> jax.Array:
    """(..., n, 3) sliding velocity of each foot at its contact, m/s (zero when not touching)."""
    n = feet.normal
    v_point = feet.vel - radius * jnp.cross(feet.angvel, n)
    v_slide = v_point - jnp.sum(v_point * n, axis=-1, keepdims=True) * n
    return jnp.where(feet.touching[..., None], v_slide, 0.0)


def hold_steps(dt: float) -> int:
    return max(1, int(round(CONTACT_HOLD_S / dt)))


class Held(NamedTuple):
    """What :func:`hold_contacts` carries from one step to the next, per foot."""

    normal: jax.Array  # (n, 3) normal of the last contact
    since: jax.Array  # (n,) int32, steps since the last contact (large: none yet)


def initial_hold(n: int) -> Held:
    return Held(normal=jnp.tile(jnp.array([0.0, 0.0, 1.0], jnp.float32), (n, 1)),
                since=jnp.full((n,), 1 << 20, jnp.int32))


def hold_contacts(held: Held, found: jax.Array, normal: jax.Array, steps: int) -> tuple[Held, jax.Array, jax.Array]:
    """One step of the contact hold: ``found (n,)`` bool and ``normal (n, 3)`` of this step ->
    (the new carry, whether each foot counts as touching, the normal to use)."""
    since = jnp.where(found, 0, held.since + 1)
    normal = jnp.where(found[:, None], normal, held.normal)
    return Held(normal=normal, since=since), since < steps, normal


def held_series(found: jax.Array, normal: jax.Array, steps: int, held: Held | None = None):
    """The hold over a series: ``found (T, n)``, ``normal (T, n, 3)`` -> touching (T, n),
    normals (T, n, 3) and the carry after the last step (to continue the series later)."""
    def step(held, xs):
        held, touching, n = hold_contacts(held, *xs, steps)
        return held, (touching, n)

    held = initial_hold(found.shape[1]) if held is None else held
    held, (touching, normals) = jax.lax.scan(step, held, (found, normal))
    return touching, normals, held


# --- MuJoCo C: the foot sensors of mjcf/ragno.xml --------------------------------------------

def c_sensor_layout(model, legs=robot.LEGS) -> dict[str, np.ndarray]:
    """Indices into ``sensordata`` of the foot sensors of ``legs`` (those of ``mjcf/ragno.xml``):
    centre ``pos`` (``foot_<leg>``), ``vel`` and ``angvel`` (``foot_<leg>_vel``,
    ``foot_<leg>_angvel``), each (n, 3), and the contact sensor's ``found`` (n,) and ``normal``
    (n, 3) (``foot_<leg>_contact``, deepest contact; its normal points into the terrain)."""
    def rows(name, k=3, skip=0):
        return model.sensor_adr[model.sensor(name).id] + skip + np.arange(k)

    return {"pos": np.array([rows(f"foot_{leg}") for leg in legs]),
            "vel": np.array([rows(f"foot_{leg}_vel") for leg in legs]),
            "angvel": np.array([rows(f"foot_{leg}_angvel") for leg in legs]),
            "found": np.array([rows(f"foot_{leg}_contact", 1)[0] for leg in legs]),
            "normal": np.array([rows(f"foot_{leg}_contact", 3, skip=1) for leg in legs])}


@functools.partial(jax.jit, static_argnames="steps")
def _c_slip(found, normal, vel, angvel, held, steps):
    touching, normals, held = jax.vmap(held_series, in_axes=(0, 0, None, 0))(found, normal, steps, held)
    return slip_velocity(FootContacts(vel=vel, angvel=angvel, normal=normals, touching=touching)), held


@functools.partial(jax.jit, static_argnames=("steps", "columns"))
def _c_slip_span(span, held, steps, columns):
    # the sensors' columns picked inside the call: in numpy, fancy indexing of float64 and the
    # casts took as long as the slip itself (physics.md §6); a gather and a cast are exact
    found, normal, vel, angvel = (span[..., np.array(c)] for c in columns)
    return _c_slip(found > 0, -normal, vel, angvel, held, steps)


def _slip_columns(layout: dict[str, np.ndarray]) -> tuple[int, int, tuple]:
    """The span ``lo:hi`` of sensordata's columns that the slip reads, and the columns of
    ``found``, ``normal``, ``vel`` and ``angvel`` within it (nested tuples: a static argument)."""
    cols = [np.asarray(layout[k]) for k in ("found", "normal", "vel", "angvel")]
    lo, hi = min(int(c.min()) for c in cols), max(int(c.max()) for c in cols) + 1

    def nested(a):
        return tuple(nested(x) for x in a) if a.ndim else int(a)

    return lo, hi, tuple(nested(c - lo) for c in cols)


def c_slip_velocity32(sensordata: np.ndarray, layout: dict[str, np.ndarray], dt: float,
                      held: Held | None = None) -> tuple[np.ndarray, Held]:
    """:func:`c_slip_velocity` as float32, as computed (cast it to float64 exactly where needed)."""
    if sensordata.shape[0] == 1:  # XLA:CPU compiles a batch of one world to other round-off: run it as a pair
        pair = None if held is None else jax.tree_util.tree_map(lambda x: np.repeat(np.asarray(x), 2, axis=0), held)
        out, pair = c_slip_velocity32(np.repeat(sensordata, 2, axis=0), layout, dt, pair)
        return out[:1], jax.tree_util.tree_map(lambda x: x[:1], pair)
    # numpy in, one jitted call: no eager jnp operations per call (a walk makes one call per tick);
    # the columns it reads are cast to float32 in one pass (found is a count of contacts: exact)
    lo, hi, columns = _slip_columns(layout)
    span = np.asarray(sensordata[..., lo:hi], np.float32)
    if held is None:
        start = initial_hold(len(columns[0]))
        held = jax.tree_util.tree_map(lambda x: np.broadcast_to(np.asarray(x), (span.shape[0],) + x.shape), start)
    out, held = _c_slip_span(span, held, hold_steps(dt), columns)
    return np.asarray(out), held


def c_slip_velocity(sensordata: np.ndarray, layout: dict[str, np.ndarray], dt: float,
                    held: Held | None = None) -> tuple[np.ndarray, Held]:
    """(B, T, n, 3) sliding velocities from MuJoCo C sensor data ``(B, T, nsensordata)``, and
    the hold's carry after them: pass it back to continue the same worlds' series. A world's
    bits do not depend on the batch it comes in."""
    out, held = c_slip_velocity32(sensordata, layout, dt, held)
    return np.asarray(out, np.float64), held


# --- MJX-JAX ---------------------------------------------------------------------------------

def mjx_contact_slots(model, mjx_model, impl: str = "jax", legs=robot.LEGS) -> np.ndarray:
    """(n, K_mjx) indices into MJX's contact arrays of the contacts of each foot geom
    ``<leg>_foot`` (MJX's contact layout is fixed by the model: one block of slots per colliding
    geom pair; the feet touch only the terrain)."""
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver

    # the pairs are static, but MJX fills them in only when it collides: trace its collision
    # once with the collider table as it is now (it sets the contacts per pair). Jitted, the
    # geom ids fold to constants in a fraction of a second; run eagerly, the op-by-op dispatch
    # took 7-8 s on the 2-core CPU, in every process that built an MJX sweep or walk
    geom = jax.jit(lambda m: collision_driver.collision(m, mjx.make_data(m, impl=impl))._impl.contact.geom)
    geom = np.asarray(geom(mjx_model))
    slots = []
    for leg in legs:
        rows = np.flatnonzero((geom == model.geom(f"{leg}_foot").id).any(axis=1))
        if rows.size == 0:
            raise ValueError(f"MJX has no contact slot for the {leg} foot")
        slots.append(rows)
    if len({s.size for s in slots}) != 1:
        raise ValueError("MJX gives the feet different numbers of contact slots")
    return np.stack(slots)


def mjx_foot_contacts(mjx_model, data, slots, tibia_bodies, foot_sites):
    """Per foot of an MJX ``Data`` after ``mjx.step`` (kinematics, velocities and contacts of
    that step's start, as MuJoCo C's sensors): centre velocity (n, 3), angular velocity (n, 3),
    whether it has a contact (n,) and the deepest contact's normal (n, 3). The terrain is the
    first geom of every foot pair (MJX's (HFIELD, SPHERE) collider), so the normal points to the
    foot; an unused slot has dist > 0."""
    cvel = data.cvel[tibia_bodies]  # (n, 6): angular, linear at the subtree com of the root
    omega = cvel[:, :3]
    com = data.subtree_com[mjx_model.body_rootid[tibia_bodies]]
    vel = cvel[:, 3:] + jnp.cross(omega, data.site_xpos[foot_sites] - com)
    contacts = data._impl.contact
    dist = contacts.dist[slots]  # (n, K)
    deepest = jnp.argmin(dist, axis=1)
    normal = jnp.take_along_axis(contacts.frame[slots, 0, :], deepest[:, None, None], axis=1)[:, 0]
    return vel, omega, jnp.min(dist, axis=1) < 0, normal
