"""Stance trials: slippage of loaded feet on a terrain (paper §4, §4.1; SPEC §4).

Slippage of foot i = |p_end - p_start| / |f_i|: the displacement of the foot between the start and
the end of its stance phase over the length of the desired foot movement f_i (paper §4). f_i is
the trunk motion seen from the foot: minus the commanded trunk displacement (trunk frame = world
orientation here: the trunk keeps yaw 0), so a foot pushing into a wall behind it gets K3 near π.

One trial (all times from :class:`TrialConfig`; commanded trunk height = mean foothold height +
``height``):

    settle        all six feet on their footholds, trunk at c0 - s/2 d (s = step_length)
    swing B       tripod B lifts ``lift`` m and is put back on its footholds (undoes any slide
                  during the first settle, as a real step would place it), then reloads
    lift A        tripod A rises above its own footholds               ┐ tripod B loaded:
    move B        trunk advances to c0 + s/2 d, A held up, B carries it │ p_start = end of B's
    hold B                                                             ┘ reload, p_end here
    lower A       A back onto its original footholds, then reloads
    lift B        tripod B rises                                       ┐ tripod A loaded:
    move A        trunk goes back to c0 - s/2 d                        │ p_start = end of A's
    hold A                                                             ┘ reload, p_end here

Measuring from the end of a reload rather than from the touchdown keeps the servo lag of the
swing out of the measurement (docs/design/physics.md: 3.9 mm vs 0.08 mm median on flat cells).

Joint targets come from the analytic IK (foot world point minus commanded trunk position) and
are rate-limited to 4.29 rad/s (``robot.rate_limit``); the same (B, T, 18) target array drives
every backend. With ``step_length = 0`` the same protocol measures the no-motion creep
|p_end - p_start| (slippage is then undefined: NaN).

Status per foot: ok, nonfinite (the world's state blew up: all six feet), fell (at the end of a
loaded phase the trunk centre stands more than ``fell_drop`` lower over its loaded feet than
commanded, or it tilted beyond ``fell_tilt_deg`` at any step: all six feet), unreachable (the IK
flag of that foot failed at some step).

Primitive worlds (§4.1, 2nd strategy): a fixed flat world grid (``WORLD_SHAPE``, 5 mm cells) with
six copies of one primitive variant centred under the six nominal footholds; foot i stands at its
nominal foothold + offset_i.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from foothold import devices, features, foot_surface, robot, sim
from foothold.status import STATUS
from foothold.terrain import cell_of as terrain_cell_of

WORLD_CELL = 0.005  # m
WORLD_SHAPE = (85, 85)  # (rows, cols): 0.42 x 0.42 m
WORLD_ORIGIN = (-0.21, -0.21)  # m, world xy of cell (0, 0); the nominal trunk stands at (0, 0)
FOOTHOLD_MARGIN = 0.015  # m, footholds must keep this far from the world border


class TrialError(ValueError):
    """A trial batch or configuration is malformed."""


# The physics of the stance trials: MuJoCo's solver defaults (sim.SimConfig) with the four MJX-JAX
# throughput settings of docs/design/physics.md §6: the 18 joint-limit rows are never active in a
# stance trial, two contacts per foot with the triangle ("surface") collider keep MJX close to
# MuJoCo C over the 280-trial parity sample, and MJX's tree sums and hinge quaternions as gathers
# leave a GPU's deterministic build no scatter to serialise (same agreement with C over the paper
# sweep, the same shards on every run and GPU measured).
STANCE_PHYSICS = sim.SimConfig(joint_limits=False, mjx_contacts=2, mjx_collider="surface", mjx_gathers=True)


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrialConfig:
    """One stance trial: its phases and thresholds, and the physics it runs with (``sim``, the
    one physics config: ``dt`` and every solver or contact setting live there)."""

    sim: sim.SimConfig = STANCE_PHYSICS
    step_length: float = 0.04  # m, commanded trunk displacement per loaded phase
    height: float = robot.STAND_HEIGHT  # m, trunk centre over the mean foothold height
    lift: float = 0.02  # m, swing-foot clearance above its foothold
    settle_s: float = 0.3
    lift_s: float = 0.1
    move_s: float = 0.4  # 0.04 m in 0.4 s: 0.1 m/s trunk speed
    hold_s: float = 0.05
    lower_s: float = 0.1
    reload_s: float = 0.1
    fell_drop: float = 0.03  # m, trunk this much below ``height`` over its loaded feet: fell
    fell_tilt_deg: float = 30.0
    # m: a foot whose centre rests more than this above the height at which the sphere rests
    # on its cell, when its loaded phase starts, is held up by other ground (a wall, an edge):
    # status off_cell, its slippage is not the cell's (docs/design/physics.md §4). The height,
    # not the 3-D offset: a 2 mm placement error on flat ground or a slope leaves the foot on
    # the same support, and a foot below its target has slid down, which is the cell's
    # slippage (the 3-D offset is recorded as rest_offset)
    rest_tolerance: float = 0.002
    backend: str = "auto"

    def __post_init__(self):
        if not isinstance(self.sim, sim.SimConfig):
            raise TrialError(f"sim must be a foothold.sim.SimConfig, got {type(self.sim).__name__}")
        for name in ("settle_s", "lift_s", "move_s", "hold_s", "lower_s", "reload_s"):
            if not getattr(self, name) >= self.dt:
                raise TrialError(f"{name} must be at least one time step ({self.dt} s)")
        if not (0 <= self.step_length <= 0.1):
            raise TrialError(f"step_length must be in [0, 0.1] m, got {self.step_length}")
        if not (0 < self.lift <= 0.05):
            raise TrialError(f"lift must be in (0, 0.05] m, got {self.lift}")
        if not (0 < self.rest_tolerance <= 0.05):
            raise TrialError(f"rest_tolerance must be in (0, 0.05] m, got {self.rest_tolerance}")
        if self.backend not in sim.BACKENDS:
            raise TrialError(f"backend must be one of {sim.BACKENDS}, got {self.backend!r}")

    @property
    def dt(self) -> float:
        """Time step, s (``sim.dt``)."""
        return self.sim.dt

    def with_overrides(self, **changes) -> "TrialConfig":
        """A copy with ``changes`` applied, each named by a field of this config or of its
        physics (``sim``): ``with_overrides(step_length=0.0, mjx_contacts=4)``. Unknown names
        raise TrialError listing both configs' fields; values are checked by their config."""
        own = {f.name for f in dataclasses.fields(self)} - {"sim"}
        physics = {f.name for f in dataclasses.fields(sim.SimConfig)}
        if unknown := sorted(set(changes) - own - physics):
            raise TrialError(f"TrialConfig has no field {unknown}; fields: {sorted(own)}, "
                             f"and of its sim (SimConfig): {sorted(physics)}")
        physics_changes = {k: v for k, v in changes.items() if k in physics}
        trial_changes = {k: v for k, v in changes.items() if k in own}
        if physics_changes:
            trial_changes["sim"] = dataclasses.replace(self.sim, **physics_changes)
        return dataclasses.replace(self, **trial_changes)

    def phase_steps(self) -> dict[str, int]:
        """Steps per phase, in order."""
        durations = dict(settle=self.settle_s, swing_b_up=self.lift_s, lower_b=self.lower_s,
                         reload_b=self.reload_s, lift_a=self.lift_s, move_b=self.move_s,
                         hold_b=self.hold_s, lower_a=self.lower_s, reload_a=self.reload_s,
                         lift_b=self.lift_s, move_a=self.move_s, hold_a=self.hold_s)
        return {k: max(1, int(round(v / self.dt))) for k, v in durations.items()}


