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
