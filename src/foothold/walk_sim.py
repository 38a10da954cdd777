"""Batched walks on MJX-JAX and MuJoCo C (SPEC §7, §8): the controller of ``foothold.walk``
driving the physics, many walkers at once, and what the walks record.

Every walker of a batch has its own terrain (hfield data and foot-centre heights; one grid shape
per batch), its own strategy (``walk.Policy``) and its own random key (``jax.random.fold_in`` of
the batch seed by the walker's index, so a walker's draws do not depend on the batch around it).
MJX runs the whole batch as one jitted program; MuJoCo C runs ``walk.plan_step`` and
``walk.track`` jitted and vmapped over the walkers between ``mujoco.rollout`` calls of one
control tick. Both integrate the sliding of each foot at its contact (``foothold.contact``).
"""

from __future__ import annotations

import contextlib
import copy
import functools
import os
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from foothold import contact, devices, gait, interrupts, robot, sim, walk
from foothold.status import STATUS


class Batch(NamedTuple):
    """The walkers of one batch (W of them), host side."""

    terrains: tuple  # W walk.WalkTerrain of one shape, cell and origin
    choices: np.ndarray  # (W,) int: walk.Policy choice of each walker
    starts: np.ndarray  # (W, 3) start pose (x, y, yaw)
    commands: np.ndarray  # (W, S, 3) per-step commands (trunk frame)
    index: np.ndarray | None = None  # (W,) int, the walker's run index: its random key (default 0..W-1)


class Walks(NamedTuple):
    """What a batch of walks recorded (W walkers, S steps, T ticks per step)."""

    cell: np.ndarray  # (W, S, 6, 2) foothold cell chosen in step s (swing legs; -1 otherwise)
    features: np.ndarray  # (W, S, 6, 4) its K1..K4
    found: np.ndarray  # (W, S, 6) bool, an admissible cell was found
    f: np.ndarray  # (W, S, 6, 3) desired foot movement of the stance legs in step s, m
    height_offset: np.ndarray  # (W, S) m
    pose0: np.ndarray  # (W, S, 3) measured trunk pose at each step's start
    slide: np.ndarray  # (W, S, 6, 3) each foot's sliding at its contact during step s, m
    slide_path: np.ndarray  # (W, S, 6) its path length, m
    qpos: np.ndarray  # (W, S, T, nq) the robot's pose after every tick (trunk: the first 7)
    min_upright: np.ndarray  # (W, S) lowest cos(tilt) of the trunk in step s
    finite: np.ndarray  # (W, S) bool, state finite through step s
    env_steps: int  # world-steps simulated


def _prepare(batch: Batch, config: walk.WalkConfig, key_seed: int):
    shapes = {(t.shape, t.cell, t.origin) for t in batch.terrains}
    if len(shapes) != 1:
        raise walk.WalkError("the walkers of one batch need terrains of one grid (shape, cell, origin)")
    (shape, cell, origin), = shapes
    z_range = walk.z_range(batch.terrains)
    model = sim.build_model(shape, cell, origin, config.sim, z_range)
    hfield = sim.hfield_batch(np.stack([t.heights for t in batch.terrains]), z_range)
    index = np.arange(len(batch.choices)) if batch.index is None else np.asarray(batch.index)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(key_seed), i))(jnp.asarray(index))
    states, qpos0 = [], []
    for w, terrain in enumerate(batch.terrains):
        state, qpos = walk.initial_state(batch.starts[w], terrain, config, keys[w])
        states.append(state)
        qpos0.append(qpos)
    state = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)
    centres = jnp.asarray(np.stack([t.centres for t in batch.terrains]))
    commands = jnp.asarray(batch.commands, jnp.float32)
    commands_next = jnp.concatenate([commands[:, 1:], jnp.zeros_like(commands[:, :1])], axis=1)
    return model, hfield, state, np.stack(qpos0), centres, (origin, cell), commands, commands_next


def run(batch: Batch, config: walk.WalkConfig, scorers: Sequence = (), *, progress: bool = True) -> Walks:
    """Walks every walker of ``batch`` on ``config.backend`` with ``scorers`` (Scorer objects)
    as choices 2, 3, ..."""
    backend = sim.resolve_backend(config.backend)
    n_choices = 2 + len(scorers)
    if np.any((batch.choices < 0) | (batch.choices >= n_choices)):
        raise walk.WalkError(f"walker choices must be in [0, {n_choices}) for {len(scorers)} scorers")
    arrays = walk.scorer_arrays(scorers)
    prepared = _prepare(batch, config, config.seed)
    if backend == "c":
        return _run_c(prepared, batch, config, arrays, progress)
    return _run_mjx(prepared, batch, config, arrays, impl=sim._mjx_impl(backend))


# --- MJX ---------------------------------------------------------------------------------------