class TrialBatch(NamedTuple):
    heights: np.ndarray  # (B, rows, cols) float32 world terrain, m, on the WORLD_SHAPE grid
    footholds: np.ndarray  # (B, 6, 2) world xy of each foot's foothold, m
    direction: np.ndarray  # (B, 2) unit xy of the trunk motion (tripod B's phase)


class TrialResult(NamedTuple):
    p_start: np.ndarray  # (B, 6, 3) foot centre at the start of its loaded phase, world, m
    p_end: np.ndarray  # (B, 6, 3) ... at its end
    f: np.ndarray  # (B, 6, 3) desired foot movement (minus commanded trunk displacement), m
    sliding: np.ndarray  # (B, 6) m, sliding at the contact over the loaded phase (foothold.contact)
    sliding_path: np.ndarray  # (B, 6) m, path length of that sliding
    slippage: np.ndarray  # (B, 6) sliding / |f| (NaN when |f| = 0)
    target: np.ndarray  # (B, 6, 3) where the foot was sent: cell centre, centre height resting, m
    rest_offset: np.ndarray  # (B, 6) m, |p_start - target|
    cell_height: np.ndarray  # (B, 6) m, the terrain's own height at the foothold cell
    features: np.ndarray  # (B, 6, 4) K1, K2, K3 of the foothold cell on the foot surface, K4 (m)
    terrain_features: np.ndarray  # (B, 6, 3) K1, K2, K3 of the cell on the terrain itself
    status: np.ndarray  # (B, 6) int8, see STATUS
    steps_simulated: int  # world-steps: B * T


