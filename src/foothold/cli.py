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

# foothold.terrain.PRIMITIVES, spelled out so --help never imports numpy (test_terrain checks).
TERRAIN_PRIMITIVES = ("step", "slope", "hole", "peak", "ridge", "groove", "hill")


@_group
def _add_terrain(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("terrain", help="make terrains, draw them and their K1-K3 maps (§3.2)")
    actions = parser.add_subparsers(dest="action", metavar="ACTION")
    actions.required = True
    make = actions.add_parser("make", help="write a terrain as PATH.npy + PATH.json sidecar")
    make.add_argument("--kind", choices=("rough", "primitive"), default="rough",
                      help="rough: the paper's §5 mock-up; primitive: one ground primitive patch")
    make.add_argument("--out", required=True, help="output PATH.npy (sidecar PATH.json beside it)")
    make.add_argument("--seed", type=int, default=0, help="rough: generator seed")
    make.add_argument("--size", type=float, nargs=2, default=(1.6, 1.6), metavar=("X", "Y"),
                      help="rough: extent in metres (default 1.6 1.6)")
    make.add_argument("--cell", type=float, default=0.005, help="grid cell in metres (0.005)")
    make.add_argument("--primitive", choices=TERRAIN_PRIMITIVES, default="step")
    make.add_argument("--height", type=float, default=0.02, help="primitive: height in metres (0-0.04)")
    make.add_argument("--rotation", type=float, default=0.0,
                      help="primitive: rotation in degrees, a multiple of 45, counter-clockwise")
    make.set_defaults(func=_cmd_terrain_make)
    show = actions.add_parser("show", help="PNGs of a terrain and its K1-K3 feature maps")
    show.add_argument("--terrain", required=True, help="terrain PATH.npy (with its .json)")
    show.add_argument("--out", required=True, help="output folder (a run folder)")
    show.add_argument("--f", type=float, nargs=3, default=(1.0, 0.0, 0.0), metavar=("FX", "FY", "FZ"),
                      help="foot movement vector for K3, world frame (default 1 0 0)")
    show.set_defaults(func=_cmd_terrain_show)
    gallery = actions.add_parser("gallery", help="one PNG of the seven ground primitives")
    gallery.add_argument("--out", required=True, help="output PATH.png")
    gallery.add_argument("--height", type=float, default=0.03, help="metres (default 0.03)")
    gallery.add_argument("--rotation", type=int, default=0, help="degrees, multiple of 45")
    gallery.set_defaults(func=_cmd_terrain_gallery)


def _cmd_terrain_make(args: argparse.Namespace) -> int:
    from foothold import terrain

    config = terrain.TerrainMakeConfig(kind=args.kind, seed=args.seed, size=tuple(args.size),
                                       cell=args.cell, primitive=args.primitive,
                                       height=args.height, rotation=args.rotation)
    print(terrain.save_terrain(args.out, terrain.make_terrain(config)))
    return 0


def _cmd_terrain_show(args: argparse.Namespace) -> int:
    from foothold import plots

    config = plots.TerrainShowConfig(terrain=args.terrain, out=args.out, f=tuple(args.f))
    for path in plots.terrain_show(config):
        print(path)
    return 0


def _cmd_terrain_gallery(args: argparse.Namespace) -> int:
    from foothold import plots

    plots.primitive_gallery(args.out, height=args.height, rotation_deg=args.rotation)
    print(args.out)
    return 0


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

FIT_STRATEGIES = ("paper", "cma_es", "simple_ga", "open_es")  # foothold.evolve.STRATEGIES


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(","))


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(","))


def _names(text: str) -> tuple[str, ...]:
    return tuple(v.strip().lower() for v in text.split(",") if v.strip())


