"""Shared test fixtures: explicit RNG keys and generators, markers, JAX compilation cache."""

from __future__ import annotations

import os
from typing import NamedTuple

# MuJoCo picks its OpenGL platform once, when mujoco is first imported: EGL renders offscreen
# without a display (tests/test_render.py); a desktop session keeps its own choice.
if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

# Compiling an MJX program takes tens of seconds on a 2-core CPU (README, "Benchmarks"); the
# persistent cache (foothold.devices, the commands' own: FOOTHOLD_JAX_CACHE names another folder
# or turns it off) lets a second test run, and CI on a machine that ran the tests before, skip
# most of that.
from foothold import devices  # noqa: E402

devices.use_compilation_cache(min_compile_s=1.0)


@pytest.fixture
def python_sigint():
    """Python's own Ctrl-C handler, even where the tests run with SIGINT ignored (a background job)."""
    import signal

    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, before)


@pytest.fixture(scope="session")
def bench_common():
    """benchmarks/_common.py, loaded from its file (the benchmark scripts are not a package and
    the tests put nothing on sys.path for them)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "_common.py"
    spec = importlib.util.spec_from_file_location("foothold_benchmarks_common", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def key():
    return jax.random.key(0)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def _fake_run_trials(batch, config):
    """Stands in for foothold.trials.run_trials where a test needs a sweep's bookkeeping, not
    its physics: deterministic results of the right shapes and dtypes, computed from the
    batch's footholds and direction in microseconds."""
    from foothold import trials

    xy = np.asarray(batch.footholds, np.float64)  # (B, 6, 2) world, m
    n = xy.shape[0]
    zeros = np.zeros((n, 6))
    p_start = np.concatenate([xy, zeros[..., None]], axis=-1)
    f = np.broadcast_to(np.concatenate([-0.04 * np.asarray(batch.direction), np.zeros((n, 1))], -1)[:, None],
                        (n, 6, 3)).copy()
    slippage = 0.05 + 0.1 * np.abs(np.sin(300.0 * xy.sum(axis=-1)))
    k = np.stack([0.05 * np.sin(200.0 * xy[..., 0]), 0.05 * np.abs(np.cos(200.0 * xy[..., 1])),
                  1.2 + 0.8 * np.abs(np.sin(100.0 * xy.sum(axis=-1))), zeros], axis=-1)
    return trials.TrialResult(
        p_start=p_start, p_end=p_start + 0.001, f=f, sliding=0.04 * slippage, sliding_path=0.04 * slippage,
        slippage=slippage, target=p_start, rest_offset=zeros, cell_height=zeros, features=k,
        terrain_features=k[..., :3], status=np.zeros((n, 6), np.int8), steps_simulated=n * 100)


@pytest.fixture
def fake_run_trials():
    """The stand-in for trials.run_trials above (pass it as collect's ``run_batch``)."""
    return _fake_run_trials


class PressedStance(NamedTuple):
    model: object  # the stance world's mujoco.MjModel
    physics: object  # its SimConfig
    mx: object  # its mjx.Model
    d: object  # the batch's mjx.Data
    plain: object  # its state after one vmapped mjx.step as MJX traces it
    text: str  # that step's StableHLO


@pytest.fixture(scope="session")
def pressed_stance() -> PressedStance:
    """37 stance worlds (a partial last kernel program of 32) pressed into the ground and
    moving, and one vmapped MJX step of them: the batch the kernel swaps of MJX's solver
    (mjx_linesearch, mjx_newton) are checked on."""
    import jax.numpy as jnp
    from mujoco import mjx

    from foothold import mjx_collision, trials

    config = trials.TrialConfig(backend="mjx")
    model, physics = trials.world_model(config), config.sim
    mx = mjx.put_model(model)
    rng = np.random.default_rng(3)
    n = 37
    qpos = np.repeat(model.qpos0[None], n, 0).astype(np.float32)
    qpos[:, 2] += rng.uniform(-0.116, -0.106, n)  # the feet (at the trunk's height in qpos0) into the ground at z = -0.05
    qpos[:, 7:] += rng.normal(0, 0.05, (n, model.nq - 7))
    qvel = rng.normal(0, 0.3, (n, model.nv)).astype(np.float32)
    ctrl = (np.asarray(model.qpos0[7:]) + rng.normal(0, 0.2, (n, model.nu))).astype(np.float32)
    with mjx_collision.use(physics.mjx_contacts, physics.mjx_collider):
        d = jax.vmap(lambda q, v, u: mjx.make_data(mx).replace(qpos=q, qvel=v, ctrl=u))(
            jnp.asarray(qpos), jnp.asarray(qvel), jnp.asarray(ctrl))
        step = jax.jit(jax.vmap(mjx.step, in_axes=(None, 0)))
        plain, text = step(mx, d), step.lower(mx, d).as_text()
    return PressedStance(model, physics, mx, d, plain, text)
