"""Tripod gait of the walking experiments (paper §3.1, §5; SPEC §7): step commands, expected
footholds, swing and stance trajectories, trunk height and levelling. Pure jnp (jit/vmap).

Two tripods alternate (``robot.TRIPODS``): in step k tripod k mod 2 swings while the other
stands and carries the trunk from pose P_k to P_{k+1} = P_k ⊕ command_k, a planar pose (x, y,
yaw) composed in the trunk frame. A command is (forward, left, turn): a straight step moves the
trunk ``step_length`` ahead; a turning step rotates it in place about its centre, so the robot
turns at a corner instead of walking sideways. A foot stands through one step and swings
through the next, so it lands where it will sit at mid-stance of the step after: its expected
foothold (the flat-terrain gait's) is the nominal foothold in the frame of P_{k+1} ⊕ half of
command_{k+1}, i.e. half a stance ahead of nominal. The chosen foothold (a cell of the 15 x 15
local map around the expected one, ``foothold.walk``) replaces it.

Swing: the foot leaves its foothold, rises to ``clearance`` above the highest foot-centre height
along its straight path (or above the two ends), moves across, and comes down onto the chosen
cell. Stance: feet stay where they landed. The trunk height is commanded at ``height`` above
the mean ground height of the six current footholds and moves smoothly to the new value during
the step; roll and pitch measured on the trunk are fed back (PI) into the orientation the legs'
inverse kinematics assume, so the stance legs push the trunk back to level.

Choices the paper leaves open (step length, height, cycle time, turning method, trunk height,
controller gains) are the :class:`GaitConfig` defaults, argued in docs/design/walking.md.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from foothold import robot


class GaitError(ValueError):
    """A gait configuration or command sequence is invalid."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class GaitConfig:
    step_length: float = 0.02  # m, trunk advance per straight step
    turn_step_deg: float = 15.0  # deg, trunk rotation per turning step
    # s per step (one swing of one tripod): the servos' 4.29 rad/s must carry a swing foot
    # down a 4 cm flagstone within the lowering quarter (0.4 s left feet hanging in the air)
    step_time: float = 0.6
    clearance: float = 0.015  # m, swing foot centre above the highest centre height on its path
    preload: float = 0.003  # m a stance (landing) foot is commanded below its resting height
    height: float = robot.STAND_HEIGHT  # m, trunk centre above the mean ground of the footholds
    # trunk heights tried (offsets from ``height``, m) when a leg has no admissible foothold;
    # the trunk clearance stays within the robot's 15-70 mm (trunk centre 30-85 mm)
    height_offsets: tuple[float, ...] = (0.0, 0.01, -0.01, 0.02, -0.02)
    tilt_kp: float = 0.5  # 1: share of the measured roll/pitch taken out by the leg targets
    tilt_ki: float = 2.0  # 1/s: integral of it
    tilt_limit: float = 0.2  # rad, bound on the correction
    control_steps: int = 5  # simulation steps per control tick (10 ms at 2 ms)

    def __post_init__(self):
        checks = [
            (0 <= self.step_length <= 0.05, f"step_length must be in [0, 0.05] m, got {self.step_length}"),
            (0 < self.turn_step_deg <= 30, f"turn_step_deg must be in (0, 30], got {self.turn_step_deg}"),
            (0.1 <= self.step_time <= 2.0, f"step_time must be in [0.1, 2] s, got {self.step_time}"),
            (0 < self.clearance <= 0.05, f"clearance must be in (0, 0.05] m, got {self.clearance}"),
            (0 <= self.preload <= 0.01, f"preload must be in [0, 0.01] m, got {self.preload}"),
            (0.03 <= self.height <= 0.085, f"height must be in [0.03, 0.085] m, got {self.height}"),
            (len(self.height_offsets) >= 1 and self.height_offsets[0] == 0.0,
             "height_offsets must start with 0 (the nominal height)"),
            (all(0.03 <= self.height + o <= 0.085 for o in self.height_offsets),
             "height + every height offset must stay within the trunk's 30-85 mm"),
            (self.tilt_kp >= 0 and self.tilt_ki >= 0 and 0 <= self.tilt_limit <= 0.5,
             "tilt gains must be >= 0 and tilt_limit in [0, 0.5] rad"),
            (isinstance(self.control_steps, int) and 1 <= self.control_steps <= 50,
             f"control_steps must be an integer in [1, 50], got {self.control_steps}"),
        ]
        for ok, message in checks:
            if not ok:
                raise GaitError(message)

    @property
    def turn_step(self) -> float:
        return math.radians(self.turn_step_deg)


