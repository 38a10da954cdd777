"""Where a sweep shard's host plan goes (physics.md §6, "The cold build's host part"): the four
host calls that come before a shard's physics, ``trials.primitive_batch``, ``validate_batch``,
``plan_trials`` and ``sim.hfield_batch``, on the first shard of a preset sweep, each timed
``--repeats`` times in one process (the first run includes the joint targets' compile), with
a digest of what each returns, so that a change can show it keeps the bytes.

    PYTHONPATH=src python benchmarks/shard_plan_parts.py --preset gpu --shard-trials 17920

Writes benchmarks/acceptance/shard_plan_parts_<preset>_<shard trials>.json.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from _common import array_digest, device_name, write_acceptance  # noqa: E402

from foothold import collect, sim, terrain, trials  # noqa: E402
from foothold.runs import run_metadata  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="gpu", help="sweep preset (default gpu)")
    parser.add_argument("--shard-trials", type=int, default=17920, help="trials in the shard (default 17920)")
    parser.add_argument("--repeats", type=int, default=2, help="runs of each call (default 2)")
    parser.add_argument("--out", default=None, help="report path (default benchmarks/acceptance/...)")
    args = parser.parse_args(argv)
    if args.shard_trials < 1 or args.repeats < 1:
        parser.error("--shard-trials and --repeats must be at least 1")
    config = collect.resolve_backend(collect.preset(args.preset), "mjx")
    plan = collect.plan_sweep(config)
    rows, _ = collect.shard_rows(config.n_trials, min(args.shard_trials, config.n_trials), 0)
    grid = terrain.primitive_grid()
    seconds: dict[str, list[float]] = {}
    digests: dict[str, str] = {}

    def timed(name, fn, digest):
        tic = time.perf_counter()
        out = fn()
        seconds.setdefault(name, []).append(round(time.perf_counter() - tic, 4))
        digests[name] = digest(out)
        return out

    for _ in range(args.repeats):
        batch = timed("primitive_batch", lambda: trials.primitive_batch(
            [grid[v] for v in plan.variant[rows]], plan.offset[rows], plan.direction[rows]),
            lambda b: array_digest(b.heights, b.footholds, b.direction))
        checked = timed("validate_batch", lambda: trials.validate_batch(batch),
                        lambda b: array_digest(b.heights, b.footholds, b.direction))
        timed("plan_trials", lambda: trials.plan_trials(checked, config.trial),
              lambda p: array_digest(p.ctrl, p.qpos0, p.reachable))
        timed("hfield_batch", lambda: sim.hfield_batch(checked.heights), array_digest)
    report = {
        "benchmark": "shard_plan_parts", "device": device_name("c"), "preset": args.preset,
        "shard_trials": int(len(rows)), "distinct_variants": int(len(set(plan.variant[rows].tolist()))),
        "seconds": seconds, "median_s": {k: statistics.median(v) for k, v in seconds.items()},
        "digests": digests, "metadata": run_metadata(),
    }
    write_acceptance(report, f"shard_plan_parts_{args.preset}_{len(rows)}", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
