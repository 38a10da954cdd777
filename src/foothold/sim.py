"""Simulation backends for batched stance trials (SPEC §4, §8).

One scene: the Ragno model of ``mjcf/ragno.xml`` plus one height-field geom covering a fixed
world grid. Every world of a batch shares the compiled model; only ``hfield_data`` differs, and
its vertical map is FIXED (``Z_MIN``, ``Z_ELEVATION``) so that the same normalised data mean the
same metres in every world.

Engines behind :func:`simulate` (open-loop joint targets in, recordings at marked steps out):

- ``"c"``: MuJoCo C through ``mujoco.rollout`` (one MjModel per world, one thread per core);
  the reference and the fast CPU path. Auto-reset on instability is disabled so that a world that
  blows up shows NaN instead of silently restarting.
- ``"mjx"``: MJX-JAX. ``vmap`` over an ``in_axes`` Model pytree in which only ``hfield_data`` is
  batched; the time loop is one jitted ``lax.scan``. On XLA:CPU batches run in chunks of
  ``MJX_CPU_CHUNK[collider]`` worlds (larger vmapped batches hang there), padded to one fixed
  shape so one compile serves all.
- ``"warp"``: MJX with ``impl="warp"`` where ``warp`` is importable (not installed on the
  development machine, so this path is untested there).
- ``"auto"``: MJX-JAX when ``jax.default_backend() == "gpu"``, MuJoCo C otherwise.

Only what trials need is recorded: foot centres and trunk pose at marked steps, the lowest trunk
height and the largest tilt over the run, and a finiteness flag. Recorded step ``k`` holds the
foot positions of the kinematics computed in step ``k`` (before its integration; MuJoCo's sensor
convention) and the trunk pose after it, identically in both engines.
"""

from __future__ import annotations

import contextlib
import concurrent.futures as _futures
import contextvars
import dataclasses
import functools
import os
from pathlib import Path
from typing import Callable, NamedTuple

import mujoco
import numpy as np

from foothold import contact, interrupts, robot
from foothold.terrain import Terrain, TerrainError, to_hfield

MJCF_PATH = Path(__file__).resolve().parents[2] / "mjcf" / "ragno.xml"
Z_MIN = -0.05  # m, lowest height any trial world may hold
Z_ELEVATION = 0.10  # m, so world heights span [-0.05, 0.05]
HFIELD_BASE = 0.02  # m, depth of the hfield box below Z_MIN
# Worlds per MJX chunk on XLA:CPU, per collider: larger vmapped batches hang there (128 with the
# prism collider, already 64 with the "surface" one)
MJX_CPU_CHUNK = {"prisms": 64, "surface": 32}
BACKENDS = ("auto", "c", "mjx", "warp")


def engine(backend: str) -> str:
    """What produces the contacts of a resolved backend: recorded in sweep manifests, where a
    sweep refuses to resume across a change. The MJX-JAX tag carries
    ``foothold.mjx_collision.COLLIDER_VERSION``, which changes whenever that collider's output does."""
    if backend == "mjx":
        from foothold.mjx_collision import COLLIDER_VERSION

        return f"mjx-jax+foothold.mjx_collision/{COLLIDER_VERSION}"
    if backend not in ("c", "warp"):
        raise BackendError(f"no engine for backend {backend!r}; resolve it first (resolve_backend)")
    return {"c": "mujoco-c", "warp": "mjx-warp"}[backend]


class BackendError(ValueError):
    """Unknown backend or one that is not available here (e.g. warp not installed)."""


