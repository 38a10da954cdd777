"""Physics acceptance numbers of the stance trial (docs/design/physics.md; brief criteria a, b, c).

(a) no-motion creep: the trial protocol with step_length = 0 -> median sliding at the contact
    (mm) over a primitive sweep sample; spread of the sliding under motion between footholds
    (p90 - p10, mm) over the same sample; ratio must be >= 5.
(b) slippage / |f| by terrain class (foothold.labels: flat, concave, convex, slopes into /
    away from f, from K1..K3 on the foot surface; and the same classes by the terrain's own K).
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

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from _common import override_text, parse_overrides, sweep_sample  # noqa: E402

from foothold import labels, trials  # noqa: E402
from foothold.runs import atomic_write_json  # noqa: E402
from foothold.status import STATUS  # noqa: E402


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
    parser.add_argument("--out", default="benchmarks/acceptance/trial_acceptance.json")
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
    disp_moving = moving.sliding[ok] * 1e3  # mm, sliding at the contact
    creep = still.sliding[ok] * 1e3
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
                for c in labels.CLASSES if ((cls == c) & ok).any()}

    report["b_slippage_by_class"] = by_class(labels.classify(*(moving.features[..., j] for j in range(3))))
    report["b_slippage_by_terrain_class"] = by_class(
        labels.classify(*(moving.terrain_features[..., j] for j in range(3))))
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
