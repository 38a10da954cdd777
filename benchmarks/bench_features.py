"""Benchmark: K1-K3 feature maps of a 500 x 500 grid, jitted JAX vs the plain numpy reference.

Times ``foothold.features.feature_maps`` (the public, validating entry point), its jitted core
alone, a vmapped batch over several f, and ``feature_maps_numpy`` (a straightforward vectorised
numpy transcription, float64) on the same grid. Compile time is measured apart (first call of a
fresh shape); run times are medians over repeats after a warm-up. Writes JSON with the device.

Usage: python benchmarks/bench_features.py [--size 500] [--repeats 30] [--out FILE]
"""

from __future__ import annotations

import argparse
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from foothold import features
from foothold.runs import atomic_write_json, device_description, git_revision, package_versions
from foothold.terrain import rough_terrain


def _median_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=500, help="grid is size x size cells")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--batch-f", type=int, default=8, help="f vectors in the vmapped batch")
    parser.add_argument("--out", default="benchmarks/results/features_cpu.json")
    args = parser.parse_args(argv)

    # a real terrain (the rough mock-up, 5 mm cells) cropped/tiled to size x size
    base = rough_terrain(seed=0).z
    reps = -(-args.size // base.shape[0])
    z = np.tile(base, (reps, reps))[: args.size, : args.size].copy()
    cell = 0.005
    f = np.array([0.8, 0.35, -0.1], np.float32)
    fs = jnp.asarray(np.random.default_rng(0).normal(size=(args.batch_f, 3)), jnp.float32)
    z_dev, cell_dev, f_dev = jnp.asarray(z), jnp.float32(cell), jnp.asarray(f)

    start = time.perf_counter()
    jax.block_until_ready(features.feature_maps(z, cell, f))
    compile_s = time.perf_counter() - start
    batched = jax.jit(jax.vmap(features.feature_maps, in_axes=(None, None, 0)))
    start = time.perf_counter()
    jax.block_until_ready(batched(z_dev, cell_dev, fs))
    compile_batch_s = time.perf_counter() - start

    jax_s = _median_seconds(lambda: features.feature_maps(z, cell, f), args.repeats)
    core_s = _median_seconds(lambda: features._feature_maps(z_dev, cell_dev, f_dev), args.repeats)
    batch_s = _median_seconds(lambda: batched(z_dev, cell_dev, fs), max(3, args.repeats // 4))
    numpy_s = _median_seconds(lambda: features.feature_maps_numpy(z, cell, f),
                              max(3, args.repeats // 5))

    got = features.feature_maps(z, cell, f)
    ref = features.feature_maps_numpy(z, cell, f)
    max_err = {name: float(np.max(np.abs(np.asarray(a) - b))) for name, a, b in
               zip(("k1_m", "k2_m", "k3_rad"), got, ref)}
    result = {
        "benchmark": "feature_maps",
        "grid": [args.size, args.size], "cell_m": cell, "f": f.tolist(),
        "compile_s": compile_s,
        "compile_vmap_f_s": compile_batch_s,
        "jax_feature_maps_s": jax_s,
        "jax_core_s": core_s,
        "jax_vmap_f_per_map_s": batch_s / args.batch_f,
        "numpy_reference_s": numpy_s,
        "speedup_public": numpy_s / jax_s,
        "speedup_core": numpy_s / core_s,
        "speedup_vmap_f": numpy_s / (batch_s / args.batch_f),
        "max_abs_error_vs_numpy": max_err,
        "repeats": args.repeats,
        "device": device_description(),
        "versions": package_versions(),
        "git_revision": git_revision(),
        "note": "medians after warm-up; the public call includes input validation (finite "
                "check, dtype conversion) and host-to-device transfer of z",
    }
    atomic_write_json(args.out, result)
    for key in ("compile_s", "jax_feature_maps_s", "jax_core_s", "jax_vmap_f_per_map_s",
                "numpy_reference_s", "speedup_public", "speedup_core", "speedup_vmap_f"):
        print(f"{key:24s} {result[key]:.4g}")
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
