"""How far each of foothold's MJX swaps moves stance-trial slippage, against the spread of round-off.

The swaps (``mjx_tree``, ``mjx_linesearch``, ``mjx_newton``) compute MJX's step with the sums in
another order, so their slippage differs from the defaults' by round-off that a contact's
stick-slip can amplify, and one small sample can make a swap look worse than it is (physics.md
§6 has a case and this script's figures). This script runs one seeded sample of unseen trials (a
seed no test or tuning uses) through the sweep's own path (``trials.run_trials``) with the
defaults, MuJoCo C and each variant, and writes per variant Spearman rho of per-foot slippage
against the defaults' MJX and against C, with a 90 % bootstrap interval over trials (the feet of
a trial resampled together), over the feet ok in every run, and draws each run's slippage
against the defaults' (beside the JSON, as .png). Off a GPU the kernel swaps run their XLA forms
(``mjx_collision.xla_off_gpu``); on a GPU their kernels.

Usage: PYTHONPATH=src python benchmarks/swap_agreement.py [--trials 256] [--seed 4099]
       [--variant mjx_newton=1 ...] [--out benchmarks/acceptance/swap_agreement_<device>.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
import numpy as np
from scipy.stats import spearmanr

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from _common import device_name, override_text, parse_overrides, write_acceptance  # noqa: E402

from foothold import bench_stages, mjx_collision, plots, trials  # noqa: E402
from foothold.runs import run_metadata  # noqa: E402

VARIANTS = ("mjx_tree=1", "mjx_linesearch=1", "mjx_newton=1", "mjx_tree=1,mjx_newton=1",
            "mjx_tree=1,mjx_linesearch=1,mjx_newton=1")


def agreement(a: np.ndarray, b: np.ndarray, ok: np.ndarray, rounds: int = 300, seed: int = 0) -> dict:
    """Spearman rho of ``a`` and ``b`` (``(trials, feet)``) over the ``ok`` feet, and its 5th and
    95th percentiles over ``rounds`` bootstrap resamples of the trials."""
    rng = np.random.default_rng(seed)
    rows = np.flatnonzero(ok.any(axis=1))
    boots = []
    for _ in range(rounds):
        pick = rng.choice(rows, rows.size)
        boots.append(spearmanr(a[pick][ok[pick]], b[pick][ok[pick]]).statistic)
    lo, hi = np.percentile(boots, [5, 95])
    return {"spearman": float(spearmanr(a[ok], b[ok]).statistic), "p5": float(lo), "p95": float(hi),
            "max_abs_diff": float(np.max(np.abs(a[ok] - b[ok])))}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=256)
    parser.add_argument("--seed", type=int, default=4099, help="the sample's seed (4099: used by no test or tuning)")
    parser.add_argument("--variant", action="append", type=override_text,
                        help=f"SimConfig/TrialConfig overrides (repeatable; default: {'; '.join(VARIANTS)})")
    parser.add_argument("--out", default=None, help="JSON (default benchmarks/acceptance/swap_agreement_<device>.json)")
    args = parser.parse_args(argv)
    if args.trials < 2:
        parser.error("--trials must be at least 2")
    variants = [parse_overrides(v) for v in (args.variant or VARIANTS)]
    batch = bench_stages.trial_batch(args.trials, seed=args.seed)
    base = trials.TrialConfig(backend="mjx")
    runs = {"mjx": base, "c": dataclasses.replace(base, backend="c")}
    runs.update({",".join(f"{k}={v}" for k, v in o.items()): base.with_overrides(**o) for o in variants})
    results, wall = {}, {}
    with mjx_collision.xla_off_gpu():
        for name, config in runs.items():
            tic = time.perf_counter()
            results[name] = trials.run_trials(batch, config)
            wall[name] = round(time.perf_counter() - tic, 1)
            print(f"{name}: {wall[name]} s", file=sys.stderr, flush=True)
    ok = np.all([r.status == 0 for r in results.values()], axis=0)
    slip = {k: r.slippage for k, r in results.items()}
    rows = {"c": {"against_mjx": agreement(slip["c"], slip["mjx"], ok), "wall_s": wall["c"]}}
    for name in runs:
        if name not in ("mjx", "c"):
            rows[name] = {"against_mjx": agreement(slip[name], slip["mjx"], ok),
                          "against_c": agreement(slip[name], slip["c"], ok), "wall_s": wall[name]}
    device = device_name("mjx")
    out = write_acceptance({"benchmark": "swap_agreement", "device": device, "trials": args.trials, "seed": args.seed,
                            "kernel_forms": "xla" if jax.default_backend() != "gpu" else "pallas",
                            "feet_compared": int(ok.sum()), "feet": int(ok.size),
                            "median_slippage_mjx": float(np.median(slip["mjx"][ok])), "results": rows,
                            "metadata": run_metadata()}, f"swap_agreement_{device}", args.out)
    figure = out.with_suffix(".png")
    others = {"MuJoCo C" if name == "c" else name: slip[name][ok] for name in runs if name != "mjx"}
    plots.slippage_agreement(slip["mjx"][ok], others, figure)
    print(f"wrote {figure}")


if __name__ == "__main__":
    main()