def nominal_world_footholds() -> np.ndarray:
    """(6, 2) world xy of the nominal footholds of a trunk at the world centre (0, 0)."""
    return robot.NOMINAL_XY.copy()


def world_xy_to_rc(xy: np.ndarray) -> np.ndarray:
    """Nearest (row, col) cells of world points xy (..., 2) on the trial world grid."""
    return terrain_cell_of(xy, WORLD_ORIGIN, WORLD_CELL)


def world_rc_to_xy(rc: np.ndarray) -> np.ndarray:
    """World xy (..., 2) of the centres of cells (row, col) of the trial world grid."""
    rc = np.asarray(rc, np.float64)
    return np.asarray(WORLD_ORIGIN) + rc[..., ::-1] * WORLD_CELL


def primitive_batch(variants: Sequence[tuple[str, float, float]], offsets, directions) -> TrialBatch:
    """Worlds with six copies of one primitive variant each, centred under the nominal
    footholds; foot i stands at its nominal foothold + ``offsets[b, i]`` (m)."""
    from foothold.terrain import primitive

    offsets = np.asarray(offsets, np.float64)
    n = len(variants)
    if offsets.shape != (n, 6, 2):
        raise TrialError(f"offsets must be ({n}, 6, 2) metres, got {offsets.shape}")
    # a sweep's shard repeats a few hundred variants: each one's world is built once
    index, worlds = np.empty(n, np.intp), {}
    for b, variant in enumerate(variants):
        index[b] = worlds.setdefault(tuple(variant), len(worlds))
    distinct = np.zeros((len(worlds),) + WORLD_SHAPE, np.float32)
    centres = world_xy_to_rc(nominal_world_footholds())
    for (kind, height, rotation), k in worlds.items():
        patch = primitive(kind, height, rotation, cell=WORLD_CELL)
        half = patch.shape[0] // 2
        for r, c in centres:
            distinct[k, r - half:r + half + 1, c - half:c + half + 1] = patch
    return TrialBatch(heights=distinct[index], footholds=nominal_world_footholds()[None] + offsets,
                      direction=np.asarray(directions, np.float64))