class ModelConfigError(ValueError):
    """A model and the SimConfig passed beside it disagree (it was built from another config)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class SimConfig:
    """Physics settings of the trial scene (see docs/design/physics.md for the measurements)."""

    dt: float = 0.002  # s, SPEC §1
    friction: float = 1.0  # rubber foot on wood or stone (0.6 and 0.8 measured: docs/design/physics.md)
    solref: tuple[float, float] = (0.005, 1.0)  # contact time constant (s), damping ratio
    solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)
    cone: str = "pyramidal"  # elliptic with impratio 10 was erratic on the prototype (SPEC §4)
    impratio: float = 10.0
    iterations: int = 10
    ls_iterations: int = 5
    tolerance: float = 1e-8  # solver stop on relative cost improvement (MuJoCo's default)
    joint_limits: bool = True  # False drops the 18 joint-limit rows from the constraint problem
    mjx_contacts: int = 4  # contacts per foot in MJX-JAX (4 or 2, foothold.mjx_collision); C: its own
    mjx_collider: str = "prisms"  # MJX-JAX sphere-hfield test: "prisms" (MJX's, fixed) or "surface"
    mjx_gathers: bool = False  # MJX-JAX tree sums and hinge quaternions without scatters (foothold.mjx_gathers)
    mjx_tree: bool = False  # MJX-JAX dense factorisations as MuJoCo's tree-sparse LDL' (foothold.mjx_tree; Pallas kernels on a GPU)
    mjx_linesearch: bool = False  # MJX-JAX Newton line search as one Pallas kernel on a GPU (foothold.mjx_linesearch)
    mjx_newton: bool = False  # MJX-JAX Newton direction (Hessian, factor, solve) as one Pallas kernel on a GPU (foothold.mjx_newton)

    def __post_init__(self):
        if not (np.isfinite(self.dt) and 0 < self.dt <= 0.01):
            raise ValueError(f"dt must be in (0, 0.01] s, got {self.dt}")
        if self.cone not in ("pyramidal", "elliptic"):
            raise ValueError(f"cone must be 'pyramidal' or 'elliptic', got {self.cone!r}")
        if self.friction <= 0 or self.impratio < 1:
            raise ValueError("friction must be > 0 and impratio >= 1")
        if not (self.iterations >= 1 and self.ls_iterations >= 1 and 0 <= self.tolerance < 1):
            raise ValueError("iterations and ls_iterations must be >= 1 and tolerance in [0, 1)")
        if self.mjx_contacts not in (2, 4):
            raise ValueError(f"mjx_contacts must be 2 or 4, got {self.mjx_contacts}")
        if self.mjx_collider not in ("prisms", "surface"):
            raise ValueError(f"mjx_collider must be 'prisms' or 'surface', got {self.mjx_collider!r}")
        for name in ("mjx_gathers", "mjx_tree", "mjx_linesearch", "mjx_newton"):
            value = getattr(self, name)
            if isinstance(value, str) or value not in (True, False):
                raise ValueError(f"{name} must be True or False (or 1 or 0), got {value!r}")
            object.__setattr__(self, name, bool(value))  # --set mjx_gathers=1 hashes as True
        if self.solref[0] < 2 * self.dt:
            raise ValueError(f"solref time constant {self.solref[0]} s is below 2 dt = {2 * self.dt} s")


class MjxSwaps(NamedTuple):
    """Which of foothold's replacements for parts of MJX-JAX a program is traced with
    (:mod:`foothold.mjx_gathers`, :mod:`foothold.mjx_tree`, :mod:`foothold.mjx_linesearch`,
    :mod:`foothold.mjx_newton`):
    what sweeps and walks build from a :class:`SimConfig` with :meth:`of`, check with
    :meth:`check` before tracing, and trace inside :meth:`use`."""

    gathers: bool = False
    tree: bool = False
    linesearch: bool = False
    newton: bool = False

    @classmethod
    def of(cls, config: SimConfig, impl: str) -> MjxSwaps:
        """The swaps ``config`` asks for under MJX ``impl``: none for MJX-Warp (its own kernels)."""
        if impl != "jax":
            return cls()
        return cls(config.mjx_gathers, config.mjx_tree, config.mjx_linesearch, config.mjx_newton)

    def check(self, model: mujoco.MjModel) -> None:
        """Refuses, before anything is traced, an installed MJX whose swapped functions changed
        (``mjx_collision.MJXChangedError``) and a ``model`` a swap does not treat."""
        from foothold import mjx_gathers, mjx_linesearch, mjx_newton, mjx_tree

        if self.gathers:
            mjx_gathers.check_mjx()
        for on, module in ((self.tree, mjx_tree), (self.linesearch, mjx_linesearch), (self.newton, mjx_newton)):
            if on:
                module.check_mjx()
                module.check_model(model)

    def kernel_form(self) -> str | None:
        """The form (``mjx_collision.kernel_form`` of ``"auto"``: ``"pallas"``, ``"xla"`` or
        None, MJX's own) that the kernel swaps that are on trace with now, None without them:
        part of a kept program's key, so that a program traced in one form is not served for
        another (``mjx_collision.xla_off_gpu``)."""
        if not (self.linesearch or self.newton):
            return None
        from foothold import mjx_collision

        return mjx_collision.kernel_form("auto", ("auto",))

    @contextlib.contextmanager
    def use(self, model: mujoco.MjModel):
        """Inside the block (in its thread), MJX is traced with the swaps that are on, for
        ``model`` (the model MJX was given); MJX's own functions are back when it ends."""
        from foothold import mjx_gathers, mjx_linesearch, mjx_newton, mjx_tree

        with (mjx_gathers.use(self.gathers), mjx_tree.use(model if self.tree else None),
              mjx_linesearch.use(model if self.linesearch else None), mjx_newton.use(model if self.newton else None)):
            yield


class Recording(NamedTuple):
    """What a batched rollout returns (B worlds, M marked steps)."""

    feet: np.ndarray  # (B, M, 6, 3) foot centres, world frame, m
    trunk_pos: np.ndarray  # (B, M, 3) world frame, m
    trunk_quat: np.ndarray  # (B, M, 4) w, x, y, z
    slide: np.ndarray  # (B, M, 6, 3) each foot's sliding at its contacts since step 0, world, m
    slide_path: np.ndarray  # (B, M, 6) path length of that sliding since step 0, m
    min_trunk_z: np.ndarray  # (B,) lowest trunk centre height over the run, world z, m
    min_upright: np.ndarray  # (B,) lowest z component of the trunk's z axis (cos of tilt)
    finite: np.ndarray  # (B,) bool: state stayed finite the whole run


def resolve_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise BackendError(f"unknown backend {backend!r}; choose one of {BACKENDS}")
    if backend == "auto":
        import jax

        return "mjx" if jax.default_backend() == "gpu" else "c"
    if backend == "warp":
        try:
            import warp  # noqa: F401
        except ImportError as exc:
            raise BackendError(
                "backend 'warp' needs the warp-lang package (MJX impl='warp'), which is not installed"
            ) from exc
    return backend


Z_RANGE = (Z_MIN, Z_MIN + Z_ELEVATION)  # m, the trial worlds' vertical map


def build_spec(world_shape: tuple[int, int], cell: float, origin: tuple[float, float],
               config: SimConfig = SimConfig(), z_range: tuple[float, float] = Z_RANGE) -> mujoco.MjSpec:
    """Robot + one flat hfield over the world grid (rows = +y, cols = +x, cell centres = hfield
    vertices), with the contact settings of ``config`` on both the feet and the terrain;
    ``z_range`` (m) is the fixed vertical map every world's heights must lie in."""
    rows, cols = world_shape
    spec = mujoco.MjSpec.from_file(str(MJCF_PATH))
    spec.option.timestep = config.dt
    spec.option.cone = (mujoco.mjtCone.mjCONE_PYRAMIDAL if config.cone == "pyramidal"
                        else mujoco.mjtCone.mjCONE_ELLIPTIC)
    spec.option.impratio = config.impratio
    spec.option.iterations = config.iterations
    spec.option.ls_iterations = config.ls_iterations
    spec.option.tolerance = config.tolerance
    if not config.joint_limits:
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_LIMIT
    flat = Terrain(z=np.zeros((rows, cols), np.float32), cell=cell, origin=origin)
    hf = to_hfield(flat, z_min=z_range[0], elevation=z_range[1] - z_range[0], base=HFIELD_BASE)
    asset = spec.add_hfield()
    asset.name = "terrain"
    asset.nrow, asset.ncol = rows, cols
    asset.size = list(hf.size)
    asset.userdata = hf.data.ravel().tolist()
    contact = dict(friction=[config.friction, 0.005, 0.0001], solref=list(config.solref),
                   solimp=list(config.solimp) + [0.5, 2.0])
    spec.worldbody.add_geom(
        name="terrain", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="terrain",
        pos=list(hf.pos), contype=1, conaffinity=0, condim=3, **contact)
    for leg in robot.LEGS:
        foot = spec.geom(f"{leg}_foot")
        foot.friction, foot.solref, foot.solimp = contact["friction"], contact["solref"], contact["solimp"]
    return spec


@functools.lru_cache(maxsize=8)
def build_model(world_shape: tuple[int, int], cell: float, origin: tuple[float, float],
                config: SimConfig = SimConfig(), z_range: tuple[float, float] = Z_RANGE) -> mujoco.MjModel:
    """Compiled scene (cached; treat as read-only, copy before changing hfield data)."""
    model = build_spec(tuple(world_shape), float(cell), tuple(origin), config,
                       tuple(float(v) for v in z_range)).compile()
    model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
    return model


def check_world_heights(heights: np.ndarray, z_range: tuple[float, float] = Z_RANGE) -> np.ndarray:
    """Checks world heights ``(B, rows, cols)`` (m) against the fixed vertical map ``z_range``;
    raises :class:`TerrainError` for NaN/Inf or heights outside it."""
    z = np.asarray(heights)
    if z.ndim != 3:
        raise TerrainError(f"world heights must be (B, rows, cols), got shape {z.shape}")
    finite, lo, hi = _height_stats(z)
    if not finite:
        raise TerrainError("world heights hold NaN/Inf")
    if lo < z_range[0] - 1e-7 or hi > z_range[1] + 1e-7:
        raise TerrainError(f"world heights [{lo:.4f}, {hi:.4f}] m fall outside the fixed hfield "
                           f"range [{z_range[0]}, {z_range[1]}] m")
    return z


def _height_stats(z: np.ndarray) -> tuple[bool, float, float]:
    """Whether every height of ``z`` (B, rows, cols) is finite, and their min and max, world by
    world in blocks of :data:`HFIELD_BLOCK` on the host's threads (``devices.host_map``; numpy
    releases the GIL), since a GPU shard's heights are a gigabyte that one thread would read
    three times."""
    from foothold import devices

    if z.shape[0] == 0:  # numpy's own ValueError (no min of nothing), as the checks have always raised
        return True, float(z.min()), float(z.max())

    def stats(block: np.ndarray):
        flat = block.reshape(block.shape[0], -1)
        return np.isfinite(flat).all(axis=1), flat.min(axis=1), flat.max(axis=1)

    finite, lo, hi = devices.host_map(stats, [z], chunk=HFIELD_BLOCK)
    return bool(finite.all()), float(lo.min()), float(hi.max())


def hfield_batch(heights: np.ndarray, z_range: tuple[float, float] = Z_RANGE) -> np.ndarray:
    """World heights ``(B, rows, cols)`` (m) -> normalised hfield data ``(B, rows * cols)``
    float32 on the fixed vertical map ``z_range`` (checked by :func:`check_world_heights`)."""
    from foothold import devices

    z = check_world_heights(heights, z_range)

    def normalised(block: np.ndarray) -> np.ndarray:  # numpy releases the GIL: blocks in parallel, the same bits
        block = block.astype(np.float64)
        block -= z_range[0]
        block /= z_range[1] - z_range[0]
        np.clip(block, 0.0, 1.0, out=block)
        return block.astype(np.float32).reshape(block.shape[0], -1)

    return devices.host_map(normalised, [z], chunk=HFIELD_BLOCK)


HFIELD_BLOCK = 256  # worlds per block of hfield_batch (a GPU shard has thousands: its host prepares them)


def foot_site_ids(model: mujoco.MjModel) -> np.ndarray:
    return np.array([model.site(f"foot_{leg}").id for leg in robot.LEGS])


def simulate(model: mujoco.MjModel, hfield: np.ndarray, qpos0: np.ndarray, qvel0: np.ndarray,
             ctrl: np.ndarray, marks: tuple[int, ...], config: SimConfig,
             backend: str = "auto") -> Recording:
    """Rolls out ``B`` worlds: hfield data ``(B, nhfield)``, initial ``qpos0 (B, nq)``,
    ``qvel0 (B, nv)``, joint targets ``ctrl (B, T, nu)``; records at step indices ``marks``.
    ``config`` is the physics ``model`` was built with (:func:`build_model`); MJX-JAX also takes
    its contacts per foot-terrain pair and sphere-hfield test from it (foothold.mjx_collision;
    MuJoCo C keeps its own)."""
    return simulate_async(model, hfield, qpos0, qvel0, ctrl, marks, config, backend).result()


_BARS = contextvars.ContextVar("foothold_sim_bars", default=True)


@contextlib.contextmanager
def progress_bars(enabled: bool):
    """The engines' own progress bars ("MuJoCo C rollout", "MJX rollout") on or off for the
    :func:`simulate_async` calls made inside, in this thread or context (``--no-progress``)."""
    token = _BARS.set(bool(enabled))
    try:
        yield
    finally:
        _BARS.reset(token)


def simulate_async(model: mujoco.MjModel, hfield: np.ndarray, qpos0: np.ndarray, qvel0: np.ndarray,
                   ctrl: np.ndarray, marks: tuple[int, ...], config: SimConfig,
                   backend: str = "auto") -> "PendingRecording":
    """:func:`simulate`, returning as soon as the work is handed to the engine: MJX-JAX batches
    run on the devices while the caller goes on (``.result()`` waits); MuJoCo C, which has the
    host's cores to itself, runs inside ``.result()``."""
    backend = resolve_backend(backend)
    check_model_config(model, config)
    ctrl = np.asarray(ctrl, np.float32)
    n_world, n_steps, _ = ctrl.shape
    marks = _checked_marks(marks, n_steps)
    if hfield.shape != (n_world, model.nhfielddata):
        raise ValueError(f"hfield data must be ({n_world}, {model.nhfielddata}), got {hfield.shape}")
    bars = _BARS.get()  # read here: the work may run in another thread
    if backend == "c":  # run when its result is asked for: the caller's host work comes first
        return PendingRecording(lambda: _simulate_c(model, hfield, qpos0, qvel0, ctrl, marks, bars=bars))
    return _simulate_mjx(model, hfield, qpos0, qvel0, ctrl, marks, impl=_mjx_impl(backend),
                         contacts=config.mjx_contacts, collider=config.mjx_collider,
                         swaps=MjxSwaps.of(config, _mjx_impl(backend)), bars=bars)


def _checked_marks(marks, n_steps: int) -> tuple[int, ...]:
    """The recorded steps as ints; ValueError for one outside the ``n_steps`` steps."""
    marks = tuple(int(k) for k in marks)
    if any(k < 0 or k >= n_steps for k in marks):
        raise ValueError(f"marks {marks} fall outside the {n_steps} steps")
    return marks


def _mjx_impl(backend: str) -> str:
    """MJX's ``impl`` of a resolved MJX backend: "jax" for MJX-JAX, "warp" for MJX-Warp."""
    return "jax" if backend == "mjx" else "warp"


def check_model_config(model: mujoco.MjModel, config: SimConfig) -> None:
    """Raises :class:`ModelConfigError` naming the first solver option in which ``model``
    differs from ``config`` (a model built with another physics config than the one passed)."""
    limits_on = not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_LIMIT
    cone = "pyramidal" if model.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL else "elliptic"
    built = dict(dt=model.opt.timestep, iterations=model.opt.iterations,
                 ls_iterations=model.opt.ls_iterations, tolerance=model.opt.tolerance,
                 impratio=model.opt.impratio, cone=cone, joint_limits=limits_on)
    for name, value in built.items():
        want = getattr(config, name)
        if value != want and not (isinstance(want, float) and np.isclose(value, want, rtol=1e-12, atol=0)):
            raise ModelConfigError(f"the model was built with {name} = {value!r}, the SimConfig "
                                   f"passed has {want!r}; build it from the same config")


# --- MuJoCo C --------------------------------------------------------------------------------

C_CHUNK = 64  # the most worlds per mujoco.rollout call (one MjModel copy each, one recording per call)
C_MIN_CALL = 4  # the fewest, but where the batch itself is smaller


def _simulate_c(model, hfield, qpos0, qvel0, ctrl, marks, chunk: int = C_CHUNK,
                threads: int | None = None, bars: bool = True) -> Recording:
    """One worker thread per core, each with its own MjData, takes the next batch of worlds
    from a shared list, writes their terrains into the MjModel copies it keeps, simulates them
    (``mujoco.rollout`` runs without the GIL, into output arrays the thread keeps too) and
    turns its recording into slides and marks, then takes the next. The
    batches shrink towards the end (:func:`_c_calls`), so the cores finish together, and the
    host work of one core overlaps the engine on the others instead of taking a core from
    them (docs/design/physics.md §3). A world's bits depend neither on its batch nor on the
    thread that ran it."""
    import queue
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from mujoco import rollout
    from tqdm import tqdm

    n_world = ctrl.shape[0]
    threads = threads or os.cpu_count() or 1
    layout = contact.c_sensor_layout(model)
    marks_arr = np.asarray(marks)
    calls = _c_calls(n_world, threads, chunk)
    todo = queue.SimpleQueue()
    for i in range(len(calls)):
        todo.put(i)
    parts: list = [None] * len(calls)
    failed = threading.Event()
    n_step, n_state = ctrl.shape[1], mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS.value)
    largest = max(stop - start for start, stop in calls)
    bar = tqdm(total=n_world, desc="MuJoCo C rollout", unit="world", disable=not bars or n_world <= chunk,
               leave=False)

    def worker():
        data = mujoco.MjData(model)
        # the thread's input and output buffers, written by each of its calls in turn: fresh ones
        # would be mapped and faulted in again every call (physics.md §6); the recording copies
        # what it keeps
        state_buf = np.empty((largest, n_step, n_state))
        sensor_buf = np.empty((largest, n_step, model.nsensordata))
        ctrl_buf = np.empty((largest,) + ctrl.shape[1:])  # float64, as mujoco.rollout takes it
        copies: list = []  # the thread's MjModel copies, given each call's terrains by c_worlds
        try:
            while not failed.is_set():
                try:
                    i = todo.get_nowait()
                except queue.Empty:
                    return
                start, stop = calls[i]
                models, states = c_worlds(model, hfield, qpos0, qvel0, start, stop, copies)
                # every world starts with a cold solver (as mj_resetData leaves it): the thread's
                # MjData would otherwise carry the last world's warmstart into the next one
                ctrl_w = ctrl_buf[:stop - start]
                ctrl_w[...] = ctrl[start:stop]
                state, sensordata = rollout.rollout(models, data, states, ctrl_w,
                                                    initial_warmstart=np.zeros((stop - start, model.nv)),
                                                    state=state_buf[:stop - start],
                                                    sensordata=sensor_buf[:stop - start])
                parts[i] = _c_recording(state, sensordata, model, layout, marks_arr)
                bar.update(stop - start)
        except BaseException:
            failed.set()  # the other workers stop after their current call
            raise

    try:
        with ThreadPoolExecutor(threads, thread_name_prefix="foothold-c") as pool:
            try:  # a Ctrl-C or an error: the workers stop after their current call
                interrupts.wait([pool.submit(worker) for _ in range(threads)])
            except BaseException:
                failed.set()
                raise
    finally:
        bar.close()
    return Recording(*(np.concatenate(f, axis=0) for f in zip(*parts)))