def _run_mjx(prepared, batch, config, scorers, impl) -> Walks:
    model, hfield, state0, qpos0, centres, meta, commands, commands_next = prepared
    # walkers split over the local devices (foothold.devices), padded with copies of the last one
    mesh = devices.batch_mesh()
    sharding = devices.batch_sharding(mesh)
    n_walkers, n_steps = commands.shape[:2]
    size = devices.device_batch(n_walkers, mesh.size, jax.default_backend()) * mesh.size
    pad = devices.pad_index(0, size, n_walkers)
    go = _mjx_program(model, meta, batch, config, scorers, impl, mesh)
    inputs = (hfield, centres, state0, np.asarray(qpos0, np.float32), commands, commands_next,
              np.asarray(batch.choices, np.int32))
    out = go(*jax.tree_util.tree_map(lambda x: jax.device_put(x[pad], sharding), inputs))
    rec, slide, path, poses, up, finite = jax.tree_util.tree_map(lambda x: x[:n_walkers], out)
    cs, ticks = config.gait.control_steps, config.ticks_per_step
    return _walks(rec, slide, path, poses, up, np.cumprod(np.asarray(finite), axis=1).astype(bool),
                  n_walkers * (config.settle_ticks + n_steps * ticks) * cs)


# one jitted walk program per terrain grid, walk config, scorers, engine and mesh: a later batch
# with the same ones (of any size) runs without tracing the program again
_PROGRAMS: dict = {}
_PROGRAMS_KEPT = 4


def _mjx_program(model, meta, batch, config, scorers, impl, mesh):
    import hashlib

    from foothold import runs

    digest = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(scorers):
        leaf = np.asarray(leaf)
        digest.update(f"{leaf.dtype}{leaf.shape}".encode() + leaf.tobytes())
    key = (batch.terrains[0].shape, float(meta[1]), tuple(map(float, meta[0])), walk.z_range(batch.terrains),
           runs.config_hash(config), impl, sim.MjxSwaps.of(config.sim, impl).kernel_form(), digest.hexdigest(),
           devices.mesh_key(mesh))
    if key not in _PROGRAMS:
        while len(_PROGRAMS) >= _PROGRAMS_KEPT:
            _PROGRAMS.pop(next(iter(_PROGRAMS)))
        _PROGRAMS[key] = _build_mjx_program(model, meta, config, scorers, impl, mesh)
    return _PROGRAMS[key]


def _build_mjx_program(model, meta, config, scorers, impl, mesh):
    from mujoco import mjx

    from foothold import mjx_collision

    cs, ticks, dt = config.gait.control_steps, config.ticks_per_step, config.dt
    hot = copy.copy(model)
    hot.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_SENSOR
    if impl == "jax":
        mjx_collision.check_mjx()
    swaps = sim.MjxSwaps.of(config.sim, impl)
    swaps.check(model)
    mx = mjx.put_model(hot, impl=impl)
    sites = jnp.asarray(sim.foot_site_ids(model))
    tibias = jnp.asarray(model.site_bodyid[sim.foot_site_ids(model)])
    contacts = config.sim.mjx_contacts, config.sim.mjx_collider
    scope = (lambda: mjx_collision.use(*contacts)) if impl == "jax" else contextlib.nullcontext
    with scope():
        slots = jnp.asarray(contact.mjx_contact_slots(model, mx, impl))
    hold = contact.hold_steps(dt)
    in_axes = jax.tree_util.tree_map(lambda _: None, mx).replace(hfield_data=0)

    def one(m, centres, state, qpos, commands, commands_next, choice):
        d = mjx.make_data(m, impl=impl).replace(qpos=qpos)
        policy = walk.Policy(choice)

        def physics(d, phys, ctrl):
            def sub(carry, _):
                d, (slide, path, held), up = carry
                d = mjx.step(m, d.replace(ctrl=ctrl))
                vel, omega, found, normal = contact.mjx_foot_contacts(m, d, slots, tibias, sites)
                held, touching, normal = contact.hold_contacts(held, found, normal, hold)
                v = contact.slip_velocity(contact.FootContacts(vel, omega, normal, touching))
                up = jnp.minimum(up, sim._upright(d.qpos[3:7]))
                return (d, (slide + v * dt, path + jnp.linalg.norm(v, axis=-1) * dt, held), up), None

            (d, phys, up), _ = jax.lax.scan(sub, (d, phys, jnp.float32(1.0)), None, cs)
            return d, phys, up

        phys = (jnp.zeros((6, 3)), jnp.zeros(6), contact.initial_hold(6))
        (d, phys), _ = jax.lax.scan(lambda c, _: (physics(c[0], c[1], state.ctrl)[:2], None), (d, phys), None,
                                    config.settle_ticks)

        def gait_step(carry, xs):
            d, st, phys = carry
            cmd, cmd_next = xs
            st, rec = walk.plan_step(st, d.qpos[:3], d.qpos[3:7], d.qpos[7:], cmd, cmd_next, (centres, meta),
                                     policy, scorers, config)
            slide0, path0 = phys[0], phys[1]

            def tick(carry, i):
                d, st, phys, up = carry
                st, ctrl = walk.track(st, d.qpos[:3], d.qpos[3:7], (i + 1.0) / ticks, config)
                d, phys, u = physics(d, phys, ctrl)
                return (d, st, phys, jnp.minimum(up, u)), d.qpos

            (d, st, phys, up), poses = jax.lax.scan(tick, (d, st, phys, jnp.float32(1.0)), jnp.arange(ticks))
            finite = jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
            return (d, walk.next_step(st), phys), (rec, phys[0] - slide0, phys[1] - path0, poses, up, finite)

        _, out = jax.lax.scan(gait_step, (d, state, phys), (commands, commands_next))
        return out

    batched = jax.vmap(one, in_axes=(in_axes, 0, 0, 0, 0, 0, 0))

    def go(hfield_data, *args):
        with scope(), swaps.use(hot):  # read while tracing
            return batched(mx.replace(hfield_data=hfield_data), *args)

    return devices.batch_map(go, mesh)