def validate_batch(batch: TrialBatch) -> TrialBatch:
    """Checks a batch; every foothold becomes the centre of its nearest cell (a foot is sent to
    a cell, whose features label the sample)."""
    heights = np.asarray(batch.heights, np.float32)
    if heights.ndim != 3 or heights.shape[1:] != WORLD_SHAPE:
        raise TrialError(f"heights must be (B, {WORLD_SHAPE[0]}, {WORLD_SHAPE[1]}), got {heights.shape}")
    n = heights.shape[0]
    footholds = np.asarray(batch.footholds, np.float64)
    direction = np.asarray(batch.direction, np.float64)
    if footholds.shape != (n, 6, 2) or direction.shape != (n, 2):
        raise TrialError(f"footholds must be ({n}, 6, 2) and direction ({n}, 2); got "
                         f"{footholds.shape} and {direction.shape}")
    if not (np.all(np.isfinite(footholds)) and np.all(np.isfinite(direction))):
        raise TrialError("footholds or directions hold NaN/Inf")
    norm = np.linalg.norm(direction, axis=-1)
    if np.any(np.abs(norm - 1.0) > 1e-3):
        raise TrialError("directions must be unit xy vectors")
    lo = np.array(WORLD_ORIGIN) + FOOTHOLD_MARGIN
    hi = np.array(WORLD_ORIGIN) + (np.array(WORLD_SHAPE[::-1]) - 1) * WORLD_CELL - FOOTHOLD_MARGIN
    if np.any(footholds < lo) or np.any(footholds > hi):
        raise TrialError(f"footholds must lie within x, y in [{lo[0]:.3f}, {hi[0]:.3f}] m")
    sim.check_world_heights(heights)  # TerrainError for heights off the fixed hfield range
    footholds = world_rc_to_xy(world_xy_to_rc(footholds))
    return TrialBatch(heights, footholds, direction / norm[:, None])


@jax.jit
def _resting_centres(heights, rc):
    # world by world, as _joint_targets: a world's heights must not depend on its batch
    return jax.lax.map(lambda xs: foot_surface.centre_heights_at(xs[0], WORLD_CELL, xs[1]), (heights, rc))


def resting_heights(heights: np.ndarray, footholds: np.ndarray) -> np.ndarray:
    """(B, k) height (m) of the centre of a sphere foot resting on the terrain above the centres
    of the foothold cells ``footholds (B, k, 2)`` (``foothold.foot_surface``, exact for
    MuJoCo's height-field surface)."""
    rc = world_xy_to_rc(footholds)
    # host work: beside the accelerator's physics, the same on every machine
    return np.asarray(devices.host_map(_resting_centres, [np.asarray(heights, np.float32), rc.astype(np.int32)]),
                      np.float64)


class TrialPlan(NamedTuple):
    """Host-side open-loop plan of a batch (what every backend is fed)."""

    ctrl: np.ndarray  # (B, T, 18) rate-limited joint targets, rad
    qpos0: np.ndarray  # (B, 25)
    reachable: np.ndarray  # (B, 6) IK flag over the whole trial
    marks: tuple[int, int, int, int]  # steps: start B, end B, start A, end A
    f: np.ndarray  # (B, 6, 3) m
    foot_z: np.ndarray  # (B, 6) m: each foot's centre resting on its cell (resting_heights)


def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


@functools.partial(jax.jit, static_argnames="dt")
def _joint_targets(footholds, foot_z, trunk_z, direction, advance, lift, dt):
    """Foot points in the trunk frame along the trial -> IK -> rate limit, on the device.

    footholds (B, 6, 2), foot_z (B, 6), trunk_z (B,), direction (B, 2): world frame, m;
    advance (T,): trunk position along the direction, m; lift (T, 6): swing height, m.
    Returns ctrl (B, T, 18), the initial joint angles (B, 18) and the IK flag (B, 6) over all T.
    """
    def one_world(xs):  # one world at a time: its targets do not depend on the batch around it
        footholds, foot_z, trunk_z, direction = xs
        p_xy = footholds[None] - (advance[:, None] * direction[None])[:, None, :]  # (T, 6, 2) trunk frame
        p_z = foot_z[None] + lift - trunk_z  # (T, 6)
        q, ok = robot.leg_ik(jnp.arange(6), jnp.concatenate([p_xy, p_z[..., None]], axis=-1))
        return q.reshape(q.shape[0], 18), ok.all(axis=0)

    # XLA:CPU rounds transcendental functions differently in a vector loop's body and its tail,
    # so vectorising over worlds made a world's last bit depend on its neighbours, which a
    # sliding foot turns into millimetres (a trial run alone or in its shard differed by 1.2 mm)
    q, ok = jax.lax.map(one_world, (footholds, foot_z, trunk_z, direction))
    return robot.rate_limit(q, q[:, 0], dt), q[:, 0], ok


