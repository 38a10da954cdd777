"""Benchmark: EA generation time and fit quality per strategy (paper §4.2; issue 4 numbers).

1. Time per generation, population 256, m = 12 genes, 3 features, a 10 x 10 x 10 cell grid
   (1000 pf points, all populated): one jitted chunk of generations (``lax.scan``) per strategy,
   compile time apart (first chunk), run time = median chunk time / generations per chunk.
2. Fitness of one population: the batched float64 path (one vmap) vs a plain numpy loop over the
   genomes (per genome: V, Gram, Cholesky solve in float64, errors) on the same genomes.
3. Fit quality per strategy on a planted smooth function of (K1, K2, K3) with noise: train and
   held-out mean |P - r| over pf points and R^2 against the noise-free function on fresh points.
Writes JSON with the device, versions, git revision and the machine's load average.

Usage: python benchmarks/bench_evolve.py [--quick] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from foothold import basis, evolve, fitness
from foothold.cells import cell_means
from foothold.runs import atomic_write_json, device_description, git_revision, package_versions

LOW, HIGH = np.array([-0.08, 0.0, 0.8]), np.array([0.08, 0.3, 3.0])


def planted(K):
    """Smooth, non-polynomial planted surface of (K1, K2, K3) (m, m, rad)."""
    return (0.3 + 4.0 * K[:, 0] + 4.0 * np.tanh(30 * K[:, 0]) * K[:, 1]
            + 0.15 * np.cos(K[:, 2]) + 2.0 * (K[:, 1] - 0.15) ** 2)


def full_grid_data(rng):
    K = rng.uniform(LOW, HIGH, size=(60000, 3))
    r = planted(K) + 0.05 * rng.normal(size=len(K))
    bounds = basis.FeatureBounds.from_data(K)
    pf = cell_means(K, r, bins=10, min_count=1, ranges=list(zip(bounds.low, bounds.high)))
    return pf, bounds, fitness.make_fit_data(pf, bounds, holdout=0.2, seed=0)


def numpy_fitness_loop(genes: basis.Genes, data: fitness.FitData) -> np.ndarray:
    """Reference: one genome at a time in numpy float64 (V on the cell grid, Gram, Cholesky)."""
    d, L = data.levels.shape
    cells = np.stack(np.unravel_index(np.arange(L**d), (L,) * d), axis=1)
    Kn = np.stack([data.levels[j, cells[:, j]] for j in range(d)], axis=1)
    train, used = data.train > 0, (data.train + data.heldout) > 0
    out = np.empty(len(genes.kind))
    for p in range(len(genes.kind)):
        kind, a, b = genes.kind[p], genes.a[p], genes.b[p]
        x = Kn[:, None, :]
        f = np.where(kind == 0, (x - a) ** np.round(b),
                     np.where(kind == 1, np.sin(b * x - a), np.exp(-b * (x - a))))
        V = np.concatenate([np.ones((len(Kn), 1)), f.prod(axis=-1)], axis=1)
        Vt = V[train]
        scale = np.linalg.norm(Vt, axis=0)
        scale[scale == 0] = 1.0
        G = (Vt / scale).T @ (Vt / scale)
        chol = np.linalg.cholesky(G + 1e-12 * np.eye(len(G)))
        coef = np.linalg.solve(chol.T, np.linalg.solve(chol, (Vt / scale).T @ data.r[train])) / scale
        out[p] = np.abs(Vt @ coef - data.r[train]).sum()
    return out


def time_generations(data, strategy: str, chunk: int, repeats: int) -> dict:
    config = evolve.EvolveConfig(strategy=strategy, population=256, chunk=chunk, generations=chunk)
    built = evolve._strategy(config, 12, data.levels.shape[0])
    with jax.enable_x64(True):
        jdata = fitness.FitData(*map(jnp.asarray, data))
        start = time.perf_counter()
        state = jax.block_until_ready(built.init(jax.random.key(0), jdata, 12))
        keys = jax.random.split(jax.random.key(1), chunk)
        state, _ = jax.block_until_ready(built.step(state, keys, jdata, 12))
        compile_s = time.perf_counter() - start
        times = []
        for i in range(repeats):
            keys = jax.random.split(jax.random.key(2 + i), chunk)
            t = time.perf_counter()
            state, best = jax.block_until_ready(built.step(state, keys, jdata, 12))
            times.append(time.perf_counter() - t)
    return {"compile_and_first_chunk_s": compile_s, "ms_per_generation": 1e3 * statistics.median(times) / chunk,
            "ms_per_generation_min": 1e3 * min(times) / chunk}


def time_fitness(data, repeats: int) -> dict:
    ga = evolve.PaperGA(256, 12, data.levels.shape[0])
    params = evolve.PaperGAParams(0.1, 0.9, 1.5, 3.49)
    with jax.enable_x64(True):
        genes = ga.random_genes(jax.random.key(3), (256, 12), params)
        jdata = fitness.FitData(*map(jnp.asarray, data))
        fit = jax.jit(fitness.population_fitness, static_argnames=("max_condition",))
        start = time.perf_counter()
        batched = np.asarray(jax.block_until_ready(fit(genes, jdata, 12, max_condition=1e12)))
        compile_s = time.perf_counter() - start
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(fit(genes, jdata, 12, max_condition=1e12))
            times.append(time.perf_counter() - t)
    np_genes = basis.Genes(*(np.asarray(x) for x in genes))
    t = time.perf_counter()
    reference = numpy_fitness_loop(np_genes, data)
    numpy_s = time.perf_counter() - t
    agree = np.median(np.abs(reference - batched) / np.maximum(np.abs(reference), 1e-12))
    batched_s = statistics.median(times)
    return {"batched_compile_s": compile_s, "batched_ms": 1e3 * batched_s, "numpy_loop_ms": 1e3 * numpy_s,
            "speedup": numpy_s / batched_s, "median_relative_difference": float(agree)}


def fit_quality(strategy: str, generations: int, rng) -> dict:
    K = rng.uniform(LOW, HIGH, size=(30000, 3))
    r = planted(K) + 0.05 * rng.normal(size=len(K))
    config = evolve.EvolveConfig(strategy=strategy, generations=generations, n_genes=(6, 10), bins=10)
    t = time.perf_counter()
    surface = evolve.fit_decision_surface(K, r, config, progress=False)
    seconds = time.perf_counter() - t
    K_test = rng.uniform(LOW, HIGH, size=(5000, 3))
    truth = planted(K_test)
    pred = surface.predict(K_test)
    m = surface.metadata
    return {"train_mae": m["train_mae"], "heldout_mae": m["heldout_mae"], "n_genes": m["n_genes"],
            "r2_vs_truth": float(1 - np.sum((pred - truth) ** 2) / np.sum((truth - truth.mean()) ** 2)),
            "refinement": m["refinement"], "fit_s": seconds, "generations": generations,
            "candidates": m["candidates"]}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats and generations")
    parser.add_argument("--strategies", default=",".join(evolve.STRATEGIES))
    parser.add_argument("--out", default="benchmarks/results/evolve_cpu.json")
    args = parser.parse_args(argv)
    strategies = args.strategies.split(",")
    rng = np.random.default_rng(0)
    pf, bounds, data = full_grid_data(rng)
    result = {
        "benchmark": "bench_evolve",
        "device": device_description(),
        "versions": package_versions(),
        "git_revision": git_revision(),
        "load_average_start": os.getloadavg(),
        "problem": {"population": 256, "n_genes": 12, "n_features": 3, "pf_points": int(len(pf.mean)),
                    "grid_cells": int(data.r.size)},
        "fitness_one_population": time_fitness(data, 5 if args.quick else 20),
        "generation": {},
        "fit_quality": {},
    }
    for name in strategies:
        result["generation"][name] = time_generations(data, name, 25, 3 if args.quick else 8)
        print(name, result["generation"][name], flush=True)
    for name in strategies:
        result["fit_quality"][name] = fit_quality(name, 60 if args.quick else 200, np.random.default_rng(1))
        print(name, {k: v for k, v in result["fit_quality"][name].items() if k != "candidates"}, flush=True)
    result["load_average_end"] = os.getloadavg()
    atomic_write_json(args.out, result)
    print(result["fitness_one_population"])
    return result


if __name__ == "__main__":
    main()
