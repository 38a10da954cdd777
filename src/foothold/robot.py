"""Ragno-like hexapod: geometry constants, leg kinematics (FK/IK, reachability), servo model.

Paper §2: Ragno weighs 2.155 kg, fits a 33 x 30 cm box, walks with its trunk 15-70 mm above the
ground; each leg has three servo-driven joints (P controllers, torque <= 0.9 N·m, speed
<= 4.29 rad/s). SPEC §1 turns this into the model of ``mjcf/ragno.xml``, whose numbers are the
constants below (tests check that the XML and this module agree).

Frames: the trunk frame has x forward, y left, z up, origin at the trunk centre (where the coxa
axes cross the trunk mid-plane). A *foot point* is the centre of the sphere foot (the ``foot_XX``
site); the ground contact point lies ``FOOT_RADIUS`` below it on flat ground.

Leg angles q = (coxa yaw, femur pitch, tibia pitch), radians. Coxa yaw is measured from the leg's
mount direction ``MOUNT_YAW``; femur pitch is the femur's elevation above the horizontal
(positive = up); tibia pitch is the tibia's angle relative to the femur (negative = knee up,
the only branch the IK returns). All functions accept numpy or jax arrays and are jnp code, so
they run under jit/vmap.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

LEGS = ("LF", "LM", "LR", "RF", "RM", "RR")
LF, LM, LR, RF, RM, RR = range(6)
# Tripod A = left front, right middle, left rear; tripod B = the other three.
TRIPODS = ((LF, RM, LR), (RF, LM, RR))
JOINTS = ("coxa", "femur", "tibia")

# Coxa joint positions in the trunk frame, metres (z = 0: the trunk mid-plane).
MOUNTS = np.array(
    [[0.09, 0.05, 0.0], [0.0, 0.05, 0.0], [-0.09, 0.05, 0.0],
     [0.09, -0.05, 0.0], [0.0, -0.05, 0.0], [-0.09, -0.05, 0.0]]
)
# Nominal footholds, trunk-frame xy, metres; on 5 mm grid nodes so that the trial worlds put
# their primitives on cell centres. Feet + sphere radius stay inside a 30 x 30 cm box, which fits
# the paper's 33 x 30 cm either way round.
NOMINAL_XY = np.array(
    [[0.135, 0.13], [0.0, 0.14], [-0.135, 0.13],
     [0.135, -0.13], [0.0, -0.14], [-0.135, -0.13]]
)
MOUNT_YAW = np.arctan2(NOMINAL_XY[:, 1] - MOUNTS[:, 1], NOMINAL_XY[:, 0] - MOUNTS[:, 0])

COXA = 0.03  # m, coxa axis to femur axis
FEMUR = 0.07  # m, femur axis to tibia axis
TIBIA = 0.09  # m, tibia axis to foot centre
FOOT_RADIUS = 0.008  # m, sphere foot
TRUNK_HALF = (0.11, 0.065, 0.015)  # m, half sizes of the trunk box
STAND_HEIGHT = 0.06  # m, trunk centre above the ground in the `stand` keyframe (45 mm clearance)

# Joint ranges, radians (rows: coxa, femur, tibia). Tibia stays bent (never straight) so that
# the IK branch is unique and the knee never passes a singularity.
JOINT_RANGE = np.array([[-0.9, 0.9], [-1.2, 1.6], [-2.8, -0.3]])

MASS_TRUNK = 1.105  # kg, trunk with electronics
MASS_LINKS = (0.045, 0.07, 0.06)  # kg, coxa (with servo), femur (with servo), tibia + foot
TOTAL_MASS = MASS_TRUNK + 6 * sum(MASS_LINKS)  # 2.155 kg, the paper's figure

SERVO_SPEED = 4.29  # rad/s, paper §2
SERVO_TORQUE = 0.9  # N·m, paper §2
SERVO_KP = 10.0  # N·m/rad: 0.5 N·m of femur load costs 0.05 rad (about 3 mm of foot sag)
SERVO_KV = 0.3  # N·m·s/rad: about critical damping with the 0.002 kg·m² armature
SERVO_ARMATURE = 0.002  # kg·m², reflected rotor inertia of a geared hobby servo


def _leg_constants(leg):
    leg = jnp.asarray(leg)
    return jnp.asarray(MOUNTS, jnp.float32)[leg], jnp.asarray(MOUNT_YAW, jnp.float32)[leg]


def leg_fk(leg, q):
    """Foot point (trunk frame, m) of ``leg`` (int or int array) at joint angles ``q (..., 3)``."""
    q = jnp.asarray(q, jnp.float32)
    mount, yaw0 = _leg_constants(leg)
    yaw = yaw0 + q[..., 0]
    femur_angle = q[..., 1]
    tibia_angle = q[..., 1] + q[..., 2]  # absolute tibia elevation
    radial = COXA + FEMUR * jnp.cos(femur_angle) + TIBIA * jnp.cos(tibia_angle)
    height = FEMUR * jnp.sin(femur_angle) + TIBIA * jnp.sin(tibia_angle)
    offset = jnp.stack([radial * jnp.cos(yaw), radial * jnp.sin(yaw), height], axis=-1)
    return mount + offset


def leg_ik(leg, p_trunk):
    """Joint angles reaching foot point ``p_trunk (..., 3)`` (trunk frame, m).

    Returns ``(q (..., 3), reachable (...))``. ``reachable`` is False when the point lies beyond
    the leg's length (or too close to the femur axis) or when a joint angle falls outside
    ``JOINT_RANGE``; the returned angles are then clipped into range (a usable, safe target).
    """
    p = jnp.asarray(p_trunk, jnp.float32)
    mount, yaw0 = _leg_constants(leg)
    v = p - mount
    yaw = jnp.arctan2(v[..., 1], v[..., 0])
    coxa = jnp.mod(yaw - yaw0 + jnp.pi, 2 * jnp.pi) - jnp.pi
    horizontal = jnp.hypot(v[..., 0], v[..., 1]) - COXA  # femur axis to foot, in the leg plane
    vertical = v[..., 2]
    dist_sq = horizontal**2 + vertical**2
    cos_knee = (dist_sq - FEMUR**2 - TIBIA**2) / (2 * FEMUR * TIBIA)
    in_length = jnp.abs(cos_knee) <= 1.0
    tibia = -jnp.arccos(jnp.clip(cos_knee, -1.0, 1.0))  # knee-up branch
    femur = jnp.arctan2(vertical, horizontal) + jnp.arctan2(
        TIBIA * jnp.sin(-tibia), FEMUR + TIBIA * jnp.cos(tibia)
    )
    q = jnp.stack([coxa, femur, tibia], axis=-1)
    lo = jnp.asarray(JOINT_RANGE[:, 0], jnp.float32)
    hi = jnp.asarray(JOINT_RANGE[:, 1], jnp.float32)
    tol = 1e-5  # rad: float32 round-off at a limit must not flip the flag
    in_range = jnp.all((q >= lo - tol) & (q <= hi + tol), axis=-1)
    return jnp.clip(q, lo, hi), in_length & in_range


def nominal_footholds(height: float = STAND_HEIGHT) -> np.ndarray:
    """(6, 3) nominal foot points in the trunk frame for a trunk centre ``height`` m above flat
    ground (the foot centre is ``FOOT_RADIUS`` above the ground)."""
    z = -(float(height) - FOOT_RADIUS)
    return np.concatenate([NOMINAL_XY, np.full((6, 1), z)], axis=1)


def stand_pose(height: float = STAND_HEIGHT) -> np.ndarray:
    """(18,) joint angles (leg-major: LF coxa, LF femur, LF tibia, LM coxa, ...) of the nominal
    stance at trunk ``height``."""
    q, ok = leg_ik(jnp.arange(6), nominal_footholds(height))
    if not bool(jnp.all(ok)):
        raise ValueError(f"stand height {height} m is outside the legs' workspace")
    return np.asarray(q, np.float64).reshape(18)


def rate_limit(targets, q0, dt: float, vmax: float = SERVO_SPEED):
    """Servo model: joint targets ``(..., T, n)`` limited to ``vmax`` rad/s starting from ``q0
    (..., n)``; each step moves at most ``vmax * dt`` towards the wanted target."""
    targets = jnp.asarray(targets, jnp.float32)
    q0 = jnp.broadcast_to(jnp.asarray(q0, jnp.float32), targets.shape[:-2] + targets.shape[-1:])
    max_step = jnp.float32(vmax * dt)

    def step(previous, wanted):
        nxt = previous + jnp.clip(wanted - previous, -max_step, max_step)
        return nxt, nxt

    _, out = jax.lax.scan(step, q0, jnp.moveaxis(targets, -2, 0))
    return jnp.moveaxis(out, 0, -2)


def world_to_trunk(points_world, trunk_pos, trunk_yaw):
    """World points ``(..., 3)`` to the frame of a level trunk at ``trunk_pos`` with ``trunk_yaw``."""
    d = jnp.asarray(points_world, jnp.float32) - jnp.asarray(trunk_pos, jnp.float32)
    c, s = jnp.cos(trunk_yaw), jnp.sin(trunk_yaw)
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], -1)


def reachable_mask(leg, trunk_pos, trunk_yaw, points_world, *, foot_center: bool = False):
    """True where ``leg`` can put its foot on ground points ``points_world (..., 3)`` (world
    frame, m) with a level trunk at ``trunk_pos`` and ``trunk_yaw``. Points are ground contact
    points (terrain surface) unless ``foot_center``; the foot centre is then ``FOOT_RADIUS`` higher."""
    p = jnp.asarray(points_world, jnp.float32)
    if not foot_center:
        p = p.at[..., 2].add(FOOT_RADIUS)
    _, ok = leg_ik(leg, world_to_trunk(p, trunk_pos, trunk_yaw))
    return ok