def _walks(rec, slide, path, qpos, up, finite, env_steps) -> Walks:
    g = lambda x: np.asarray(x)  # noqa: E731
    return Walks(cell=g(rec.cell), features=g(rec.features), found=g(rec.found), f=g(rec.f),
                 height_offset=g(rec.height_offset), pose0=g(rec.pose0), slide=g(slide), slide_path=g(path),
                 qpos=g(qpos), min_upright=g(up), finite=g(finite), env_steps=int(env_steps))


# --- MuJoCo C ----------------------------------------------------------------------------------

def _run_c(prepared, batch, config, scorers, progress) -> Walks:
    from mujoco import rollout
    from tqdm.auto import tqdm

    model, hfield, state, qpos0, centres, meta, commands, commands_next = prepared
    # the controller runs on the host's CPU beside the engine (devices.on_host around the walk
    # below): on a GPU machine each tick's few hundred numbers would otherwise cross to the
    # device and back (walking.md, "Walks on a GPU machine")
    state, centres, commands, commands_next = jax.device_put((state, centres, commands, commands_next),
                                                             devices.host_device())
    cs, ticks, dt = config.gait.control_steps, config.ticks_per_step, config.dt
    n_walkers, n_steps = commands.shape[:2]
    models, physics_state = sim.c_worlds(model, hfield, qpos0, np.zeros((n_walkers, model.nv)), 0, n_walkers)
    nthread = min(os.cpu_count() or 1, n_walkers)
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    nq = model.nq
    layout = contact.c_sensor_layout(model)
    def plan_one(st, qpos, cmd, cmd_next, walker_centres, policy):
        return walk.plan_step(st, qpos[:3], qpos[3:7], qpos[7:], cmd, cmd_next, (walker_centres, meta), policy,
                              scorers, config)

    plan = jax.jit(jax.vmap(plan_one))
    track = jax.jit(jax.vmap(functools.partial(walk.track, config=config), in_axes=(0, 0, 0, None)))
    held = None
    slide = np.zeros((n_walkers, 6, 3))
    path = np.zeros((n_walkers, 6))
    up = np.ones(n_walkers)
    finite = np.ones(n_walkers, bool)

    def advance(pool, ctrl, n_sub):
        nonlocal physics_state, held, slide, path, up, finite
        control = np.repeat(np.asarray(ctrl, np.float64)[:, None], n_sub, axis=1)
        out, sensordata = pool.rollout(models, datas, physics_state, control)
        physics_state = out[:, -1]
        qpos = out[:, :, 1:1 + nq]
        v, held = contact.c_slip_velocity(sensordata, layout, dt, held)
        slide = slide + v.sum(axis=1) * dt
        path = path + np.linalg.norm(v, axis=-1).sum(axis=1) * dt
        up = np.minimum(up, sim._upright(qpos[:, :, 3:7]).min(axis=1))
        finite &= np.isfinite(out).all(axis=(1, 2))
        return qpos[:, -1]

    records, slides, paths, poses, ups, finites = [], [], [], [], [], []
    with rollout.Rollout(nthread=nthread) as pool, devices.on_host():
        qpos = advance(pool, state.ctrl, config.settle_ticks * cs) if config.settle_ticks else qpos0
        for k in tqdm(range(n_steps), desc="walk (MuJoCo C)", unit="step", disable=not progress, leave=False):
            interrupts.check()
            qpos_j = jnp.asarray(np.nan_to_num(qpos), jnp.float32)
            state, rec = plan(state, qpos_j, commands[:, k], commands_next[:, k], centres,
                              walk.Policy(jnp.asarray(batch.choices, jnp.int32)))
            slide0, path0 = slide.copy(), path.copy()
            up = np.ones(n_walkers)
            tick_qpos = []
            for i in range(ticks):
                measured = np.nan_to_num(qpos[:, :7]).astype(np.float32)
                state, ctrl = track(state, measured[:, :3], measured[:, 3:7], (i + 1.0) / ticks)
                qpos = advance(pool, ctrl, cs)
                tick_qpos.append(qpos.copy())
            state = walk.next_step(state)
            records.append(rec)
            slides.append(slide - slide0)
            paths.append(path - path0)
            poses.append(np.stack(tick_qpos, axis=1))
            ups.append(up.copy())
            finites.append(finite.copy())
    rec = jax.tree_util.tree_map(lambda *x: np.stack([np.asarray(v) for v in x], axis=1), *records)
    return _walks(rec, np.stack(slides, 1), np.stack(paths, 1), np.stack(poses, 1), np.stack(ups, 1),
                  np.stack(finites, 1), n_walkers * (config.settle_ticks + n_steps * ticks) * cs)


