"""Benchmark: scoring six 15 x 15 local maps (paper §4.3, eq. (14); goal <= 1 ms on the CPU).

Times ``Scorer.select`` (float64, input checks, host <-> device copies) and the pure jitted
``assess_local_maps`` in float32 (what a jitted gait would call) on six local maps of K1..K3
with K4, an IK mask and a threshold; m = 12 genes, 3 features. Compile time apart (first
call); run times are medians over repeats. Also times ``local_maps`` (cutting six maps out of a
terrain and computing their features). Writes JSON with the device and the load average.

Usage: python benchmarks/bench_scorer.py [--repeats 200] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from foothold import features, scorer
from foothold.basis import DecisionSurface, FeatureBounds, Genes
from foothold.runs import atomic_write_json, device_description, git_revision, package_versions

N = scorer.LOCAL_MAP


def _median_ms(fn, repeats: int) -> tuple[float, float]:
    start = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times), first


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--out", default="benchmarks/results/scorer_cpu.json")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    m = 12
    genes = Genes(rng.integers(0, 3, (m, 3)), rng.uniform(-1.5, 1.5, (m, 3)), rng.uniform(0, 3.49, (m, 3)))
    bounds = FeatureBounds(np.array([-0.1, 0.0, 0.0]), np.array([0.1, 0.3, np.pi]))
    surface = DecisionSurface(genes, rng.normal(size=m + 1), bounds)
    s = scorer.Scorer(surface, scorer.ScorerConfig(q_threshold=0.5))
    K = np.stack([rng.uniform(-0.1, 0.1, (6, N, N)), rng.uniform(0, 0.3, (6, N, N)),
                  rng.uniform(0.5, 3.0, (6, N, N))], axis=-1)
    k4 = np.asarray(features.k4_map((N, N), 0.005, (N // 2, N // 2)))
    reachable = rng.uniform(size=(6, N, N)) > 0.1

    select_ms, select_first = _median_ms(lambda: s.select(K, k4, reachable).best_rc, args.repeats)

    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    g = surface.genes
    arrays = (Genes(jnp.asarray(g.kind, jnp.int32), f32(g.a), f32(g.b)), f32(surface.coef),
              f32(bounds.low), f32(bounds.high))
    K32, k4_32, reach = jnp.asarray(K, jnp.float32), jnp.asarray(k4, jnp.float32), jnp.asarray(reachable)
    pure = jax.jit(lambda sf, K, k4, r: scorer.assess_local_maps(sf, K, k4, r, k=8.0, q_threshold=0.5).best_rc)
    pure_ms, pure_first = _median_ms(lambda: pure(arrays, K32, k4_32, reach), args.repeats)

    z = (rng.normal(size=(200, 200)) * 0.01).astype(np.float32)
    centers = rng.integers(10, 190, (6, 2))
    f = np.tile([[-0.04, 0.0, 0.0]], (6, 1))
    maps_ms, maps_first = _median_ms(lambda: scorer.local_maps(z, 0.005, centers, f)[0], max(args.repeats // 4, 10))

    result = {
        "benchmark": "bench_scorer",
        "device": device_description(),
        "versions": package_versions(),
        "git_revision": git_revision(),
        "load_average": os.getloadavg(),
        "problem": {"maps": 6, "map_size": N, "n_genes": m, "n_features": 3},
        "scorer_select_float64": {"median_ms": select_ms, "first_call_s": select_first},
        "assess_local_maps_float32_jit": {"median_ms": pure_ms, "first_call_s": pure_first},
        "local_maps_from_terrain": {"median_ms": maps_ms, "first_call_s": maps_first},
        "goal_ms": 1.0,
    }
    atomic_write_json(args.out, result)
    print({k: v for k, v in result.items() if k not in ("versions", "device")})
    return result


if __name__ == "__main__":
    main()
