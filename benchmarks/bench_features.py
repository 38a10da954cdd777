"""K1-K3 feature maps of a 500 x 500 grid, jitted JAX against the numpy float64 reference:
``foothold bench --stage features`` (records ``features_*`` into benchmarks/results/).

Usage: python benchmarks/bench_features.py [--repeats 30] [--out-dir DIR]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from foothold import cli  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--out-dir", default=None, help="record folder (default benchmarks/results)")
    args = parser.parse_args(argv)
    return cli.main(["bench", "--stage", "features", "--repeats", str(args.repeats)]
                    + (["--out-dir", args.out_dir] if args.out_dir else []))


if __name__ == "__main__":
    sys.exit(main())
