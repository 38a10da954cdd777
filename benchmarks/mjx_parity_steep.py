"""MJX-JAX vs MuJoCo C on the hardest primitives (3-4 cm): blow-ups and rank agreement.

The stance trials of both engines agree on gentle primitives (Spearman 1.00 at 1 cm) and diverge
on steep ones, where MJX worlds can blow up at a swing touchdown (docs/design/physics.md §5).
This script runs one fixed sample of 64 trials on 3-4 cm variants (seeded) in both engines for
each trial-config variant named on the command line and writes, per variant, the MJX and C
worlds flagged `fell`, Spearman rho of per-foot slippage over the feet ok in both, and the
median |difference| over the median C slippage.

Usage: PYTHONPATH=src python benchmarks/mjx_parity_steep.py [--variant lower_s=0.25 ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from _common import override_text, parse_overrides  # noqa: E402

from foothold import trials  # noqa: E402
from foothold.runs import atomic_write_json, run_metadata  # noqa: E402
from foothold.status import STATUS  # noqa: E402
from foothold.terrain import primitive_grid  # noqa: E402


def hard_sample(n_trials: int = 64, seed: int = 7) -> trials.TrialBatch:
    rng = np.random.default_rng(seed)
    grid = [g for g in primitive_grid() if g[1] >= 0.03]
    variants = [grid[i] for i in rng.permutation(len(grid))[:n_trials]]
    offsets = rng.uniform(-0.02, 0.02, (n_trials, 6, 2))
    angle = np.radians(45.0 * rng.integers(0, 8, n_trials))
    return trials.primitive_batch(variants, offsets, np.stack([np.cos(angle), np.sin(angle)], 1))


def compare(batch: trials.TrialBatch, overrides: dict) -> dict:
    config = trials.TrialConfig().with_overrides(**overrides)
    tic = time.perf_counter()
    c = trials.run_trials(batch, dataclasses.replace(config, backend="c"))
    m = trials.run_trials(batch, dataclasses.replace(config, backend="mjx"))
    ok = (c.status == 0) & (m.status == 0)
    fell = STATUS["fell"]
    return {
        "overrides": overrides,
        "mjx_fell_worlds": int((m.status == fell).any(axis=1).sum()),
        "c_fell_worlds": int((c.status == fell).any(axis=1).sum()),
        "feet_compared": int(ok.sum()),
        "spearman": float(spearmanr(c.slippage[ok], m.slippage[ok]).statistic),
        "median_abs_diff_over_median": float(np.median(np.abs(c.slippage[ok] - m.slippage[ok]))
                                             / np.median(c.slippage[ok])),
        "wall_s": round(time.perf_counter() - tic, 1),
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", action="append", default=[], type=override_text,
                        help="TrialConfig overrides, e.g. lower_s=0.25 (repeatable; the defaults always run)")
    parser.add_argument("--out", default="benchmarks/acceptance/mjx_parity_steep.json")
    args = parser.parse_args(argv)
    batch = hard_sample()
    rows = [compare(batch, parse_overrides(v)) for v in ["", *args.variant]]
    for row in rows:
        print(row)
    atomic_write_json(args.out, {"benchmark": "mjx_parity_steep", "trials": 64, "heights_m": [0.03, 0.04],
                                 "results": rows, **run_metadata()})


if __name__ == "__main__":
    main()
