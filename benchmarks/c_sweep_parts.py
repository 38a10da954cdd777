"""Where the MuJoCo C sweep path's time goes beside the bare engine (physics.md §6,
``sweep_c_vs_rollout``): bare ``mujoco.rollout`` on the planned worlds, then ``run_trials``
split into its checks and plan (``start_trials``), ``sim._simulate_c`` and the results, in turn
for ``--pairs`` pairs, in one process; medians and the per-pair ratios, of wall time and of the
process's CPU time (all threads: the engine's work is the same in both, so the CPU time beside
it is the sweep path's host work, which the wall time's noise here hides), and the worker
threads' own CPU time in the host parts of ``_simulate_c`` (``c_worlds``, ``_c_recording``).

    PYTHONPATH=src python benchmarks/c_sweep_parts.py --batch 256 --pairs 7

Writes benchmarks/acceptance/c_sweep_parts_b<batch>.json.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from _common import device_name, make_batch, write_acceptance  # noqa: E402

from foothold import bench_stages, sim, trials  # noqa: E402
from foothold.runs import run_metadata  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256, help="worlds (default 256, the full trials_c stage)")
    parser.add_argument("--pairs", type=int, default=7, help="bare / sweep pairs timed in turn")
    parser.add_argument("--out", default=None, help="report path (default benchmarks/acceptance/...)")
    args = parser.parse_args(argv)
    if args.batch < 1 or args.pairs < 1:
        parser.error("--batch and --pairs must be at least 1")
    config = trials.TrialConfig(backend="c")
    batch = trials.validate_batch(make_batch(args.batch))
    model = trials.world_model(config)
    plan = trials.plan_trials(batch, config)
    bare = bench_stages._bare_rollout(model, sim.hfield_batch(batch.heights), plan, np.zeros((args.batch, model.nv)))
    trials.run_trials(batch, config)  # warm-up: the plan's and the recordings' jit

    simulate, inner = sim._simulate_c, {}

    def timed_simulate(*a, **k):
        tic = time.perf_counter()
        out = simulate(*a, **k)
        inner["s"] = time.perf_counter() - tic
        return out

    def thread_timed(fn, key):
        def wrapped(*a, **k):
            cpu = time.thread_time()
            out = fn(*a, **k)
            inner[key].append(time.thread_time() - cpu)  # list.append: atomic across the workers
            return out
        return wrapped

    host_parts = {"c_worlds": sim.c_worlds, "_c_recording": sim._c_recording}
    sim._simulate_c = timed_simulate
    for name, fn in host_parts.items():
        setattr(sim, name, thread_timed(fn, name))
    rows = []
    try:
        for _ in range(args.pairs):
            inner.update(c_worlds=[], _c_recording=[])
            tic, cpu = time.perf_counter(), time.process_time()
            bare()
            bare_s, bare_cpu_s = time.perf_counter() - tic, time.process_time() - cpu
            tic, cpu = time.perf_counter(), time.process_time()
            pending = trials.start_trials(batch, config)
            start_s = time.perf_counter() - tic
            tic = time.perf_counter()
            trials.finish_trials(pending)  # MuJoCo C runs here (PendingRecording.result)
            finish_s = time.perf_counter() - tic
            rows.append(dict(bare_s=bare_s, start_s=start_s, simulate_s=inner["s"],
                             results_s=finish_s - inner["s"], run_trials_s=start_s + finish_s,
                             bare_cpu_s=bare_cpu_s, run_trials_cpu_s=time.process_time() - cpu,
                             c_worlds_cpu_s=sum(inner["c_worlds"]), recording_cpu_s=sum(inner["_c_recording"])))
    finally:
        sim._simulate_c = simulate
        for name, fn in host_parts.items():
            setattr(sim, name, fn)
    median = {k: round(statistics.median(r[k] for r in rows), 4) for k in rows[0]}
    report = dict(device=device_name("c"), batch=args.batch, pairs=args.pairs, median_s=median,
                  simulate_vs_bare=round(statistics.median(r["bare_s"] / r["simulate_s"] for r in rows), 4),
                  run_trials_vs_bare=round(statistics.median(r["bare_s"] / r["run_trials_s"] for r in rows), 4),
                  run_trials_vs_bare_cpu=round(statistics.median(r["bare_cpu_s"] / r["run_trials_cpu_s"] for r in rows), 4),
                  pairs_s=[{k: round(v, 4) for k, v in r.items()} for r in rows], metadata=run_metadata())
    write_acceptance(report, f"c_sweep_parts_b{args.batch}", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
