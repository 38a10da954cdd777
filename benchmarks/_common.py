"""Helpers shared by the benchmark scripts (tested in tests/test_benchmarks_common.py).

Primitive trial batches (``make_batch``, ``sweep_sample``), the device name of a backend,
``--set NAME=VALUE,...`` trial-config overrides (``foothold.bench.parse_overrides``), and the
terrain class of a foot sample. The scripts run from a checkout without installing the package:
each puts ``src`` on ``sys.path`` before importing this module, which sits beside them.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from foothold import bench, bench_stages, devices, robot, trials
from foothold.terrain import primitive_grid


# ``n`` trials over the primitive grid in order (cycled), seeded offsets within +-2 cm and
# directions in 45 deg steps: the batch the throughput benchmarks time (foothold bench's own)
make_batch = bench_stages.trial_batch


def sweep_sample(n_trials: int, seed: int = 0, offset: float = 0.02):
    """Every primitive variant in turn (cycled), random offsets in a +-offset square, random
    directions in 45 deg steps."""
    rng = np.random.default_rng(seed)
    grid = primitive_grid()
    variants = [grid[i % len(grid)] for i in rng.permutation(max(n_trials, len(grid)))[:n_trials]]
    offsets = rng.uniform(-offset, offset, (n_trials, 6, 2))
    angle = np.radians(45.0 * rng.integers(0, 8, n_trials))
    directions = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    return variants, trials.primitive_batch(variants, offsets, directions)


def array_digest(*arrays) -> str:
    """16 hex digits of the sha256 of the arrays' bytes, one after the other (C order): the
    bits a benchmark shows it kept."""
    digest = hashlib.sha256()
    for a in arrays:
        digest.update(np.ascontiguousarray(a).tobytes())
    return digest.hexdigest()[:16]


def time_program(program, args, rounds: int, calls: int = 5):
    """Times the jitted ``program`` on ``args`` as the microbenchmarks do: lowering and
    compiling apart, then a first call (its output is returned) and ``calls`` more, of which
    the fastest, divided by the ``rounds`` a call runs, is the time per round. Returns
    ``({"lower_s", "compile_s", "per_round_us"}, output)``."""
    import time

    import jax

    t = time.perf_counter()
    lowered = program.lower(*args)
    lower_s = time.perf_counter() - t
    run = lowered.compile()
    compile_s = time.perf_counter() - t - lower_s
    output = jax.block_until_ready(run(*args))
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        jax.block_until_ready(run(*args))
        times.append(time.perf_counter() - t)
    timing = {"lower_s": round(lower_s, 2), "compile_s": round(compile_s, 2),
              "per_round_us": round(min(times) / rounds * 1e6, 1)}
    return timing, output


def write_acceptance(report: dict, name: str, out=None, *, meta_key: str = "metadata") -> Path:
    """Writes ``report`` to ``out`` (default ``benchmarks/acceptance/<name>.json``), prints it
    without its run metadata (``meta_key``) and says where it went."""
    from foothold.runs import atomic_write_json

    out = Path(out or Path(__file__).resolve().parent / "acceptance" / f"{name}.json")
    atomic_write_json(out, report)
    print(json.dumps({k: v for k, v in report.items() if k != meta_key}, indent=1))
    print(f"wrote {out}")
    return out


def device_name(backend: str) -> str:
    """The device kind a backend's records name (``foothold.devices.device_kind``): the host
    CPU for MuJoCo C, JAX's first device else."""
    if backend == "c":
        return devices.device_kind(None)
    import jax

    return devices.device_kind(jax.local_devices()[0])


# --set NAME=VALUE,... of the trial scripts: foothold.bench's own parser (shared with the command)
parse_overrides = bench.parse_overrides
override_text = bench.override_text


# A cell whose 8 neighbours stand on average more than half a foot radius above it
# (K1 <= -8 r / 2 = -32 mm): the paper's "deep depressions", which it finds "not good for foot
# support", apart from the holes it finds best (Fig. 7 and its discussion). Fixed from the foot's
# size, not fitted; the split was made after seeing that the deepest quartile of the K1 < -2 mm
# class (mostly step bases, where the 8 mm sphere perches on the edge above a 5 mm cell) carried
# that class's tail (docs/design/physics.md §5).
DEEP_K1 = -8 * robot.FOOT_RADIUS / 2


def classify(variants, result, *, split_deep: bool = True):
    """Terrain class of each foot from its foothold features: 'flat' (K2 < 1 mm), 'hole'
    (K1 < -2 mm; 'deep depression' for K1 <= DEEP_K1 when ``split_deep``), 'peak/edge'
    (K1 > 2 mm), 'slope away' / 'slope into' (K1 ~ 0, K2 > 1 mm, K3 below / above pi/2)."""
    k1, k2, k3 = (result.features[..., i] for i in range(3))
    cls = np.full(k1.shape, "slope into", dtype=object)
    cls[k3 < np.pi / 2 - 0.05] = "slope away"
    cls[k1 > 0.002] = "peak/edge"
    cls[k1 < -0.002] = "hole"
    if split_deep:
        cls[k1 <= DEEP_K1] = "deep depression"
    cls[k2 < 0.001] = "flat"
    return cls
