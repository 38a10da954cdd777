"""Throughput of batched stance trials per backend (SPEC §8): ``foothold bench --stage trials_c
trials_mjx`` with this script's flags, records into benchmarks/results/<device-kind>.json.

MuJoCo C: bare ``mujoco.rollout`` against ``trials.run_trials`` on the same worlds and threads
(``sweep_c_vs_rollout``); MJX-JAX: the physics alone, ``run_trials`` and the whole sweep path at
the same batch (``sweep_mjx_vs_physics``). An env-step is one world advanced by one time step.

    PYTHONPATH=src python benchmarks/bench_trials.py --backend c --batch 256
    PYTHONPATH=src python benchmarks/bench_trials.py --backend mjx --batch 64
    PYTHONPATH=src python benchmarks/bench_trials.py --backend mjx --batch 16384 --physics-only   # on a GPU
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from _common import override_text  # noqa: E402

from foothold import cli  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backend", choices=("c", "mjx", "all"), default="all")
    parser.add_argument("--batch", type=int, default=None, help="worlds per call (default: per backend and device)")
    parser.add_argument("--set", default="", metavar="NAME=VALUE,...", type=override_text,
                        help="TrialConfig overrides, e.g. iterations=5 (in the records)")
    parser.add_argument("--physics-only", action="store_true", help="MJX: skip run_trials and the sweep path")
    parser.add_argument("--out-dir", default=None, help="record folder (default benchmarks/results)")
    args = parser.parse_args(argv)
    stages = {"c": ["trials_c"], "mjx": ["trials_mjx"], "all": ["trials_c", "trials_mjx"]}[args.backend]
    forward = ["bench", "--stage", *stages, "--set", args.set]
    forward += ["--batch", str(args.batch)] if args.batch else []
    forward += ["--physics-only"] if args.physics_only else []
    forward += ["--out-dir", args.out_dir] if args.out_dir else []
    return cli.main(forward)


if __name__ == "__main__":
    sys.exit(main())
