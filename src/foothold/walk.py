"""Walking with a foothold strategy on rough terrain (paper §4.3, §5, Fig. 9, Fig. 10; SPEC §7).

A walker is the robot on one terrain with one strategy: ``nominal`` (every foot on its expected
foothold, the flat-terrain gait), ``random`` (a uniformly drawn admissible cell of its 15 x 15
local map: the paper's data-collection walk) or a fitted scorer (min Q = P + k K4 over the
admissible cells, ``foothold.scorer.assess_local_maps``). Many walkers run at once.

One controller, two functions, pure jnp, used by both engines:

* :func:`plan_step` at the start of each gait step: reads the trunk pose (the trunk's position
  and IMU quaternion: the robot knows where it stands on its map, but its path is commanded step
  by step relative to where it is, with no feedback of the global position), composes this
  step's command, looks at the local maps of the swinging tripod around their expected
  footholds on the foot surface of the terrain (K1..K3 with the movement of the stance that will
  follow, K4), chooses the footholds, and tries other trunk heights when a leg has no
  admissible cell; a leg that still has none keeps its expected foothold and the step counts as
  unreachable for it.
* :func:`track` every control tick: trunk and swing-foot trajectories of ``foothold.gait``,
  roll/pitch fed back, inverse kinematics, the servo speed limit.

MJX-JAX runs every walker's whole walk as one jitted program (``vmap`` over walkers, ``lax.scan``
over steps and ticks, the scorer inside the jit); MuJoCo C runs the same jitted functions between
``mujoco.rollout`` calls of one control tick for all walkers. Per stance and foot a walk records
the chosen cell, its K1..K4, f, the sliding at the contact (``foothold.contact``) and a status;
per tick the trunk pose.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from foothold import contact, features, foot_surface, gait, robot, scorer as scorer_lib, sim, trials
from foothold.status import STATUS
from foothold.terrain import Terrain

STRATEGIES = ("nominal", "random")  # built in; a scorer file is the third kind
SWING_SAMPLES = 16  # points along a swing path at which the clearance is checked


class WalkError(ValueError):
    """A walk is configured or fed wrongly (terrain too small, NaN map, unknown strategy, ...)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class WalkConfig:
    gait: gait.GaitConfig = dataclasses.field(default_factory=gait.GaitConfig)
    sim: sim.SimConfig = trials.STANCE_PHYSICS
    steps: int = 350
    path: str = "square"
    settle_s: float = 0.3  # s standing before the first step
    fell_tilt_deg: float = 30.0
    backend: str = "auto"
    seed: int = 0
    margin: float = 0.2  # m the planned path keeps from the terrain's border

    def __post_init__(self):
        if not isinstance(self.gait, gait.GaitConfig) or not isinstance(self.sim, sim.SimConfig):
            raise WalkError("gait must be a GaitConfig and sim a SimConfig")
        if not (isinstance(self.steps, int) and 1 <= self.steps <= 100_000):
            raise WalkError(f"steps must be an integer in [1, 100000], got {self.steps}")
        if self.path not in gait.PATHS:
            raise WalkError(f"path must be one of {gait.PATHS}, got {self.path!r}")
        if not 0 <= self.settle_s <= 5:
            raise WalkError(f"settle_s must be in [0, 5] s, got {self.settle_s}")
        if not 0 < self.fell_tilt_deg < 90:
            raise WalkError(f"fell_tilt_deg must be in (0, 90), got {self.fell_tilt_deg}")
        if self.backend not in sim.BACKENDS:
            raise WalkError(f"backend must be one of {sim.BACKENDS}, got {self.backend!r}")
        if not 0.15 <= self.margin <= 1.0:
            raise WalkError(f"margin must be in [0.15, 1] m (the robot is 0.3 m wide), got {self.margin}")

    @property
    def dt(self) -> float:
        return self.sim.dt

    @property
    def ticks_per_step(self) -> int:
        return max(1, int(round(self.gait.step_time / (self.dt * self.gait.control_steps))))

    @property
    def settle_ticks(self) -> int:
        return int(round(self.settle_s / (self.dt * self.gait.control_steps)))


# --- terrain -----------------------------------------------------------------------------------

class WalkTerrain(NamedTuple):
    """A terrain prepared for walking: its heights and the foot-centre heights over each cell."""

    heights: np.ndarray  # (rows, cols) float32, m
    centres: np.ndarray  # (rows, cols) float32, m: foothold.foot_surface.centre_heights
    cell: float
    origin: tuple[float, float]

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape


def prepare_terrain(terrain: Terrain) -> WalkTerrain:
    z = np.asarray(terrain.z, np.float32)
    if not np.isfinite(z).all():
        raise WalkError("the terrain holds NaN/Inf heights")
    centres = np.asarray(foot_surface.centre_heights(z, terrain.cell), np.float32)
    return WalkTerrain(z, centres, float(terrain.cell), (float(terrain.origin[0]), float(terrain.origin[1])))


def z_range(terrains: Sequence[WalkTerrain]) -> tuple[float, float]:
    """A vertical map (m) that holds every terrain of a batch, with room for the hfield base."""
    lo = min(float(t.heights.min()) for t in terrains)
    hi = max(float(t.heights.max()) for t in terrains)
    return (round(lo - 0.01, 3), round(max(hi, lo + 0.01) + 0.01, 3))


def check_fits(terrain: WalkTerrain, poses: np.ndarray, margin: float) -> None:
    """WalkError unless every planned trunk position keeps ``margin`` from the terrain's edge."""
    (x0, y0), cell = terrain.origin, terrain.cell
    x1 = x0 + (terrain.shape[1] - 1) * cell
    y1 = y0 + (terrain.shape[0] - 1) * cell
    lo, hi = poses[:, :2].min(axis=0), poses[:, :2].max(axis=0)
    if lo[0] < x0 + margin or lo[1] < y0 + margin or hi[0] > x1 - margin or hi[1] > y1 - margin:
        raise WalkError(
            f"the planned path spans x [{lo[0]:.2f}, {hi[0]:.2f}], y [{lo[1]:.2f}, {hi[1]:.2f}] m but "
            f"the terrain covers x [{x0:.2f}, {x1:.2f}], y [{y0:.2f}, {y1:.2f}] m: keep {margin} m "
            "from its edge (a larger terrain, fewer steps or another start)")


# --- the controller ----------------------------------------------------------------------------

@struct.dataclass
class GaitState:
    """What the controller carries between ticks (one walker)."""

    step: jax.Array  # () int32, gait step being executed
    pose0: jax.Array  # (3,) trunk pose (x, y, yaw) at the step's start, measured
    pose1: jax.Array  # (3,) pose commanded for its end
    z0: jax.Array  # () trunk centre height at the step's start, m
    z1: jax.Array  # () ... at its end
    feet: jax.Array  # (6, 3) where each foot stands (stance) or left from (swing), world, m
    target: jax.Array  # (6, 3) where each swinging foot lands (= feet for stance legs)
    peak: jax.Array  # (6,) top of each swing, m
    tilt: gait.Tilt
    ctrl: jax.Array  # (18,) last joint targets, rad
    key: jax.Array


class StepRecord(NamedTuple):
    """What :func:`plan_step` decided (one walker, one step)."""

    cell: jax.Array  # (6, 2) int32 (row, col) of each swinging foot's foothold; -1 for stance legs
    features: jax.Array  # (6, 4) K1, K2, K3 of that cell on the foot surface, K4 (m)
    found: jax.Array  # (6,) bool: an admissible cell was found (swing legs; True for stance)
    f: jax.Array  # (6, 3) each leg's desired foot movement in this step's stance, world, m
    height_offset: jax.Array  # () m, trunk height offset used (gait.height_offsets)
    pose0: jax.Array  # (3,) measured trunk pose at the step's start


class Policy(NamedTuple):
    """How a walker chooses its footholds: ``choice`` 0 nominal, 1 random, 2 + j scorer j."""

    choice: jax.Array  # () int32


def _cell_of(terrain_meta, xy):
    (x0, y0), cell = terrain_meta
    return jnp.stack([jnp.round((xy[..., 1] - y0) / cell), jnp.round((xy[..., 0] - x0) / cell)],
                     axis=-1).astype(jnp.int32)


def _xy_of(terrain_meta, rc):
    (x0, y0), cell = terrain_meta
    return jnp.stack([x0 + rc[..., 1] * cell, y0 + rc[..., 0] * cell], axis=-1)


def _centre_at(centres, rc):
    r = jnp.clip(rc[..., 0], 0, centres.shape[0] - 1)
    c = jnp.clip(rc[..., 1], 0, centres.shape[1] - 1)
    return centres[r, c]


def _on_grid(centres, rc):
    return (rc[..., 0] >= 0) & (rc[..., 0] < centres.shape[0]) & (rc[..., 1] >= 0) & (rc[..., 1] < centres.shape[1])