@_group
def _add_fit_score(sub: argparse._SubParsersAction) -> None:
    fit = sub.add_parser("fit", help="learn the decision surface from a dataset (paper §4.2)")
    fit.add_argument("--data", required=True, help="dataset run folder, e.g. runs/sweep_paper")
    fit.add_argument("--out", required=True, help="fit run folder, e.g. runs/fit_paper")
    fit.add_argument("--features", type=_names, default=("k1", "k2", "k3"), help="e.g. k1,k2 or k1,k2,k3")
    fit.add_argument("--strategy", choices=FIT_STRATEGIES, default="paper")
    fit.add_argument("--population", type=int, default=256)
    fit.add_argument("--generations", type=int, default=300)
    fit.add_argument("--genes", type=_ints, default=(4, 6, 8, 10, 12), help="candidate m, e.g. 4,8,12")
    fit.add_argument("--selection", choices=("heldout", "aic"), default="heldout")
    fit.add_argument("--cell-weights", choices=("uniform", "count", "sqrt_count"), default="uniform",
                     help="pf point weights in the fit (uniform: the paper)")
    fit.add_argument("--bins", type=int, default=12, help="cell-means grid bins per feature")
    fit.add_argument("--min-count", type=int, default=3, help="samples needed per pf cell")
    fit.add_argument("--refine-steps", type=int, default=300, help="optax steps (0: no refinement)")
    fit.add_argument("--threshold-quantile", type=float, default=0.9,
                     help="Q threshold (weak footholds) = this quantile of the pf slippage")
    fit.add_argument("--seed", type=int, default=0)
    fit.add_argument("--no-progress", action="store_true", help="no progress bar")
    fit.set_defaults(func=_cmd_fit)

    score = sub.add_parser("score", help="assess a terrain with a fitted scorer (paper §4.3, eq. (14))")
    score.add_argument("--terrain", required=True, help="terrain .npy (with its .json sidecar)")
    score.add_argument("--scorer", required=True, help="scorer.json written by `foothold fit`")
    score.add_argument("--out", required=True, help="output folder")
    score.add_argument("--f", type=_floats, default=(-0.04, 0.0, 0.0),
                       help="foot movement in stance fx,fy,fz (world frame, m)")
    score.add_argument("--center", type=_floats, default=None, help="local map centre x,y (m)")
    score.add_argument("--leg", default="LF", help="leg whose workspace excludes cells")
    score.set_defaults(func=_cmd_score)


def _cmd_fit(args: argparse.Namespace) -> int:
    from foothold import evolve, scorer

    config = scorer.FitRunConfig(
        data=args.data, features=args.features, threshold_quantile=args.threshold_quantile,
        evolve=evolve.EvolveConfig(
            strategy=args.strategy, population=args.population, generations=args.generations,
            n_genes=args.genes, selection=args.selection, cell_weights=args.cell_weights,
            bins=args.bins, min_count=args.min_count,
            refine_steps=args.refine_steps, seed=args.seed,
        ),
    )
    fitted = scorer.fit_run(config, args.out, progress=not args.no_progress)
    meta = fitted.surface.metadata
    print(f"{args.out}: m = {meta['n_genes']}, train MAE {meta['train_mae']:.4g}, "
          f"held-out MAE {meta['heldout_mae']:.4g}")
    return 0


def _cmd_score(args: argparse.Namespace) -> int:
    from foothold import scorer

    config = scorer.ScoreRunConfig(terrain=args.terrain, scorer=args.scorer, f=args.f,
                                   center=args.center, leg=args.leg)
    result = scorer.score_run(config, args.out)
    print(f"{args.out}: foothold at local-map cell {result.best_rc[0].tolist()}, Q = {float(result.best_q[0]):.4g}")
    return 0


# --- run (the whole pipeline) -------------------------------------------------------------


@_group
def _add_run(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "run", help="the whole method end to end: terrain maps, primitive sweep, fit, scoring",
        description="Terrain K1-K3 maps -> primitive stance-trial sweep -> EA fit of the decision "
                    "surface -> foothold scoring of the rough terrain; one run folder per stage "
                    "under --out and a summary.json.")
    parser.add_argument("--preset", choices=("quick", "paper", "gpu"), default="quick",
                        help="quick: ~2 min on a 2-core CPU; paper: 5,600 trials; gpu: 35,840 trials")
    parser.add_argument("--out", default="runs/quick", help="run folder (default runs/quick)")
    parser.add_argument("--backend", choices=("auto", "c", "mjx", "warp"), default="auto",
                        help="trial backend: auto = MuJoCo C on CPU, MJX on a GPU")
    parser.add_argument("--features", type=_names, default=("k1", "k2", "k3"),
                        help="features of the decision surface: k1,k2 or k1,k2,k3")
    parser.add_argument("--terrain", default=None, help="terrain PATH.npy to score (default: checked-in mock-up)")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    parser.set_defaults(func=_cmd_run)


def _cmd_run(args: argparse.Namespace) -> int:
    import dataclasses
    import json

    from foothold import pipeline

    config = pipeline.preset(args.preset)
    changes = {"backend": args.backend, "features": args.features}
    if args.terrain is not None:
        changes["terrain"] = args.terrain
    summary = pipeline.run_pipeline(dataclasses.replace(config, **changes), args.out, resume=args.resume)
    print(json.dumps(summary, indent=2))
    return 0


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