def plan_trials(batch: TrialBatch, config: TrialConfig) -> TrialPlan:
    """Commanded trunk and foot paths of every world -> IK -> rate-limited joint targets."""
    n = batch.heights.shape[0]
    steps = config.phase_steps()
    start, n_steps = _phase_starts(config)
    t = np.arange(n_steps)

    def ramp(phase):  # 0 before the phase, smooth 0 -> 1 during it, 1 after
        return _smooth((t + 1 - start[phase]) / steps[phase])

    # trunk progress along d: -1/2 -> +1/2 in move_b, back to -1/2 in move_a
    progress = -0.5 + ramp("move_b") - ramp("move_a")  # (T,)
    lift_a = ramp("lift_a") - ramp("lower_a")
    lift_b = ramp("swing_b_up") - ramp("lower_b") + ramp("lift_b")
    in_a = np.isin(np.arange(6), robot.TRIPODS[0])
    lift = np.where(in_a[None, :], lift_a[:, None], lift_b[:, None]) * config.lift  # (T, 6)

    foot_z = resting_heights(batch.heights, batch.footholds)  # (B, 6) foot centre resting
    ground_z = foot_z - robot.FOOT_RADIUS
    trunk_z = ground_z.mean(axis=1) + config.height
    d = batch.direction  # (B, 2)
    # the plan is host work, on the host's CPU whatever the accelerator, world by world in threads
    targets = functools.partial(_joint_targets, advance=np.asarray(progress * config.step_length, np.float32),
                                lift=np.asarray(lift, np.float32), dt=config.dt)
    ctrl, q0, ok = devices.host_map(targets, [np.asarray(batch.footholds, np.float32),
                                              np.asarray(foot_z, np.float32), np.asarray(trunk_z, np.float32),
                                              np.asarray(d, np.float32)])
    trunk0 = np.concatenate([progress[0] * config.step_length * d, trunk_z[:, None]], axis=1)
    qpos0 = np.concatenate([trunk0, np.tile([1.0, 0, 0, 0], (n, 1)), np.asarray(q0)], axis=1)
    disp = np.concatenate([config.step_length * d, np.zeros((n, 1))], axis=1)  # B's trunk move
    f = np.where(in_a[None, :, None], disp[:, None, :], -disp[:, None, :])
    return TrialPlan(ctrl=np.asarray(ctrl), qpos0=qpos0, reachable=np.asarray(ok), marks=trial_marks(config), f=f,
                     foot_z=foot_z)


def _phase_starts(config: TrialConfig) -> tuple[dict[str, int], int]:
    """First step of each phase, and the number of steps of a trial."""
    steps = config.phase_steps()
    bounds = np.cumsum([0] + list(steps.values()))
    return {name: int(b) for name, b in zip(steps, bounds[:-1])}, int(bounds[-1])


def trial_marks(config: TrialConfig) -> tuple[int, ...]:
    """The steps a trial's recording keeps (``TrialPlan.marks``)."""
    start, n_steps = _phase_starts(config)
    # loaded phase of B: from the end of its reload (after its own swing) to the end of hold B;
    # of A: from the end of its reload to the end. Not from the touchdown itself: the servos
    # still lag the swing there (3.9 mm median foot motion on flat ground after touchdown).
    return start["lift_a"] - 1, start["lower_a"] - 1, start["lift_b"] - 1, n_steps - 1


_BLOCK = np.array([(0, 0)] + list(features.RING_OFFSETS), np.int32)  # a cell and its 8 neighbours