def _c_calls(n_world: int, threads: int, chunk: int = C_CHUNK) -> list[tuple[int, int]]:
    """(start, stop) of the rollout calls of :func:`_simulate_c`, in order: each takes half of
    one thread's share of the worlds left, within ``C_MIN_CALL`` to ``chunk`` worlds, so the
    calls that end the batch are small and no core waits long for another's last one; a rest
    smaller than ``C_MIN_CALL`` joins the call before it."""
    calls, start = [], 0
    while start < n_world:
        left = n_world - start
        size = min(chunk, max(C_MIN_CALL, -(-left // (2 * threads))))
        if left - size < C_MIN_CALL:
            size = left
        calls.append((start, start + size))
        start += size
    return calls


def c_worlds(model, hfield, qpos0, qvel0, start: int, stop: int,
             reuse: list | None = None) -> tuple[list, np.ndarray]:
    """The MjModel copies (each with its world's terrain) and full-physics start states of
    worlds ``start .. stop - 1``. With ``reuse``, a list of copies of ``model`` that the caller
    keeps between calls, its first copies get the worlds' terrains (the copies differ only in
    ``hfield_data``, which nothing derives from) and the list grows where it is too short."""
    spec_full = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
    d = mujoco.MjData(model)
    models, states = [], []
    if reuse is not None:
        reuse.extend(_copy_model(model) for _ in range(stop - start - len(reuse)))
    for w in range(start, stop):
        m = _copy_model(model) if reuse is None else reuse[w - start]
        m.hfield_data[:] = hfield[w]
        models.append(m)
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:] = qpos0[w], qvel0[w]
        state = np.empty(mujoco.mj_stateSize(m, spec_full))
        mujoco.mj_getState(m, d, state, spec_full)
        states.append(state)
    return models, np.array(states)


def _c_recording(state, sensordata, model, layout, marks) -> Recording:
    """One call's :class:`Recording` from ``mujoco.rollout``'s states and sensor data."""
    qpos = state[:, :, 1:1 + model.nq]  # FULLPHYSICS starts with time, then qpos
    finite = np.all(np.isfinite(state), axis=(1, 2))
    trunk_z = qpos[:, :, 2]
    upright = _upright(qpos[:, :, 3:7])
    slide, slide_path = _slide_at_marks(
        contact.c_slip_velocity32(sensordata, layout, model.opt.timestep)[0], model.opt.timestep, marks)
    return Recording(
        feet=sensordata[:, marks][:, :, layout["pos"]],
        slide=slide,
        slide_path=slide_path,
        trunk_pos=qpos[:, marks, 0:3],
        trunk_quat=qpos[:, marks, 3:7],
        min_trunk_z=np.where(finite, trunk_z.min(axis=1), np.nan),
        min_upright=np.where(finite, upright.min(axis=1), np.nan),
        finite=finite,
    )


def _slide_at_marks(slip_velocity: np.ndarray, dt: float, marks) -> tuple[np.ndarray, np.ndarray]:
    """Sliding (B, M, 6, 3) and its path length (B, M, 6) from step 0 through each of the steps
    ``marks``, m, from float32 sliding velocities (B, T, 6, 3) m/s cast to float64 (rectangle
    rule: step k's velocity over its dt): the bits of ``np.cumsum(v * dt)`` and of
    ``np.cumsum(np.linalg.norm(v, axis=-1) * dt)`` over whole arrays, computed world by world in
    buffers that stay in the cache (the whole arrays' temporaries cost as much as the
    arithmetic, physics.md §6), the squares summed in ``np.linalg.norm``'s order."""
    n, marks = slip_velocity.shape[0], np.asarray(marks)
    v = np.empty(slip_velocity.shape[1:])  # (T, 6, 3)
    sq, slide_w, path_w = np.empty_like(v), np.empty_like(v), np.empty(v.shape[:-1])
    slide, path = np.empty((n, marks.size) + v.shape[1:]), np.empty((n, marks.size) + v.shape[1:-1])
    for w in range(n):
        v[...] = slip_velocity[w]  # float32 -> float64: exact
        np.multiply(v, dt, out=slide_w)
        np.cumsum(slide_w, axis=0, out=slide_w)
        np.square(v, out=sq)
        np.add(sq[..., 0], sq[..., 1], out=path_w)
        path_w += sq[..., 2]
        np.sqrt(path_w, out=path_w)
        path_w *= dt
        np.cumsum(path_w, axis=0, out=path_w)
        slide[w], path[w] = slide_w[marks], path_w[marks]
    return slide, path


def _chunks(n_world: int, chunk: int, desc: str, bars: bool = True):
    """Chunk starts, with a progress bar when there is more than one chunk (and ``bars``)."""
    from tqdm import tqdm

    starts = range(0, n_world, chunk)
    return tqdm(starts, desc=desc, unit="chunk", disable=not bars or len(starts) <= 1, leave=False)


def _copy_model(model):
    import copy

    return copy.copy(model)


def _upright(quat):
    """z component of the body z axis for unit quaternions (w, x, y, z): 1 - 2 (x² + y²)."""
    return 1.0 - 2.0 * (quat[..., 1] ** 2 + quat[..., 2] ** 2)


# --- MJX -------------------------------------------------------------------------------------

class PendingRecording:
    """A rollout under way: :meth:`result` waits for it and returns the :class:`Recording`
    (once; later calls return the same one). MJX-JAX hands its batches to the MJX thread
    (:func:`_mjx_thread`) and returns at once, so the host can plan the next batch meanwhile;
    MuJoCo C runs in :meth:`result`."""

    def __init__(self, finish: Callable[[], Recording]):
        self._finish, self._result = finish, None

    def result(self) -> Recording:
        if self._result is None:
            self._result, self._finish = self._finish(), None
        return self._result


_MJX_THREAD: list = []  # the one thread that hands MJX-JAX programs to the devices (created on first use)


def _mjx_thread():
    """The process's MJX thread. A GPU rollout keeps the thread that launched it until the
    devices are done (measured: docs/design/physics.md §6), so programs are launched from this
    thread, in order, and the caller's thread stays free to prepare the next batch meanwhile."""
    from concurrent.futures import ThreadPoolExecutor

    if not _MJX_THREAD:
        _MJX_THREAD.append(ThreadPoolExecutor(1, thread_name_prefix="foothold-mjx"))
    return _MJX_THREAD[0]


def cancel_pending_mjx() -> None:
    """Drops the MJX programs queued in the MJX thread and not started (a sweep interrupted by
    an error or Ctrl-C); the one running finishes, since the process waits for it at exit."""
    if _MJX_THREAD:
        _MJX_THREAD.pop().shutdown(wait=False, cancel_futures=True)


def _mjx_chunk(n_world: int, collider: str, mesh) -> int:
    """Worlds per program call of an ``n_world`` batch over ``mesh`` (see :func:`_simulate_mjx`)."""
    import jax

    from foothold import devices

    return devices.device_batch(n_world, mesh.size, jax.default_backend(), MJX_CPU_CHUNK[collider]) * mesh.size


class ProgramBuild(NamedTuple):
    """What :func:`prepare_mjx` started: ``built``, the ``Future`` of the whole build, and
    ``traced``, a ``Future`` done once the program is traced and lowered (or the build
    failed, with its error), i.e. when only XLA's compile, which leaves Python's lock free, is
    left."""

    built: _futures.Future
    traced: _futures.Future

    def wait_traced(self) -> None:
        """Waits until the program is traced and lowered, raising the build's error if it
        failed first (and a Ctrl-C, as :func:`interrupts.wait` does)."""
        interrupts.wait([self.traced])


def prepare_mjx(model: mujoco.MjModel, n_world: int, n_steps: int, marks: tuple[int, ...], config: SimConfig,
                backend: str = "mjx") -> ProgramBuild:
    """Starts building the MJX program that :func:`simulate_async` will run for batches of
    ``n_world`` worlds of ``n_steps`` (tracing, compiling or loading it from the persistent
    cache) in the MJX thread, and returns at once: the caller prepares its first batch
    meanwhile, and that batch's rollout, queued behind, starts once the program is ready.
    Returns the :class:`ProgramBuild` (its errors also surface in the first rollout's
    ``result``). The trace is Python and holds Python's lock: a caller whose planning is
    Python too may wait for ``traced`` first and plan beside the compile only (``collect``
    does; physics.md §6)."""
    from foothold import devices

    backend = resolve_backend(backend)
    if backend == "c":
        raise ValueError("prepare_mjx builds MJX programs; MuJoCo C needs none")
    check_model_config(model, config)
    marks = _checked_marks(marks, n_steps)
    mesh = devices.batch_mesh()
    chunk = _mjx_chunk(n_world, config.mjx_collider, mesh)
    traced = _futures.Future()
    built = _mjx_thread().submit(_mjx_runner, model, int(n_steps), marks, chunk, _mjx_impl(backend),
                                 config.mjx_contacts, config.mjx_collider, mesh,
                                 swaps=MjxSwaps.of(config, _mjx_impl(backend)), traced=traced)
    built.add_done_callback(  # in memory already, failed or dropped (cancel_pending_mjx)
        lambda done: _settle(traced, _futures.CancelledError() if done.cancelled() else done.exception()))
    return ProgramBuild(built, traced)


def _settle(future: _futures.Future, error: BaseException | None = None) -> None:
    """Marks ``future`` done (with ``error`` if any) unless it already is."""
    try:
        if error is None:
            future.set_result(None)
        else:
            future.set_exception(error)
    except _futures.InvalidStateError:  # done before: the first word stands
        pass


def _simulate_mjx(model, hfield, qpos0, qvel0, ctrl, marks, impl: str, contacts: int = 4,
                  collider: str = "prisms", swaps: MjxSwaps = MjxSwaps(), bars: bool = True) -> PendingRecording:
    """Dispatches the batch in chunks over the batch mesh of every local device
    (``foothold.devices``): a chunk is ``devices.device_batch`` worlds per device (on XLA:CPU at
    most ``MJX_CPU_CHUNK[collider]``), the last one padded with copies of the last world so
    that one program (one compile) serves all. The inputs are put on the devices here; the
    program runs in the MJX thread (:func:`_mjx_thread`), so this returns at once."""
    import jax

    from foothold import devices

    n_world, n_steps, _ = ctrl.shape
    mesh = devices.batch_mesh()
    chunk = _mjx_chunk(n_world, collider, mesh)
    sharding = devices.batch_sharding(mesh)
    inputs = (np.asarray(hfield, np.float32), np.asarray(qpos0, np.float32), np.asarray(qvel0, np.float32), ctrl)
    # copies to the devices are asynchronous: they overlap the program running before this one
    placed = {start: [jax.device_put(x[devices.pad_index(start, chunk, n_world)], sharding) for x in inputs]
              for start in range(0, n_world, chunk)}

    def run() -> Recording:
        runner = _mjx_runner(model, n_steps, marks, chunk, impl, contacts, collider, mesh, swaps=swaps)
        parts = []
        for start in _chunks(n_world, chunk, "MJX rollout", bars):
            out = runner(*placed.pop(start))  # the chunk's inputs are freed once it has run
            parts.append(Recording(*(np.asarray(f)[:min(chunk, n_world - start)] for f in out)))
        return Recording(*(np.concatenate(f, axis=0) for f in zip(*parts)))

    future = _mjx_thread().submit(run)
    return PendingRecording(lambda: interrupts.result(future))


# XLA's working set of one MJX-JAX world inside the rollout, in units of that world's mjx.Data:
# the compiled runner's temporary bytes grow by 3.8 Data per world on XLA:CPU (memory analysis,
# batches of 2 and 4 worlds); 4 leaves a little room for an accelerator's other fusions
MJX_WORKSPACE_DATAS = 4.0


def mjx_world_bytes(model: mujoco.MjModel, n_steps: int, n_marks: int = 4) -> int:
    """Device memory one world of a rollout of ``n_steps`` takes (bytes): its inputs (height
    field, initial state, ``n_steps`` of joint targets), its recording at ``n_marks`` marks,
    and :data:`MJX_WORKSPACE_DATAS` copies of its ``mjx.Data`` for the working set. What
    ``collect`` sizes shards by on a GPU (``devices.batch_for_memory``)."""
    import jax
    from mujoco import mjx

    mx = mjx.put_model(model)
    data = jax.eval_shape(lambda: mjx.make_data(mx))
    data_bytes = sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(data))
    inputs = 4 * (model.nhfielddata + model.nq + model.nv + int(n_steps) * model.nu)
    outputs = 4 * (int(n_marks) * (6 * 3 + 6 * 3 + 6 + 7) + 3)
    return int(inputs + outputs + MJX_WORKSPACE_DATAS * data_bytes)


_RUNNERS: dict = {}


def _mjx_runner(model, n_steps: int, marks: tuple[int, ...], batch: int, impl: str, contacts: int = 4,
                collider: str = "prisms", mesh=None, *, swaps: MjxSwaps = MjxSwaps(),
                traced: _futures.Future | None = None):
    """Batched rollout for one (model, shape, collider, mesh) signature, traced and compiled
    once per process ahead of its first call (``jit(...).lower(...).compile()``, so that
    :func:`prepare_mjx` can build it before any input exists); its inputs and outputs are split
    over ``mesh`` along the batch axis. With the persistent compilation cache on, the traced
    program is kept beside it (:func:`_kept_program`), so a later process skips the tracing.
    ``traced`` is marked done once the program is lowered, before XLA compiles it."""
    from foothold import devices

    mesh = devices.batch_mesh() if mesh is None else mesh
    swaps = MjxSwaps(*map(bool, swaps)) if impl == "jax" else MjxSwaps()  # MJX-Warp has its own kernels
    form = swaps.kernel_form()
    key = (id(model), n_steps, marks, batch, impl, contacts, collider, swaps, form, devices.mesh_key(mesh))
    if key in _RUNNERS:
        return _RUNNERS[key][0]
    import jax
    import jax.numpy as jnp

    from foothold import mjx_collision

    if impl == "jax":
        mjx_collision.check_mjx()  # before any tracing: refuses an MJX whose private functions changed
    swaps.check(model)
    sharding = devices.batch_sharding(mesh)
    shapes = ((model.nhfielddata,), (model.nq,), (model.nv,), (n_steps, model.nu))
    specs = [jax.ShapeDtypeStruct((batch, *shape), jnp.float32, sharding=sharding) for shape in shapes]
    program = _kept_program(
        lambda: _rollout_program(model, n_steps, marks, impl, contacts, collider, mesh, swaps),
        specs, ("rollout", n_steps, marks, batch, impl, contacts, collider, swaps, form), model, mesh)
    lowered = program.lower(*specs)
    if traced is not None:
        _settle(traced)
    compiled = lowered.compile()

    def run(*inputs) -> Recording:
        return Recording(*compiled(*inputs))

    _RUNNERS[key] = (run, model)  # keep the model alive so its id stays unique
    return run


def _rollout_program(model, n_steps: int, marks: tuple[int, ...], impl: str, contacts: int, collider: str, mesh,
                     swaps: MjxSwaps = MjxSwaps()):
    """The jitted batched rollout of :func:`_mjx_runner` (a tuple of :class:`Recording`'s
    fields out), split over ``mesh``."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from foothold import devices, mjx_collision

    hot = _copy_model(model)
    hot.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_SENSOR  # feet come from site_xpos
    mx = mjx.put_model(hot, impl=impl)
    in_axes = jax.tree_util.tree_map(lambda _: None, mx).replace(hfield_data=0)
    sites = jnp.asarray(foot_site_ids(model))
    tibias = jnp.asarray(model.site_bodyid[foot_site_ids(model)])
    # the contact layout of the collider the runner traces with
    scope = mjx_collision.use(contacts, collider) if impl == "jax" else contextlib.nullcontext()
    with scope:
        slots = jnp.asarray(contact.mjx_contact_slots(model, mx, impl))
    dt = float(model.opt.timestep)
    hold = contact.hold_steps(dt)
    marks_arr = jnp.asarray(marks)
    n_marks = len(marks)

    def start(m, qpos0, qvel0):
        d = mjx.make_data(m, impl=impl).replace(qpos=qpos0, qvel=qvel0)
        # per mark: foot centres, foot sliding and its path length since step 0, trunk pose
        rec0 = (jnp.zeros((n_marks, 6, 3)), jnp.zeros((n_marks, 6, 3)), jnp.zeros((n_marks, 6)),
                jnp.zeros((n_marks, 7)))
        slide0 = (jnp.zeros((6, 3)), jnp.zeros(6), contact.initial_hold(6))
        return (d, slide0, rec0, jnp.float32(jnp.inf), jnp.float32(1.0), jnp.bool_(True))

    def step(m, carry, k, u):
        d, (slide, path, held), (feet_rec, slide_rec, path_rec, pose_rec), min_z, min_up, finite = carry
        d = mjx.step(m, d.replace(ctrl=u))
        vel, omega, found, normal = contact.mjx_foot_contacts(m, d, slots, tibias, sites)
        held, touching, normal = contact.hold_contacts(held, found, normal, hold)
        v_slip = contact.slip_velocity(contact.FootContacts(vel, omega, normal, touching))
        slide = slide + v_slip * dt
        path = path + jnp.linalg.norm(v_slip, axis=-1) * dt
        hit = (marks_arr == k)[:, None]
        feet_rec = jnp.where(hit[:, :, None], d.site_xpos[sites][None], feet_rec)
        slide_rec = jnp.where(hit[:, :, None], slide[None], slide_rec)
        path_rec = jnp.where(hit, path[None], path_rec)
        pose_rec = jnp.where(hit, d.qpos[:7][None], pose_rec)
        finite = finite & jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel))
        min_z = jnp.minimum(min_z, d.qpos[2])
        min_up = jnp.minimum(min_up, _upright(d.qpos[3:7]))
        return (d, (slide, path, held), (feet_rec, slide_rec, path_rec, pose_rec), min_z, min_up, finite)

    def finish(carry):
        _, _, (feet_rec, slide_rec, path_rec, pose_rec), min_z, min_up, finite = carry
        nan = jnp.float32(jnp.nan)
        return tuple(Recording(feet=feet_rec, slide=slide_rec, slide_path=path_rec,
                               trunk_pos=pose_rec[:, :3], trunk_quat=pose_rec[:, 3:7],
                               min_trunk_z=jnp.where(finite, min_z, nan),
                               min_upright=jnp.where(finite, min_up, nan), finite=finite))

    # the step is traced once, batched (vmap inside the scan): a vmapped scan would trace it
    # unbatched first and then batch its jaxpr again, twice the tracing (physics.md §6)
    batched_step = jax.vmap(step, in_axes=(in_axes, 0, None, 0))

    def batched(m, qpos0, qvel0, ctrl):
        carry0 = jax.vmap(start, in_axes=(in_axes, 0, 0))(m, qpos0, qvel0)

        def body(carry, xs):
            k, u = xs
            return batched_step(m, carry, k, u), None

        carry, _ = jax.lax.scan(body, carry0, (jnp.arange(n_steps), jnp.swapaxes(ctrl, 0, 1)))
        return jax.vmap(finish)(carry)

    def run(hfield_data, qpos0, qvel0, ctrl):
        # MJX reads its collider table while tracing: ours for this trace only, then MJX's again
        scope = mjx_collision.use(contacts, collider) if impl == "jax" else contextlib.nullcontext()
        # one Model whose hfield_data carries the batch axis; the rest is shared
        with scope, swaps.use(hot):
            return batched(mx.replace(hfield_data=hfield_data), qpos0, qvel0, ctrl)

    return devices.batch_map(run, mesh)  # each device rolls out its slice of the batch


PROGRAMS_FOLDER = "foothold-programs"  # inside the persistent compilation cache's folder
TRITON_CUSTOM_CALL = "__gpu$xla.gpu.triton"  # the target of a Pallas kernel compiled by Triton (mjx_tree)


def _kept_program(trace: Callable, specs, signature: tuple, model: mujoco.MjModel, mesh):
    """A jitted program equal to ``trace()``'s, from the traced program kept in the persistent
    compilation cache's folder when there is one for this exact signature, else traced now
    (and kept there, as ``jax.export`` bytes, for the next process).

    The file is named by a digest of everything the trace depends on: ``signature``, the
    model's bytes, the mesh's devices, the jax, jaxlib, mujoco and mujoco-mjx releases, JAX's
    x64 and matmul-precision settings and the source of every foothold module, so any change
    to them traces again. Compiling the kept program from its StableHLO gives the program a
    trace gives (the cold process compiles the same module), so the persistent cache serves
    it and its bits are the same. Without the cache (``FOOTHOLD_JAX_CACHE=off``) nothing is
    kept; a file that cannot be read or written is traced again, and a program that
    ``jax.export`` refuses is used as traced. Pallas' Triton kernels (``SimConfig.mjx_tree``
    on a GPU) are kept: their custom calls are stable within the jaxlib release the digest holds."""
    import hashlib

    import jax
    import jaxlib
    from jax import export
    from mujoco import mjx

    from foothold import devices, runs

    cache = devices.compilation_cache_in_use()
    if cache is None:
        return trace()
    digest = hashlib.sha256()
    for part in (signature, jax.__version__, jaxlib.__version__, mujoco.__version__,
                 getattr(mjx, "__version__", None), jax.config.jax_enable_x64,
                 jax.config.jax_default_matmul_precision, devices.mesh_record(mesh)):
        digest.update(repr(part).encode())
    buffer = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    digest.update(buffer.tobytes())
    for source in sorted(Path(__file__).parent.glob("*.py")):
        digest.update(source.name.encode() + source.read_bytes())
    path = Path(cache) / PROGRAMS_FOLDER / f"{signature[0]}-{digest.hexdigest()[:32]}.jaxexport"
    sharding = specs[0].sharding
    try:
        exported = export.deserialize(bytearray(path.read_bytes()))
    except Exception:  # noqa: BLE001 - absent, partial or from another jax: trace again
        program = trace()
        try:
            # mjx_tree's Pallas kernels are Triton custom calls with no compatibility guarantee
            # across jaxlib releases; the digest holds the jaxlib release, so they are kept too
            triton = export.DisabledSafetyCheck.custom_call(TRITON_CUSTOM_CALL)
            exported = export.export(program, disabled_checks=[triton])(*specs)
        except Exception:  # noqa: BLE001 - a program jax.export refuses (a custom call...): not kept
            return program
        try:
            runs.atomic_write_bytes(path, exported.serialize())
        except (OSError, ImportError):  # a read-only cache, or no flatbuffers: the next process traces too
            pass
    return jax.jit(exported.call, in_shardings=sharding, out_shardings=sharding)