# --- planar poses ------------------------------------------------------------------------------

def compose(pose, delta):
    """Pose (..., 3) = (x, y, yaw) followed by ``delta`` (..., 3) given in its own frame."""
    c, s = jnp.cos(pose[..., 2]), jnp.sin(pose[..., 2])
    return jnp.stack([pose[..., 0] + c * delta[..., 0] - s * delta[..., 1],
                      pose[..., 1] + s * delta[..., 0] + c * delta[..., 1],
                      pose[..., 2] + delta[..., 2]], axis=-1)


def to_world(pose, xy):
    """Points ``xy`` (..., 2) in the frame of planar pose (..., 3) -> world xy."""
    c, s = jnp.cos(pose[..., 2])[..., None], jnp.sin(pose[..., 2])[..., None]
    return jnp.stack([pose[..., 0:1] + c * xy[..., 0] - s * xy[..., 1],
                      pose[..., 1:2] + s * xy[..., 0] + c * xy[..., 1]], axis=-1)


def to_trunk(pose, xy):
    """World points ``xy`` (..., 2) -> the frame of planar pose (..., 3)."""
    c, s = jnp.cos(pose[..., 2])[..., None], jnp.sin(pose[..., 2])[..., None]
    dx, dy = xy[..., 0] - pose[..., 0:1], xy[..., 1] - pose[..., 1:2]
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def yaw_of(quat):
    """Yaw (rad) of unit quaternions (..., 4) = (w, x, y, z)."""
    w, x, y, z = (quat[..., i] for i in range(4))
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def roll_pitch_of(quat):
    """Roll and pitch (..., 2) rad of unit quaternions (w, x, y, z) (ZYX Euler angles)."""
    w, x, y, z = (quat[..., i] for i in range(4))
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    return jnp.stack([roll, pitch], axis=-1)


# --- commands ----------------------------------------------------------------------------------

PATHS = ("straight", "square")


def straight_commands(n_steps: int, config: GaitConfig) -> np.ndarray:
    """(n_steps, 3) trunk-frame commands of a straight walk along the trunk's heading."""
    return np.tile([config.step_length, 0.0, 0.0], (n_steps, 1))


def square_commands(n_steps: int, config: GaitConfig, side: float = 1.0) -> np.ndarray:
    """(n_steps, 3) commands of the paper's Fig. 10 path: from the centre of a ``side`` x
    ``side`` square, straight to the middle of its first side, turn left there, and follow the
    square counter-clockwise, turning on the spot at each corner; the walk stops after
    ``n_steps`` (it repeats the loop if there are steps left)."""
    if config.step_length <= 0:
        raise GaitError("a square walk needs step_length > 0")
    straight = lambda length: [(config.step_length, 0.0, 0.0)] * int(round(length / config.step_length))  # noqa: E731
    n_turn = int(round(90.0 / config.turn_step_deg))
    turn = [(0.0, 0.0, math.radians(90.0 / n_turn))] * n_turn
    leg = straight(side / 2) + turn
    loop = (straight(side / 2) + turn + straight(side) + turn + straight(side) + turn
            + straight(side) + turn + straight(side / 2))
    plan = leg + loop
    while len(plan) < n_steps:
        plan += loop
    return np.asarray(plan[:n_steps], np.float64)


def commands(path: str, n_steps: int, config: GaitConfig) -> np.ndarray:
    if path not in PATHS:
        raise GaitError(f"path must be one of {PATHS}, got {path!r}")
    if n_steps < 1:
        raise GaitError(f"a walk needs at least one step, got {n_steps}")
    return straight_commands(n_steps, config) if path == "straight" else square_commands(n_steps, config)