def foothold_features(heights: np.ndarray, footholds: np.ndarray, f_dir: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K1..K4 of each foothold cell on the foot surface, (B, 6, 4): K1..K3 for its movement
    direction on ``foothold.foot_surface`` (what the sphere touches), K4 = horizontal distance
    (m) of the foothold from its nominal foothold (the primitive/local-map centre); and K1..K3 of
    the same cells on the terrain itself, (B, 6, 3)."""
    z = np.asarray(heights, np.float32)
    rc = world_xy_to_rc(footholds).astype(np.int32)  # (B, 6, 2)
    block = np.clip(rc[:, :, None, :] + _BLOCK, 0, np.array(WORLD_SHAPE) - 1)  # (B, 6, 9, 2)
    terrain = z[np.arange(z.shape[0])[:, None, None], block[..., 0], block[..., 1]]
    f = np.asarray(f_dir, np.float32)
    k4 = np.linalg.norm(footholds - nominal_world_footholds()[None], axis=-1)
    surface = devices.host_map(_resting_centres, [z, block]) - robot.FOOT_RADIUS
    with devices.on_host():
        on_surface = np.asarray(features.ring_features(surface, WORLD_CELL, f))
        on_terrain = np.asarray(features.ring_features(terrain, WORLD_CELL, f))
    return (np.concatenate([on_surface, k4[..., None]], axis=-1).astype(np.float32),
            on_terrain.astype(np.float32))


def world_model(config: TrialConfig):
    """The MuJoCo model of one trial world (WORLD_SHAPE cells of WORLD_CELL from WORLD_ORIGIN)
    with ``config``'s physics; cached by ``sim.build_model``, treat as read-only."""
    return sim.build_model(WORLD_SHAPE, WORLD_CELL, WORLD_ORIGIN, config.sim)


def rollout(model, hfield: np.ndarray, plan: TrialPlan, config: TrialConfig,
            qvel0: np.ndarray) -> sim.Recording:
    """The physics of ``run_trials``: the planned servo targets rolled out over the worlds'
    ``sim.hfield_batch`` data on ``config.backend`` with the config's physics ``config.sim``
    (benchmarks time this call)."""
    return sim.simulate(model, hfield, plan.qpos0, qvel0, plan.ctrl, plan.marks, config=config.sim,
                        backend=sim.resolve_backend(config.backend))


def rollout_async(model, hfield: np.ndarray, plan: TrialPlan, config: TrialConfig,
                  qvel0: np.ndarray) -> sim.PendingRecording:
    """:func:`rollout` handed to the engine without waiting for it (``sim.simulate_async``)."""
    return sim.simulate_async(model, hfield, plan.qpos0, qvel0, plan.ctrl, plan.marks, config=config.sim,
                              backend=sim.resolve_backend(config.backend))


class PendingTrials(NamedTuple):
    """A batch of trials whose physics runs (:func:`start_trials`); :func:`finish_trials`
    waits for it and computes the results."""

    batch: TrialBatch  # validated
    config: TrialConfig
    plan: TrialPlan
    recording: sim.PendingRecording


def prepare_trials(n_world: int, config: TrialConfig = TrialConfig()):
    """Starts building the MJX program for batches of ``n_world`` trials in the background
    (``sim.prepare_mjx``), so its compile (and, unless the caller waits for the trace, its
    tracing) overlaps the caller's planning of the first batch; returns its
    ``sim.ProgramBuild``, or None for MuJoCo C, which needs no program."""
    if sim.resolve_backend(config.backend) == "c":
        return None
    _, n_steps = _phase_starts(config)
    return sim.prepare_mjx(world_model(config), n_world, n_steps, trial_marks(config), config.sim,
                           backend=config.backend)


def run_trials(batch: TrialBatch, config: TrialConfig = TrialConfig(), *,
               initial_qvel: np.ndarray | None = None) -> TrialResult:
    """Runs one stance trial per world of ``batch`` on ``config.backend``."""
    return finish_trials(start_trials(batch, config, initial_qvel=initial_qvel))


def start_trials(batch: TrialBatch, config: TrialConfig = TrialConfig(), *,
                 initial_qvel: np.ndarray | None = None) -> PendingTrials:
    """The host half of :func:`run_trials` before the physics (checks, plan, height fields),
    then the physics handed to the engine: MJX-JAX returns while its devices work, so a
    caller can prepare the next batch meanwhile (``collect`` does)."""
    batch = validate_batch(batch)
    n = batch.heights.shape[0]
    model = world_model(config)
    qvel0 = np.zeros((n, model.nv)) if initial_qvel is None else np.asarray(initial_qvel, np.float64)
    if qvel0.shape != (n, model.nv):
        raise TrialError(f"initial_qvel must be ({n}, {model.nv}), got {qvel0.shape}")
    plan = plan_trials(batch, config)
    return PendingTrials(batch, config, plan, rollout_async(model, sim.hfield_batch(batch.heights), plan, config,
                                                            qvel0))


def finish_trials(pending: PendingTrials) -> TrialResult:
    """Waits for the physics of :func:`start_trials` and turns its recording into results."""
    batch, config, plan = pending.batch, pending.config, pending.plan
    n = batch.heights.shape[0]
    in_a = np.isin(np.arange(6), robot.TRIPODS[0])[None, :, None]
    # The features come from the batch alone: on the host while the devices run the physics
    unit = np.concatenate([batch.direction, np.zeros((n, 1))], axis=1)
    f_dir = np.where(in_a, unit[:, None, :], -unit[:, None, :])  # f's direction even when s = 0
    k1234, terrain_k123 = foothold_features(batch.heights, batch.footholds, f_dir)
    rec = pending.recording.result()

    def loaded_phase(marked):  # (B, M, 6, ...) at the marks -> (start, end) of each foot's phase
        a = in_a.reshape((1, 6) + (1,) * (marked.ndim - 3))
        return (np.where(a, marked[:, 2], marked[:, 0]).astype(np.float64),
                np.where(a, marked[:, 3], marked[:, 1]).astype(np.float64))

    p_start, p_end = loaded_phase(rec.feet)
    slide_start, slide_end = loaded_phase(rec.slide)
    path_start, path_end = loaded_phase(rec.slide_path[..., None])
    sliding = np.linalg.norm(slide_end - slide_start, axis=-1)
    sliding_path = (path_end - path_start)[..., 0]
    f_norm = np.linalg.norm(plan.f, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        slippage = np.where(f_norm > 0, sliding / f_norm, np.nan)
    target = np.concatenate([batch.footholds, plan.foot_z[..., None]], axis=-1)
    rest_offset = np.linalg.norm(p_start - target, axis=-1)

    finite = rec.finite & np.all(np.isfinite(rec.feet), axis=(1, 2, 3))
    # trunk height over its loaded feet at the end of each loaded phase: feet sliding down a
    # 4 cm bump take the trunk down with them, which is slippage, not a fall
    tripod_b, tripod_a = (list(t) for t in robot.TRIPODS[::-1])
    over_feet = np.minimum(
        rec.trunk_pos[:, 1, 2] - rec.feet[:, 1, tripod_b, 2].mean(axis=1),
        rec.trunk_pos[:, 3, 2] - rec.feet[:, 3, tripod_a, 2].mean(axis=1)) + robot.FOOT_RADIUS
    dropped = ~(over_feet >= config.height - config.fell_drop)
    tipped = rec.min_upright < np.cos(np.radians(config.fell_tilt_deg))
    status = np.full((n, 6), STATUS["ok"], np.int8)
    status[~(p_start[..., 2] - target[..., 2] <= config.rest_tolerance)] = STATUS["off_cell"]
    status[~plan.reachable] = STATUS["unreachable"]
    status[(dropped | tipped) & finite] = STATUS["fell"]
    status[~finite] = STATUS["nonfinite"]

    rc = world_xy_to_rc(batch.footholds)
    cell_height = batch.heights[np.arange(n)[:, None], rc[..., 0], rc[..., 1]].astype(np.float64)
    return TrialResult(p_start=p_start, p_end=p_end, f=plan.f, sliding=sliding, sliding_path=sliding_path,
                       slippage=slippage.astype(np.float32), target=target, rest_offset=rest_offset,
                       cell_height=cell_height, features=k1234, terrain_features=terrain_k123,
                       status=status, steps_simulated=int(n * plan.ctrl.shape[1]))
