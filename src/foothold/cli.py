"""The ``foothold`` command: flags -> config dataclasses -> stage functions. No logic here.

Each command group has an ``_add_<group>(subparsers)`` that registers its parser and sets
``func`` to a ``_cmd_<name>(args)`` handler; handlers import their stage lazily so that
``foothold --help`` stays fast and never compiles anything.
"""

from __future__ import annotations

import argparse
import sys
from typing import Callable, Sequence

# Registered command groups, in the order they appear in --help.
_GROUPS: list[Callable[[argparse._SubParsersAction], None]] = []


def _group(fn: Callable[[argparse._SubParsersAction], None]):
    _GROUPS.append(fn)
    return fn


# --- terrain ------------------------------------------------------------------------------

# --- collect ------------------------------------------------------------------------------

# Preset names of foothold.collect.PRESETS, spelled out so --help never imports the stage
# (tests/test_collect.py checks that the two agree).
COLLECT_PRESETS = ("quick", "paper", "gpu")


@_group
def _add_collect(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("collect", help="collect stance-trial datasets (paper §4.1)")
    sweeps = parser.add_subparsers(dest="sweep", metavar="SWEEP")
    sweeps.required = True
    prim = sweeps.add_parser(
        "primitives",
        help="primitive sweep: 280 variants x foot offsets x directions -> sharded dataset",
    )
    prim.add_argument("--preset", choices=COLLECT_PRESETS, default="quick")
    prim.add_argument("--out", required=True, help="run folder, e.g. runs/sweep_paper")
    prim.add_argument("--resume", action="store_true", help="continue an interrupted sweep")
    prim.add_argument("--backend", choices=("auto", "c", "mjx"), default="auto",
                      help="auto: MJX on a GPU, MuJoCo C otherwise")
    prim.add_argument("--seed", type=int, default=None, help="override the preset's seed")
    prim.add_argument("--max-shards", type=int, default=None,
                      help="compute at most this many new shards, then stop (resumable)")
    prim.add_argument("--no-progress", action="store_true", help="no progress bar")
    prim.set_defaults(func=_cmd_collect_primitives)


def _cmd_collect_primitives(args: argparse.Namespace) -> int:
    import dataclasses

    from foothold import collect

    config = collect.preset(args.preset)
    if args.seed is not None:
        config = dataclasses.replace(config, seed=args.seed)
    out = collect.collect_primitives(config, args.out, resume=args.resume, backend=args.backend,
                                     max_shards=args.max_shards, progress=not args.no_progress)
    print(out)
    return 0


# --- fit / score --------------------------------------------------------------------------

# --- run (the whole pipeline) -------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="foothold",
        description="Adaptive foothold selection for a hexapod robot (Belter's method, robot Ragno).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for add in _GROUPS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        # Named input errors (TerrainError, ScorerFormatError, RunError, ...) end with a clear
        # message and exit code 2, not a traceback.
        print(f"foothold: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