def planned_poses(start, cmds) -> np.ndarray:
    """(n + 1, 3) trunk poses of a command sequence (n, 3) from ``start`` (3,), without any
    slippage: the desired path."""
    poses = [np.asarray(start, np.float64)]
    for c in np.asarray(cmds, np.float64):
        poses.append(np.asarray(compose(jnp.asarray(poses[-1]), jnp.asarray(c)), np.float64))
    return np.stack(poses)


# --- footholds and trajectories ---------------------------------------------------------------

NOMINAL_XY = jnp.asarray(robot.NOMINAL_XY, jnp.float32)
TRIPOD_OF_LEG = np.array([0 if leg in robot.TRIPODS[0] else 1 for leg in range(6)])


def swinging(step):
    """(6,) bool: the legs of the tripod that swings in step ``step`` (tripod step mod 2)."""
    return jnp.asarray(TRIPOD_OF_LEG) == (step % 2)


def expected_footholds(pose_next, command_next):
    """(6, 2) world xy of the nominal footholds half a stance ahead of ``pose_next``: where a
    foot landing at the end of this step sits at mid-stance of the next (the flat-terrain gait)."""
    half = 0.5 * command_next
    return to_world(compose(pose_next, half), NOMINAL_XY)


def smooth(u):
    u = jnp.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def swing_point(start, end, peak, phase):
    """Foot centre (..., 3) of a swing from ``start`` to ``end`` (..., 3) whose top is at height
    ``peak`` (...), at ``phase`` in [0, 1]: up in the first quarter, across in the middle half,
    down in the last quarter."""
    up = smooth(phase / 0.25)
    across = smooth((phase - 0.25) / 0.5)
    down = smooth((phase - 0.75) / 0.25)
    xy = start[..., :2] + across[..., None] * (end[..., :2] - start[..., :2])
    z = (1 - down) * (start[..., 2] + up * (peak - start[..., 2])) + down * end[..., 2]
    z = jnp.where(phase < 0.75, jnp.where(phase < 0.25, z, peak), z)
    return jnp.concatenate([xy, z[..., None]], axis=-1)


def trunk_pose_at(pose0, pose1, phase):
    """Planar trunk pose between the step's start and end, smooth in time."""
    u = smooth(phase)
    return pose0 + u * (pose1 - pose0)


def leg_targets(feet_world, trunk_xyz, trunk_yaw, tilt):
    """Joint targets (18,) that put the feet at ``feet_world`` (6, 3) with the trunk at
    ``trunk_xyz`` (3,), heading ``trunk_yaw`` and tilted by ``tilt`` = (roll, pitch) rad; the IK
    reachability flags (6,)."""
    roll, pitch = tilt[0], tilt[1]
    d = feet_world - trunk_xyz
    c, s = jnp.cos(trunk_yaw), jnp.sin(trunk_yaw)
    p = jnp.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=-1)
    # into the tilted trunk frame: R = Ry(pitch) Rx(roll), p_trunk = R^T p
    cr, sr, cp, sp = jnp.cos(roll), jnp.sin(roll), jnp.cos(pitch), jnp.sin(pitch)
    x1 = cp * p[:, 0] - sp * p[:, 2]
    z1 = sp * p[:, 0] + cp * p[:, 2]
    y2 = cr * p[:, 1] + sr * z1
    z2 = -sr * p[:, 1] + cr * z1
    q, ok = robot.leg_ik(jnp.arange(6), jnp.stack([x1, y2, z2], axis=-1))
    return q.reshape(18), ok


class Tilt(NamedTuple):
    integral: jax.Array  # (2,) rad·s of roll and pitch


def tilt_correction(tilt: Tilt, measured, dt: float, config: GaitConfig) -> tuple[Tilt, jax.Array]:
    """PI levelling: the orientation (roll, pitch) the leg IK assumes so the stance legs push the
    trunk back to level; the measured roll/pitch (2,) come from the trunk's IMU quaternion."""
    integral = jnp.clip(tilt.integral + measured * dt, -config.tilt_limit, config.tilt_limit)
    command = jnp.clip(config.tilt_kp * measured + config.tilt_ki * integral,
                       -config.tilt_limit, config.tilt_limit)
    return Tilt(integral), -command
