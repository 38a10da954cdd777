"""EA generation time and fit quality per strategy (paper §4.2).

1. ``foothold bench --stage evolve``: time per generation (population 256, m = 12 genes, 3
   features, 1000 pf points) per strategy, and one population's Gram least squares, numpy
   float64 against the jitted batch (records into benchmarks/results/<device-kind>.json).
2. Fit quality per strategy on a planted smooth function of (K1, K2, K3) with noise: train and
   held-out mean |P - r| over pf points and R^2 against the noise-free function on fresh points
   (benchmarks/acceptance/evolve_fit_quality.json; no timing).

Usage: python benchmarks/bench_evolve.py [--quick] [--no-quality] [--out FILE]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from foothold import cli, evolve  # noqa: E402
from foothold.bench_stages import _K_HIGH, _K_LOW, planted_surface  # noqa: E402
from foothold.runs import atomic_write_json, run_metadata  # noqa: E402


def fit_quality(strategy: str, generations: int, rng) -> dict:
    K = rng.uniform(_K_LOW, _K_HIGH, size=(30000, 3))
    r = planted_surface(K) + 0.05 * rng.normal(size=len(K))
    config = evolve.EvolveConfig(strategy=strategy, generations=generations, n_genes=(6, 10), bins=10)
    t = time.perf_counter()
    surface = evolve.fit_decision_surface(K, r, config, progress=False)
    seconds = time.perf_counter() - t
    K_test = rng.uniform(_K_LOW, _K_HIGH, size=(5000, 3))
    truth = planted_surface(K_test)
    pred = surface.predict(K_test)
    m = surface.metadata
    return {"train_mae": m["train_mae"], "heldout_mae": m["heldout_mae"], "n_genes": m["n_genes"],
            "r2_vs_truth": float(1 - np.sum((pred - truth) ** 2) / np.sum((truth - truth.mean()) ** 2)),
            "refinement": m["refinement"], "fit_s": seconds, "generations": generations}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats and generations")
    parser.add_argument("--no-quality", action="store_true", help="timings only")
    parser.add_argument("--strategies", default=",".join(evolve.STRATEGIES))
    parser.add_argument("--out", default="benchmarks/acceptance/evolve_fit_quality.json")
    args = parser.parse_args(argv)
    code = cli.main(["bench", "--stage", "evolve"] + (["--quick"] if args.quick else []))
    if code or args.no_quality:
        return code
    quality = {name: fit_quality(name, 60 if args.quick else 200, np.random.default_rng(1))
               for name in args.strategies.split(",")}
    for name, row in quality.items():
        print(name, row, flush=True)
    atomic_write_json(args.out, {"benchmark": "evolve_fit_quality", "fit_quality": quality, **run_metadata()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
