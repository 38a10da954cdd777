"""Physics acceptance numbers of the stance trial (docs/design/physics.md; brief criteria a, b, c).

(a) no-motion creep: the trial protocol with step_length = 0 -> median foot displacement (mm)
    over a primitive sweep sample; spread of slippage under motion between footholds
    (p90 - p10 of |p_end - p_start|, mm) over the same sample; ratio must be >= 5.
(b) slippage / |f| by terrain class: peaks, edges and slopes facing away from f vs holes, flat.
(c) --mjx: MJX vs MuJoCo C on the first --mjx-trials (64) trials: Spearman rho, median
    |difference|, MJX blow-ups (flagged fell), per primitive height.

Usage: PYTHONPATH=src python benchmarks/trial_acceptance.py [--mjx] [--trials N] [--seed S] [--set NAME=VALUE,...] [--out FILE]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_trials import override_text, parse_overrides  # noqa: E402

from foothold import robot, trials  # noqa: E402
from foothold.runs import atomic_write_json  # noqa: E402
from foothold.status import STATUS  # noqa: E402
from foothold.terrain import primitive_grid  # noqa: E402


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


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=280)
    parser.add_argument("--seed", type=int, default=0, help="seed of the trial sample")
    parser.add_argument("--mjx", action="store_true", help="also run (c) on the first --mjx-trials")
    parser.add_argument("--mjx-trials", type=int, default=64)
    parser.add_argument("--friction", type=float, default=None)
    parser.add_argument("--solref-time", type=float, default=None, help="contact time constant, s")
    parser.add_argument("--dt", type=float, default=None, help="time step, s")
    parser.add_argument("--set", default="", metavar="NAME=VALUE,...", type=override_text,
                        help="TrialConfig overrides for both engines, e.g. mjx_contacts=2 "
                             "(mjx_* fields change only MJX)")
    parser.add_argument("--out", default="benchmarks/results/trial_acceptance.json")
    args = parser.parse_args(argv)
    config = trials.TrialConfig(backend="c")
    if args.friction is not None:
        config = config.with_overrides(friction=args.friction)
    if args.dt is not None:
        config = config.with_overrides(dt=args.dt)
    if args.solref_time is not None:
        config = config.with_overrides(solref=(args.solref_time, 1.0))
    config = config.with_overrides(**parse_overrides(args.set))
    variants, batch = sweep_sample(args.trials, seed=args.seed)
    t0 = time.perf_counter()
    moving = trials.run_trials(batch, config)
    still = trials.run_trials(batch, dataclasses.replace(config, step_length=0.0))
    wall = time.perf_counter() - t0
    ok = (moving.status == 0) & (still.status == 0)
    disp_moving = np.linalg.norm(moving.p_end - moving.p_start, axis=-1)[ok] * 1e3  # mm
    creep = np.linalg.norm(still.p_end - still.p_start, axis=-1)[ok] * 1e3
    p10, p90 = np.percentile(disp_moving, [10, 90])
    report = {
        "config": dataclasses.asdict(config), "trials": args.trials, "seed": args.seed, "feet_ok": int(ok.sum()),
        "status_counts": {k: int((moving.status == v).sum()) for k, v in STATUS.items()},
        "wall_s": wall,
        "a_median_creep_mm": float(np.median(creep)),
        "a_creep_p90_mm": float(np.percentile(creep, 90)),
        "a_slip_p10_mm": float(p10), "a_slip_p90_mm": float(p90),
        "a_spread_over_creep": float((p90 - p10) / np.median(creep)),
    }
    def by_class(cls):
        return {c: {"n": int(((cls == c) & ok).sum()),
                    "median": float(np.median(moving.slippage[(cls == c) & ok])),
                    "p90": float(np.percentile(moving.slippage[(cls == c) & ok], 90))}
                for c in ("flat", "hole", "deep depression", "slope into", "slope away", "peak/edge")
                if ((cls == c) & ok).any()}

    report["b_slippage_by_class"] = by_class(classify(variants, moving))
    report["b_slippage_by_class_unsplit"] = by_class(classify(variants, moving, split_deep=False))
    kinds = np.array([v[0] for v in variants])
    report["b_slippage_by_kind"] = {
        k: {"median": float(np.median(moving.slippage[kinds == k][ok[kinds == k]])),
            "p90": float(np.percentile(moving.slippage[kinds == k][ok[kinds == k]], 90))}
        for k in dict.fromkeys(kinds)}
    if args.mjx:
        from scipy.stats import spearmanr

        n = min(args.mjx_trials, args.trials)
        sub = trials.TrialBatch(*(np.asarray(x)[:n] for x in batch))
        t1 = time.perf_counter()
        mjx = trials.run_trials(sub, dataclasses.replace(config, backend="mjx"))
        c_status, c_slip = moving.status[:n], moving.slippage[:n]
        both = (mjx.status == 0) & (c_status == 0)
        a, b = c_slip[both], mjx.slippage[both]
        report["c_mjx"] = {"trials": n, "feet": int(both.sum()),
                           "mjx_fell_worlds": int((mjx.status[:, 0] == STATUS["fell"]).sum()),
                           "c_fell_worlds": int((c_status[:, 0] == STATUS["fell"]).sum()),
                           "spearman": float(spearmanr(a, b).statistic),
                           "median_abs_diff": float(np.median(np.abs(a - b))),
                           "median_slippage_c": float(np.median(a)),
                           "ratio": float(np.median(np.abs(a - b)) / np.median(a)),
                           "wall_s": time.perf_counter() - t1, "by_height": {}}
        heights = np.array([v[1] for v in variants[:n]])
        for h in np.unique(heights[heights > 0]):
            sel = (heights == h)[:, None] & both
            report["c_mjx"]["by_height"][f"{h:.2f}"] = {
                "worlds": int((heights == h).sum()),
                "mjx_fell_worlds": int((mjx.status[heights == h, 0] == STATUS["fell"]).sum()),
                "spearman": float(spearmanr(c_slip[sel], mjx.slippage[sel]).statistic)}
    atomic_write_json(args.out, report)
    print(json.dumps({k: v for k, v in report.items() if k != "config"}, indent=1))


if __name__ == "__main__":
    main()