# --- per-stance samples ------------------------------------------------------------------------

class Stances(NamedTuple):
    """One row per stance of a foot on a chosen foothold (flattened over walkers, steps, legs)."""

    walker: np.ndarray  # int
    step: np.ndarray  # int: the stance's step (the foothold was chosen in step - 1)
    leg: np.ndarray  # int
    cell: np.ndarray  # (N, 2) int, terrain grid (row, col)
    features: np.ndarray  # (N, 4) K1..K4
    f: np.ndarray  # (N, 3) m
    sliding: np.ndarray  # m
    sliding_path: np.ndarray  # m
    slippage: np.ndarray  # sliding / |f|
    status: np.ndarray  # int8, foothold.status.STATUS


def stances(walks: Walks, config: walk.WalkConfig) -> Stances:
    """Every stance that follows a foothold choice: a foot chosen (swinging) in step s - 1 stands
    in step s. Status: ok; unreachable (no admissible cell: it kept its expected foothold); fell
    (the trunk tilted beyond ``config.fell_tilt_deg`` in or before that step); nonfinite."""
    n_walkers, n_steps = walks.found.shape[:2]
    tipped = np.maximum.accumulate(walks.min_upright < np.cos(np.radians(config.fell_tilt_deg)), axis=1)
    rows = []
    for s in range(1, n_steps):
        legs = np.flatnonzero(np.asarray(gait.swinging(s - 1)))
        for leg in legs:
            rows.append((s, leg))
    steps = np.array([r[0] for r in rows])
    legs = np.array([r[1] for r in rows])
    w = np.repeat(np.arange(n_walkers), len(rows))
    s = np.tile(steps, n_walkers)
    leg = np.tile(legs, n_walkers)
    sliding = np.linalg.norm(walks.slide[w, s, leg], axis=-1)
    f = walks.f[w, s, leg]
    f_norm = np.linalg.norm(f, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        slippage = np.where(f_norm > 0, sliding / f_norm, np.nan)
    status = np.full(w.shape, STATUS["ok"], np.int8)
    status[~walks.found[w, s - 1, leg]] = STATUS["unreachable"]
    status[tipped[w, s]] = STATUS["fell"]
    status[~walks.finite[w, s]] = STATUS["nonfinite"]
    return Stances(walker=w, step=s, leg=leg, cell=walks.cell[w, s - 1, leg], features=walks.features[w, s - 1, leg],
                   f=f, sliding=sliding, sliding_path=walks.slide_path[w, s, leg], slippage=slippage, status=status)


def accumulated(walks: Walks, rows: Stances) -> tuple[np.ndarray, np.ndarray]:
    """(W, S) accumulated slippage and sliding (m) per step: after step s, the sum over steps
    <= s of the mean slippage of that step's stance feet, and of their total sliding (m)."""
    n_walkers, n_steps = walks.found.shape[:2]
    per_step = np.zeros((n_walkers, n_steps))
    per_step_m = np.zeros((n_walkers, n_steps))
    counts = np.zeros((n_walkers, n_steps))
    keep = rows.status != STATUS["nonfinite"]
    np.add.at(per_step, (rows.walker[keep], rows.step[keep]), rows.slippage[keep])
    np.add.at(per_step_m, (rows.walker[keep], rows.step[keep]), rows.sliding[keep])
    np.add.at(counts, (rows.walker[keep], rows.step[keep]), 1)
    mean = np.divide(per_step, counts, out=np.zeros_like(per_step), where=counts > 0)
    return np.cumsum(mean, axis=1), np.cumsum(per_step_m, axis=1)
