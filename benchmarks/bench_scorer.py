"""Scoring six 15 x 15 local maps (paper §4.3, eq. (14); goal <= 1 ms on the CPU):
``foothold bench --stage scorer`` (records ``scoring_*`` into benchmarks/results/).

Usage: python benchmarks/bench_scorer.py [--repeats 200] [--out-dir DIR]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from foothold import cli  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--out-dir", default=None, help="record folder (default benchmarks/results)")
    args = parser.parse_args(argv)
    return cli.main(["bench", "--stage", "scorer", "--repeats", str(args.repeats)]
                    + (["--out-dir", args.out_dir] if args.out_dir else []))


if __name__ == "__main__":
    sys.exit(main())