def _reachable(pose, z, points):
    """(6, ...) bool: leg i reaches the foot-centre points (6, ..., 3) from a level trunk at
    planar ``pose`` and height ``z``."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    d = points - jnp.stack([pose[0], pose[1], z])
    p = jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], axis=-1)
    legs = jnp.arange(6).reshape((6,) + (1,) * (points.ndim - 2))
    return robot.leg_ik(legs, p)[1]


def _stance_f(pose_a, pose_b, feet_xy):
    """(6, 3) desired movement of feet standing at ``feet_xy`` (6, 2) while the trunk goes from
    planar pose a to b: where they move relative to the trunk, in the world frame at a."""
    before = gait.to_trunk(pose_a, feet_xy)
    after = gait.to_trunk(pose_b, feet_xy)
    delta = after - before
    c, s = jnp.cos(pose_a[2]), jnp.sin(pose_a[2])
    world = jnp.stack([c * delta[:, 0] - s * delta[:, 1], s * delta[:, 0] + c * delta[:, 1]], axis=-1)
    return jnp.concatenate([world, jnp.zeros((6, 1))], axis=-1)


def feet_from_joints(trunk_pos, trunk_quat, joints):
    """(6, 3) world positions of the foot centres from the measured trunk pose and joint angles
    (18,): what the robot knows of where its feet stand (leg kinematics)."""
    local = robot.leg_fk(jnp.arange(6), joints.reshape(6, 3))  # (6, 3) trunk frame
    w, x, y, z = trunk_quat[0], trunk_quat[1], trunk_quat[2], trunk_quat[3]
    rot = jnp.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return trunk_pos + local @ rot.T


class LocalMaps(NamedTuple):
    """The 15 x 15 local maps of the six legs around their expected footholds."""

    K123: jax.Array  # (6, n, n, 3) K1..K3 on the foot surface, with f of the coming stance
    k4: jax.Array  # (n, n) m
    centre_rc: jax.Array  # (6, 2) grid cell of each map's centre (the expected foothold)
    points: jax.Array  # (6, n, n, 3) world foot-centre point resting on each cell
    inside: jax.Array  # (6, n, n) bool: the cell lies on the terrain grid

    def admissible(self, pose1, pose2, z):
        """(6, n, n): cells a leg reaches at landing (trunk at planar pose1, height z) and at
        the end of its stance (pose2), on the grid."""
        return _reachable(pose1, z, self.points) & _reachable(pose2, z, self.points) & self.inside


def local_maps(centres, meta, pose1, pose2, expected) -> LocalMaps:
    """Local maps for feet landing at ``expected`` (6, 2) with the trunk at pose1, which then
    stand while it goes to pose2: their K1..K3 on the foot surface (``centres`` - r) with K3 for
    that stance's movement f, K4, the cells' resting points."""
    size = scorer_lib.LOCAL_MAP
    half = size // 2
    centre_rc = _cell_of(meta, expected)
    window = scorer_lib.window_rc(centre_rc, size)  # (6, n, n, 2)
    points = jnp.concatenate([_xy_of(meta, window), _centre_at(centres, window)[..., None]], axis=-1)
    f_next = _stance_f(pose1, pose2, expected)
    heading = jnp.concatenate([-jnp.stack([jnp.cos(pose1[2]), jnp.sin(pose1[2])]), jnp.zeros(1)])
    f_dir = jnp.where(jnp.linalg.norm(f_next, axis=-1, keepdims=True) > 1e-9, f_next, heading[None])
    K123 = scorer_lib.window_features(centres - robot.FOOT_RADIUS, meta[1], centre_rc, f_dir, size)
    k4 = features.k4_map((size, size), meta[1], (half, half))
    return LocalMaps(K123, k4, centre_rc, points, _on_grid(centres, window))


def plan_step(state: GaitState, trunk_pos, trunk_quat, joints, command, command_next, terrain, policy: Policy,
              scorers: tuple, config: WalkConfig) -> tuple[GaitState, StepRecord]:
    """Start of a gait step: the measured trunk pose and joint angles, this step's command and
    the next one's (trunk frame), the walker's terrain (``centres`` grid, static cell and
    origin) -> the step's footholds and trunk heights. ``scorers``: tuple of (surface arrays,
    support arrays, columns, k, q_threshold, tolerance, support_bins) of the fitted scorers.

    Where the feet stand comes from the leg kinematics (:func:`feet_from_joints`), not from
    where they were sent: a foot that landed 1 mm off, or whose sphere rolled on during its
    stance, would otherwise shift the trunk by as much, step after step."""
    cfg = config.gait
    centres, meta = terrain
    size = scorer_lib.LOCAL_MAP
    half = size // 2
    # where the feet stand, by the leg kinematics; a stance foot is held there pressed
    # ``preload`` into the ground (position servos: a foot commanded onto its resting height
    # carries load only through the servos' sag, and one that slid off an edge would hang)
    feet = feet_from_joints(trunk_pos, trunk_quat, joints)
    feet = feet.at[:, 2].add(jnp.where(gait.swinging(state.step), 0.0, -cfg.preload))
    pose0 = jnp.stack([trunk_pos[0], trunk_pos[1], gait.yaw_of(trunk_quat)])
    pose1 = gait.compose(pose0, command)
    pose2 = gait.compose(pose1, command_next)
    swing = gait.swinging(state.step)
    maps = local_maps(centres, meta, pose1, pose2, gait.expected_footholds(pose1, command_next))
    K123, k4, centre_rc = maps.K123, maps.k4, maps.centre_rc
    K = jnp.concatenate([K123, jnp.broadcast_to(k4[..., None], K123.shape[:-1] + (1,))], axis=-1)

    # ground under the stance feet and under the expected footholds: the trunk height reference
    stance_ground = jnp.where(swing, _centre_at(centres, centre_rc), feet[:, 2]) - robot.FOOT_RADIUS
    offsets = jnp.asarray(cfg.height_offsets, jnp.float32)
    z_tries = jnp.mean(stance_ground) + cfg.height + offsets  # (H,)
    admissible = jax.vmap(lambda z: maps.admissible(pose1, pose2, z))(z_tries)  # (H, 6, n, n)

    key, k_random = jax.random.split(state.key)
    centre_flat = half * size + half
    options_rc, options_found = [], []
    # nominal: the expected foothold itself
    nominal_ok = admissible.reshape(admissible.shape[:2] + (-1,))[..., centre_flat]
    options_rc.append(jnp.broadcast_to(jnp.array([half, half], jnp.int32), nominal_ok.shape + (2,)))
    options_found.append(nominal_ok)
    # random: a uniformly drawn admissible cell (Gumbel-max over the admissible ones)
    noise = jax.random.gumbel(k_random, (6, size * size))
    flat_adm = admissible.reshape(admissible.shape[:2] + (-1,))
    pick = jnp.argmax(jnp.where(flat_adm, noise[None], -jnp.inf), axis=-1)
    options_rc.append(jnp.stack([pick // size, pick % size], axis=-1).astype(jnp.int32))
    options_found.append(flat_adm.any(axis=-1))
    per_height = jnp.broadcast_to(K123[None], admissible.shape + (3,))
    for surface_arrays, support, columns, k, q_threshold, tolerance, support_bins in scorers:
        a = scorer_lib.assess_local_maps(surface_arrays, per_height[..., list(columns)], k4, admissible,
                                         k=k, q_threshold=q_threshold, tolerance=tolerance,
                                         support=support, support_bins=support_bins)
        options_rc.append(a.best_rc)
        options_found.append(a.found)
    chosen_rc = jnp.stack(options_rc)[policy.choice]  # (H, 6, 2) local-map cell
    found = jnp.stack(options_found)[policy.choice]  # (H, 6)
    # the stance feet stay where they are: each trunk height must keep them reachable at the
    # step's end (a trunk that rises or sinks out of a stance leg's reach drags its foot)
    stance_ok = jax.vmap(lambda z: jnp.all(_reachable(pose1, z, feet) | swing))(z_tries)  # (H,)
    # the first trunk height at which every swinging leg has a foothold and the stance legs
    # keep theirs; else the first that keeps the stance legs; else the nominal one
    all_found = jnp.all(found | ~swing[None], axis=1) & stance_ok
    h = jnp.where(all_found.any(), jnp.argmax(all_found), jnp.where(stance_ok.any(), jnp.argmax(stance_ok), 0))
    local = jnp.where(found[h][:, None], chosen_rc[h], jnp.array([half, half], jnp.int32))
    found_h = found[h] | ~swing
    cell_rc = centre_rc + local - half
    cell_features = K[jnp.arange(6), local[:, 0], local[:, 1]]  # (6, 4)
    resting = _centre_at(centres, cell_rc)  # the foot centre resting on the chosen cell
    landing = jnp.concatenate([_xy_of(meta, cell_rc), (resting - cfg.preload)[:, None]], axis=-1)
    target = jnp.where(swing[:, None], landing, feet)
    # clearance: the highest foot-centre height along each swing's straight path
    u = jnp.linspace(0.0, 1.0, SWING_SAMPLES)[:, None, None]
    path = feet[None, :, :2] + u * (target[None, :, :2] - feet[None, :, :2])
    top = jnp.max(_centre_at(centres, _cell_of(meta, path)), axis=0)
    peak = jnp.maximum(jnp.maximum(top, feet[:, 2]), resting) + cfg.clearance
    ground_after = jnp.mean(jnp.where(swing, resting, feet[:, 2] + cfg.preload)) - robot.FOOT_RADIUS
    z1 = ground_after + cfg.height + offsets[h]
    f_now = _stance_f(pose0, pose1, feet[:, :2])
    new = state.replace(pose0=pose0, pose1=pose1, z0=trunk_pos[2], z1=z1, feet=feet, target=target,
                        peak=peak, key=key)
    record = StepRecord(cell=jnp.where(swing[:, None], cell_rc, -1), features=cell_features,
                        found=found_h, f=f_now, height_offset=offsets[h], pose0=pose0)
    return new, record


def track(state: GaitState, trunk_pos, trunk_quat, phase, config: WalkConfig) -> tuple[GaitState, jax.Array]:
    """One control tick at ``phase`` in (0, 1] of the step: joint targets (18,) rate-limited to
    the servo speed. The stance legs carry the trunk along its commanded path, roll and pitch of
    ``trunk_quat`` fed back; the swinging legs place their feet in the world from the trunk's
    measured pose, so a trunk that sags under its load does not drag them over the ground."""
    cfg = config.gait
    swing = gait.swinging(state.step)
    pose = gait.trunk_pose_at(state.pose0, state.pose1, phase)
    z = state.z0 + gait.smooth(phase) * (state.z1 - state.z0)
    swing_feet = gait.swing_point(state.feet, state.target, state.peak, phase)
    tick_dt = config.dt * cfg.control_steps
    measured_tilt = gait.roll_pitch_of(trunk_quat)
    tilt, correction = gait.tilt_correction(state.tilt, measured_tilt, tick_dt, cfg)
    carry, _ = gait.leg_targets(state.feet, jnp.stack([pose[0], pose[1], z]), pose[2], correction)
    place, _ = gait.leg_targets(swing_feet, trunk_pos, gait.yaw_of(trunk_quat), measured_tilt)
    wanted = jnp.where(jnp.repeat(swing, 3), place, carry)
    max_step = robot.SERVO_SPEED * tick_dt
    ctrl = state.ctrl + jnp.clip(wanted - state.ctrl, -max_step, max_step)
    return state.replace(tilt=tilt, ctrl=ctrl), ctrl


def next_step(state: GaitState) -> GaitState:
    return state.replace(step=state.step + 1)


def initial_state(start_pose, terrain: WalkTerrain, config: WalkConfig, key) -> tuple[GaitState, np.ndarray]:
    """The controller's state and the robot's qpos (25,) standing at ``start_pose`` (3,) with
    every foot on the cell of its nominal foothold."""
    pose = jnp.asarray(start_pose, jnp.float32)
    meta = (terrain.origin, terrain.cell)
    rc = _cell_of(meta, gait.to_world(pose, gait.NOMINAL_XY))
    xy = _xy_of(meta, rc)
    foot_z = _centre_at(jnp.asarray(terrain.centres), rc)
    feet = jnp.concatenate([xy, foot_z[:, None]], axis=-1)
    z = jnp.mean(foot_z) - robot.FOOT_RADIUS + config.gait.height
    q, ok = gait.leg_targets(feet, jnp.stack([pose[0], pose[1], z]), pose[2], jnp.zeros(2))
    if not bool(jnp.all(ok)):
        raise WalkError("the robot cannot stand at the start pose on this terrain")
    state = GaitState(step=jnp.int32(0), pose0=pose, pose1=pose, z0=z, z1=z, feet=feet, target=feet,
                      peak=foot_z, tilt=gait.Tilt(jnp.zeros(2)), ctrl=q, key=key)
    half = 0.5 * pose[2]
    qpos = np.concatenate([[float(pose[0]), float(pose[1]), float(z)],
                           [float(jnp.cos(half)), 0.0, 0.0, float(jnp.sin(half))], np.asarray(q)])
    return state, qpos


# --- scorers inside the jit -------------------------------------------------------------------

def scorer_arrays(scorers: Sequence[scorer_lib.Scorer]) -> tuple:
    """The fitted scorers as the static-structured arrays :func:`plan_step` evaluates."""
    out = []
    for s in scorers:
        if s.feature_surface != "foot":
            raise WalkError("walking computes K1..K3 on the foot surface; this scorer was fitted on "
                            f"{s.feature_surface!r} features")
        support = None if s.support is None else s.support.arrays()
        out.append((s.surface_arrays(), support, s.feature_columns, float(s.config.k),
                    float(s.config.q_threshold), float(s.config.bounds_tolerance), int(s.config.support_bins)))
    return tuple(out)
