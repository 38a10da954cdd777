"""Throughput of batched stance trials per backend (SPEC §8; issue 3 numbers).

An env-step is one world advanced by one time step. Each backend is timed on the same primitive
batch: ``compile_s`` is the first call's extra time over the second (MJX jit compile; for MuJoCo C
the model build), ``run_s`` the second call of the physics alone (``sim.simulate``),
``trial_s`` a whole ``run_trials`` call (targets, physics, features) after warm-up.

    PYTHONPATH=src python benchmarks/bench_trials.py --backend c --batch 256
    PYTHONPATH=src python benchmarks/bench_trials.py --backend mjx --batch 64
    PYTHONPATH=src python benchmarks/bench_trials.py --backend mjx --batch 4096     # on a GPU

Writes benchmarks/results/<name>.json (default name: trials_<backend>_<device>_b<batch>).
Needs only jax, mujoco, mujoco-mjx, numpy (no package install, no learning modules).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from _common import device_name, make_batch, override_text, parse_overrides  # noqa: E402

from foothold import sim, trials  # noqa: E402
from foothold.runs import atomic_write_json, run_metadata  # noqa: E402
from foothold.status import STATUS  # noqa: E402


def bench(backend: str, n_trials: int, overrides: dict | None = None, end_to_end: bool = True) -> dict:
    config = trials.TrialConfig(backend=backend).with_overrides(**(overrides or {}))
    batch = trials.validate_batch(make_batch(n_trials))
    t0 = time.perf_counter()
    model = trials.world_model(config)
    build_s = time.perf_counter() - t0
    plan = trials.plan_trials(batch, config)  # warm the IK/rate-limit jit
    t0 = time.perf_counter()
    plan = trials.plan_trials(batch, config)
    plan_s = time.perf_counter() - t0
    hfield = sim.hfield_batch(batch.heights)
    qvel0 = np.zeros((n_trials, model.nv))
    timings = []
    for _ in range(2):
        t0 = time.perf_counter()
        trials.rollout(model, hfield, plan, config, qvel0)
        timings.append(time.perf_counter() - t0)
    first_s, run_s = timings
    trial_s, result = None, None
    if end_to_end:
        t0 = time.perf_counter()
        result = trials.run_trials(batch, config)
        trial_s = time.perf_counter() - t0
    steps = plan.ctrl.shape[1]
    env_steps = n_trials * steps
    return {
        "backend": backend, "device": device_name(backend), "batch": n_trials,
        "steps_per_trial": steps, "dt": config.dt,
        # MuJoCo C compiles nothing at run time: its "compile" is the model build
        "compile_s": build_s if backend == "c" else first_s - run_s, "first_call_s": first_s,
        "run_s": run_s, "plan_s": plan_s, "trial_s": trial_s,
        "overrides": overrides or {}, "env_steps_per_s": env_steps / run_s, "trials_per_s": n_trials / run_s,
        "trials_per_s_end_to_end": None if trial_s is None else n_trials / trial_s,
        "status_counts": None if result is None else {k: int((result.status == v).sum()) for k, v in STATUS.items()},
        "config": dataclasses.asdict(config), "metadata": run_metadata(),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Stance-trial throughput per backend.")
    parser.add_argument("--backend", choices=("c", "mjx", "all"), default="all")
    parser.add_argument("--batch", type=int, default=None,
                        help="worlds per call (default: 256 for c, 64 for mjx)")
    parser.add_argument("--trials", type=int, default=None, help="alias of --batch")
    parser.add_argument("--set", default="", metavar="NAME=VALUE,...", type=override_text,
                        help="TrialConfig overrides, e.g. iterations=5 (named in the result file)")
    parser.add_argument("--physics-only", action="store_true",
                        help="skip the end-to-end run_trials pass (saves a third of the time)")
    parser.add_argument("--name", default=None, help="result file name (no .json)")
    parser.add_argument("--out-dir", default=str(Path(__file__).resolve().parent / "results"))
    args = parser.parse_args(argv)
    backends = ("c", "mjx") if args.backend == "all" else (args.backend,)
    for backend in backends:
        n = args.batch or args.trials or (256 if backend == "c" else 64)
        report = bench(backend, n, parse_overrides(args.set), end_to_end=not args.physics_only)
        tag = "_" + args.set.replace("=", "").replace(",", "_") if args.set else ""
        name = args.name or re.sub(r"[^A-Za-z0-9_.-]+", "-", f"trials_{backend}_{report['device']}_b{n}{tag}")
        path = Path(args.out_dir) / f"{name}{'' if len(backends) == 1 or args.name is None else '_' + backend}.json"
        atomic_write_json(path, report)
        print(json.dumps({k: v for k, v in report.items() if k not in ("config", "metadata")}))
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
