"""Shared test fixtures: explicit RNG keys and generators, markers, JAX compilation cache."""

from __future__ import annotations

import os

# MuJoCo picks its OpenGL platform once, when mujoco is first imported: EGL renders offscreen
# without a display (tests/test_render.py); a desktop session keeps its own choice.
if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

# Compiled MJX programs take 14-45 s each on a 2-core CPU; the persistent cache lets a second
# test run (and CI on a machine that ran the tests before) skip most of that.
jax.config.update(
    "jax_compilation_cache_dir",
    os.environ.get("FOOTHOLD_JAX_CACHE", os.path.expanduser("~/.cache/foothold/jax")),
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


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
