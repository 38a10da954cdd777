"""Where an MJX step of the trial scene spends its time: ``foothold bench --stage step_parts``.

Times, for one batch of stance-trial worlds at their initial pose (feet on the primitives), the
vmapped jitted ``mjx.step`` and the vmapped kinematics + collision of the same worlds (the
sphere-hfield pairs of the six feet, foothold.mjx_collision), each after a warm-up call; the gap
between the two is dynamics + constraint solver. Records ``step_parts_*`` into
benchmarks/results/<device-kind>.json.

    PYTHONPATH=src python benchmarks/bench_step_parts.py --batch 8192        # on a GPU
    ... --set joint_limits=1,mjx_contacts=4,mjx_collider=prisms              # the settings before 6f2227d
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
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--set", default="", metavar="NAME=VALUE,...", type=override_text,
                        help="TrialConfig overrides, e.g. joint_limits=1 (in the records)")
    parser.add_argument("--out-dir", default=None, help="record folder (default benchmarks/results)")
    args = parser.parse_args(argv)
    forward = ["bench", "--stage", "step_parts", "--batch", str(args.batch), "--repeats", str(args.repeats),
               "--set", args.set] + (["--out-dir", args.out_dir] if args.out_dir else [])
    return cli.main(forward)


if __name__ == "__main__":
    sys.exit(main())
