"""The ``foothold`` command: flags -> config dataclasses -> stage functions. No logic here.

Each command group has an ``_add_<group>(subparsers)`` that registers its parser and sets
``func`` to a ``_cmd_<name>(args)`` handler; handlers import their stage lazily so that
``foothold --help`` stays fast and never compiles anything.

Every failure ends in :func:`main`, in one place, as one line on stderr and an exit code:

====  ===================================================================================
0     done
2     a named input error (a bad flag, file, config field); an error about a config field
      names the flag that set it (argparse's own usage errors, before main, also exit 2)
3     ``score`` / ``run``: answered, and the local map has no admissible foothold
71    out of memory (MemoryError)
74    an operating-system error: disk full, permission denied, a path that is not a folder
75    the run folder is in use by another live process (its pid is named); try again later
130   interrupted (Ctrl-C, SIGINT); 143: terminated (SIGTERM)
====  ===================================================================================

After 71, 74, 130 and 143 the line says what the run folder kept (finished shards, EA
checkpoints, files; every file is written whole or not at all) and the command that continues.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from typing import Callable, Sequence

from foothold import interrupts
from foothold.interrupts import Terminated  # re-exported: cli.Terminated

EXIT_INPUT = 2
EXIT_MEMORY = 71  # sysexits EX_OSERR
EXIT_OS = 74  # sysexits EX_IOERR
EXIT_INTERRUPT = 130  # 128 + SIGINT
EXIT_TERMINATED = 143  # 128 + SIGTERM

# Registered command groups, in the order they appear in --help.
_GROUPS: list[Callable[[argparse._SubParsersAction], None]] = []


class _Default:
    """The default of a flag that maps onto a config field (or a stage function's keyword): that
    field's own default, never a copy. argparse keeps this object when the flag is not given and
    the handler then leaves the field out (:func:`_given`), so the config decides; ``--help``
    prints the field's value, importing the stage only then, so plain ``foothold --help``
    imports nothing. ``owner`` is "module:Name" of a config dataclass or a function."""

    def __init__(self, owner: str, name: str, *, sep: str = ",", text: str | None = None):
        self.owner, self.name, self.sep, self.text = owner, name, sep, text

    def value(self):
        import dataclasses
        import importlib
        import inspect

        module, _, attr = self.owner.partition(":")
        target = getattr(importlib.import_module(module), attr)
        if dataclasses.is_dataclass(target):
            field = {f.name: f for f in dataclasses.fields(target)}[self.name]
            if field.default_factory is not dataclasses.MISSING:
                return field.default_factory()
            return field.default
        return inspect.signature(target).parameters[self.name].default

    def __str__(self) -> str:
        if self.text is not None:
            return self.text
        value = self.value()
        return self.sep.join(str(v) for v in value) if isinstance(value, tuple) else str(value)


def _config_flags(parser: argparse.ArgumentParser, owner: str):
    """``add(flag, help, **kwargs)``: adds a flag whose default is the field of ``owner`` named
    like the flag (``--min-count`` -> ``min_count``, or ``dest=``), with the default in its help;
    ``sep`` and ``text`` go to :class:`_Default`."""
    def add(flag: str, help: str, *, sep: str = ",", text: str | None = None, **kwargs) -> None:
        kwargs.setdefault("dest", flag.lstrip("-").replace("-", "_"))
        parser.add_argument(flag, default=_Default(owner, kwargs["dest"], sep=sep, text=text),
                            help=f"{help} (default %(default)s)", **kwargs)

    return add


def _given(args: argparse.Namespace, *names: str) -> dict:
    """The flags among ``names`` that the command line set (tuples for list values)."""
    given = {}
    for name in names:
        value = getattr(args, name)
        if not isinstance(value, _Default):
            given[name] = tuple(value) if isinstance(value, list) else value
    return given


def _leaf(parser: argparse.ArgumentParser, func: Callable[[argparse.Namespace], int]) -> None:
    """Sets a command's handler and remembers its parser (to name flags in errors)."""
    parser.set_defaults(func=func, leaf_parser=parser)


def _flag_of(args: argparse.Namespace, field: str | None) -> str | None:
    """The flag of the command that sets config field ``field`` (by dest or by name), if any."""
    parser = getattr(args, "leaf_parser", None)
    if field is None or parser is None:
        return None
    for action in parser._actions:
        names = {action.dest, *(o.lstrip("-").replace("-", "_") for o in action.option_strings)}
        if action.option_strings and field in names:
            return action.option_strings[0]
    return None


# Trial backends of foothold.sim.BACKENDS, spelled out so --help never imports the stage
# (tests/test_sim.py checks that the two agree).
BACKENDS = ("auto", "c", "mjx", "warp")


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
    flag = _config_flags(make, "foothold.terrain:TerrainMakeConfig")
    flag("--kind", "rough: the paper's §5 mock-up; primitive: one ground primitive patch",
         choices=("rough", "primitive"))
    make.add_argument("--out", required=True, help="output PATH.npy (sidecar PATH.json beside it)")
    flag("--seed", "rough: generator seed", type=int)
    flag("--size", "rough: extent in metres", type=float, nargs=2, metavar=("X", "Y"), sep=" ")
    flag("--cell", "grid cell in metres", type=float)
    flag("--primitive", "primitive: its kind", choices=TERRAIN_PRIMITIVES)
    flag("--height", "primitive: height in metres, 0-0.04", type=float)
    flag("--rotation", "primitive: rotation in degrees, a multiple of 45, counter-clockwise", type=float)
    _leaf(make, _cmd_terrain_make)
    show = actions.add_parser("show", help="PNGs of a terrain and its K1-K3 feature maps")
    show.add_argument("--terrain", required=True, help="terrain PATH.npy (with its .json)")
    show.add_argument("--out", required=True, help="output folder (a run folder)")
    _config_flags(show, "foothold.terrain_report:TerrainShowConfig")(
        "--f", "foot movement vector for K3, world frame", type=float, nargs=3,
        metavar=("FX", "FY", "FZ"), sep=" ")
    _leaf(show, _cmd_terrain_show)
    gallery = actions.add_parser("gallery", help="one PNG of the seven ground primitives")
    gallery.add_argument("--out", required=True, help="output PATH.png")
    flag = _config_flags(gallery, "foothold.plots:primitive_gallery")
    flag("--height", "metres", type=float)
    flag("--rotation", "degrees, multiple of 45", type=int, dest="rotation_deg", metavar="ROTATION")
    _leaf(gallery, _cmd_terrain_gallery)


def _cmd_terrain_make(args: argparse.Namespace) -> int:
    from foothold import terrain

    config = terrain.TerrainMakeConfig(**_given(args, "kind", "seed", "size", "cell", "primitive",
                                                "height", "rotation"))
    print(terrain.save_terrain(args.out, terrain.make_terrain(config)))
    return 0


def _cmd_terrain_show(args: argparse.Namespace) -> int:
    from foothold import terrain_report

    config = terrain_report.TerrainShowConfig(terrain=args.terrain, out=args.out, **_given(args, "f"))
    for path in terrain_report.terrain_show(config):
        print(path)
    return 0


def _cmd_terrain_gallery(args: argparse.Namespace) -> int:
    from foothold import plots

    plots.primitive_gallery(args.out, **_given(args, "height", "rotation_deg"))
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
    _config_flags(prim, "foothold.collect:collect_primitives")(
        "--backend", "auto: MJX on a GPU, MuJoCo C otherwise", choices=BACKENDS)
    prim.add_argument("--seed", type=int, default=None, help="override the preset's seed")
    prim.add_argument("--max-shards", type=int, default=None,
                      help="compute at most this many new shards, then stop (resumable)")
    prim.add_argument("--no-progress", action="store_true", help="no progress bar")
    prim.add_argument("--renders", action="store_true",
                      help="at the end, close-ups of a few feet per class into OUT/renders/ "
                           "(as `foothold render trials`; needs --backend c)")
    prim.add_argument("--shard-trials", type=_auto_or_int, default="auto",
                      help="trials per shard (one device batch): auto = from the devices' free memory "
                           "on a GPU, the preset's elsewhere; or a number (default auto)")
    prim.add_argument("--set", default="", metavar="NAME=VALUE,...", dest="overrides",
                      help="TrialConfig overrides of the preset's trials, e.g. mjx_gathers=1 (kept in the "
                           "folder's config.json; --resume must be given the same)")
    _process_flags(prim)
    _leaf(prim, _cmd_collect_primitives)
    walks = sweeps.add_parser(
        "walk", help="random-foothold walks on a rough terrain -> the same sharded dataset format (§4.1, 1st strategy)")
    walks.add_argument("--out", required=True, help="run folder, e.g. runs/walkdata")
    walks.add_argument("--resume", action="store_true", help="continue an interrupted collection")
    data = _config_flags(walks, "foothold.walkdata:WalkDataConfig")
    data("--terrain-seed", "seed of the training terrain (the experiments walk on another)", type=int)
    data("--runs", "random walks", type=int)
    data("--runs-per-shard", "walks per shard (one batch)", type=int)
    walk = _config_flags(walks, "foothold.walk:WalkConfig")
    walk("--steps", "gait steps per walk", type=int)
    walk("--path", "straight, or the 1 m square from its centre", choices=WALK_PATHS)
    walk("--backend", "auto: MJX on a GPU, MuJoCo C otherwise", choices=BACKENDS)
    walks.add_argument("--seed", type=int, default=1, help="seed of the walks' start poses and draws (default 1)")
    walks.add_argument("--no-progress", action="store_true", help="no progress bar")
    _leaf(walks, _cmd_collect_walk)


def _cmd_collect_walk(args: argparse.Namespace) -> int:
    from foothold import walk, walkdata

    config = walkdata.WalkDataConfig(walk=walk.WalkConfig(seed=args.seed, **_given(args, "steps", "path", "backend")),
                                     **_given(args, "terrain_seed", "runs", "runs_per_shard"))
    print(walkdata.collect_walk(config, args.out, resume=args.resume, progress=not args.no_progress))
    return 0


def _auto_or_int(text: str) -> str | int:
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a whole number, got {text!r}") from None


def _process_flags(parser: argparse.ArgumentParser) -> None:
    """Flags of a multi-process run (jax.distributed; README "Several processes or hosts")."""
    parser.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                        help="coordination service of a multi-process run, served by process 0")
    parser.add_argument("--num-processes", type=int, default=1,
                        help="processes of the run, each on its own devices (default 1)")
    parser.add_argument("--process-id", type=int, default=0, help="this process, 0 .. N-1 (default 0)")


def _process_group(args: argparse.Namespace):
    from foothold import devices

    return devices.ProcessGroup(coordinator=args.coordinator, num_processes=args.num_processes,
                                process_id=args.process_id)


def _cmd_collect_primitives(args: argparse.Namespace) -> int:
    import dataclasses

    if args.renders:
        _headless_gl()
    from foothold import collect

    config = collect.preset(args.preset)
    if args.seed is not None:
        config = dataclasses.replace(config, seed=args.seed)
    if args.overrides:  # checked here, so a bad one is a named one-line error before any work
        from foothold import bench

        try:
            trial = config.trial.with_overrides(**bench.parse_overrides(args.overrides))
        except argparse.ArgumentTypeError as err:
            raise collect.SweepConfigError(f"--set: {err}") from None
        config = dataclasses.replace(config, trial=trial)
    out = collect.collect_primitives(config, args.out, resume=args.resume, max_shards=args.max_shards,
                                     progress=not args.no_progress, renders=args.renders,
                                     shard_trials=args.shard_trials, processes=_process_group(args),
                                     **_given(args, "backend"))
    print(out)
    return 0


# --- fit / score --------------------------------------------------------------------------

FIT_STRATEGIES = ("paper", "cma_es", "simple_ga", "open_es")  # foothold.evolve.STRATEGIES (tested)


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(","))


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(","))


def _names(text: str) -> tuple[str, ...]:
    return tuple(v.strip().lower() for v in text.split(",") if v.strip())


@_group
def _add_fit_score(sub: argparse._SubParsersAction) -> None:
    fit = sub.add_parser("fit", help="learn the decision surface from a dataset (paper §4.2)")
    run_flag = _config_flags(fit, "foothold.fit:FitRunConfig")
    ea_flag = _config_flags(fit, "foothold.evolve:EvolveConfig")
    fit.add_argument("--data", required=True, help="dataset run folder, e.g. runs/sweep_paper")
    fit.add_argument("--out", required=True, help="fit run folder, e.g. runs/fit_paper")
    run_flag("--features", "e.g. k1,k2 or k1,k2,k3", type=_names)
    ea_flag("--strategy", "EA strategy", choices=FIT_STRATEGIES)
    ea_flag("--population", "genomes per generation", type=int)
    ea_flag("--generations", "generations, rounded up to whole chunks", type=int)
    ea_flag("--genes", "candidate m, e.g. 4,8,12", type=_ints, dest="n_genes", metavar="GENES")
    ea_flag("--selection", "how m is chosen", choices=("heldout", "aic"))
    ea_flag("--cell-weights", "pf point weights in the fit (uniform: the paper)",
            choices=("uniform", "count", "sqrt_count"))
    ea_flag("--bins", "cell-means grid bins per feature", type=int)
    ea_flag("--min-count", "samples needed per pf cell", type=int)
    ea_flag("--refine-steps", "optax steps, 0: no refinement", type=int)
    run_flag("--threshold-quantile", "Q threshold (weak footholds) = this quantile of the pf slippage",
             type=float)
    ea_flag("--seed", "seed of the EA and the held-out split", type=int)
    fit.add_argument("--no-progress", action="store_true", help="no progress bar")
    _leaf(fit, _cmd_fit)

    score = sub.add_parser("score", help="assess a terrain with a fitted scorer (paper §4.3, eq. (14))")
    score.add_argument("--terrain", required=True, help="terrain .npy (with its .json sidecar)")
    score.add_argument("--scorer", required=True, help="scorer.json written by `foothold fit`")
    score.add_argument("--out", required=True, help="output folder")
    flag = _config_flags(score, "foothold.score:ScoreRunConfig")
    flag("--f", "foot movement in stance fx,fy,fz (world frame, m)", type=_floats)
    flag("--center", "local map centre x,y (m)", type=_floats, text="the terrain's centre")
    flag("--leg", "leg whose workspace excludes cells")
    _leaf(score, _cmd_score)


def _cmd_fit(args: argparse.Namespace) -> int:
    from foothold import evolve, fit

    ea = evolve.EvolveConfig(**_given(args, "strategy", "population", "generations", "n_genes",
                                      "selection", "cell_weights", "bins", "min_count",
                                      "refine_steps", "seed"))
    config = fit.FitRunConfig(data=args.data, evolve=ea, **_given(args, "features", "threshold_quantile"))
    fitted = fit.fit_run(config, args.out, progress=not args.no_progress)
    meta = fitted.surface.metadata
    print(f"{args.out}: m = {meta['n_genes']}, train MAE {meta['train_mae']:.4g}, "
          f"held-out MAE {meta['heldout_mae']:.4g}")
    return 0


def _cmd_score(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from foothold import score

    config = score.ScoreRunConfig(terrain=args.terrain, scorer=args.scorer, **_given(args, "f", "center", "leg"))
    score.score_run(config, args.out)
    summary = json.loads((Path(args.out) / "summary.json").read_text())
    print(f"{args.out}: {summary['message']}")
    return int(summary["exit_code"])


# --- run (the whole pipeline) -------------------------------------------------------------

PIPELINE_PRESETS = ("quick", "paper", "gpu")  # foothold.pipeline.presets() (tests/test_pipeline.py)


@_group
def _add_run(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "run", help="the whole method end to end: terrain maps, primitive sweep, fit, scoring",
        description="Terrain K1-K3 maps -> primitive stance-trial sweep -> EA fit of the decision "
                    "surface -> foothold scoring of the rough terrain; one run folder per stage "
                    "under --out and a summary.json.")
    flag = _config_flags(parser, "foothold.pipeline:PipelineConfig")
    parser.add_argument("--preset", choices=PIPELINE_PRESETS, default="quick",
                        help="quick: 32 trials and a small EA (README: its time on a 2-core CPU); "
                             "paper: 5,600 trials; gpu: 35,840 trials (default quick)")
    parser.add_argument("--out", default="runs/quick", help="run folder (default runs/quick)")
    flag("--backend", "trial backend: auto = MuJoCo C on CPU, MJX on a GPU", choices=BACKENDS,
         text="the preset's")
    flag("--features", "features of the decision surface: k1,k2 or k1,k2,k3", type=_names,
         text="the preset's")
    flag("--terrain", "terrain PATH.npy to score", text="the preset's: the checked-in mock-up")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    _leaf(parser, _cmd_run)


def _cmd_run(args: argparse.Namespace) -> int:
    import dataclasses
    import json

    from foothold import pipeline

    from foothold import score

    config = dataclasses.replace(pipeline.preset(args.preset), **_given(args, "backend", "features", "terrain"))
    summary = pipeline.run_pipeline(config, args.out, resume=args.resume)
    print(json.dumps(summary, indent=2))
    return 0 if summary["local_map"]["found"] else score.NO_FOOTHOLD_EXIT


# --- walk (walking experiments, paper §5) -----------------------------------------------------

WALK_PATHS = ("straight", "square")  # foothold.gait.PATHS (tested)


def _walk_flags(parser: argparse.ArgumentParser) -> None:
    """Flags shared by the walking commands: the test terrain, the walk, the runs."""
    ground = parser.add_mutually_exclusive_group()
    ground.add_argument("--terrain", default=None, help="terrain PATH.npy (with its .json sidecar)")
    _config_flags(ground, "foothold.experiments:ExperimentConfig")(
        "--terrain-seed", "seed of the rough-terrain mock-up walked on", type=int)
    exp = _config_flags(parser, "foothold.experiments:ExperimentConfig")
    exp("--terrain-size", "x y (m) of the seeded terrain", type=float, nargs=2)
    exp("--runs", "runs per strategy (they differ in seed: start pose, random draws)", type=int)
    walk = _config_flags(parser, "foothold.walk:WalkConfig")
    walk("--steps", "gait steps per walk", type=int)
    walk("--path", "straight, or the paper's 1 m square from its centre", choices=WALK_PATHS)
    walk("--backend", "auto: MJX on a GPU, MuJoCo C otherwise", choices=BACKENDS)
    walk("--seed", "seed of the runs' start poses and random draws", type=int)
    parser.add_argument("--step-length", type=float, default=None, help="m per straight step (default the gait's)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _experiment_config(args: argparse.Namespace):
    import dataclasses

    from foothold import experiments, gait, walk

    gait_config = gait.GaitConfig(**({} if args.step_length is None else {"step_length": args.step_length}))
    walk_config = walk.WalkConfig(gait=gait_config, **_given(args, "steps", "path", "backend", "seed"))
    given = _given(args, "terrain_seed", "terrain_size", "runs")
    return dataclasses.replace(experiments.ExperimentConfig(walk=walk_config), **given)


@_group
def _add_walk(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "walk", help="walk the robot over rough terrain with a foothold strategy (paper §5)",
        description="Tripod-gait walks with nominal, random or learned (scorer.json) footholds; "
                    "per-stance records, trunk paths, accumulated slippage (PNG) in --out.")
    parser.add_argument("--strategy", required=True, help="nominal, random or PATH/scorer.json")
    parser.add_argument("--out", required=True, help="run folder, e.g. runs/walk_random")
    _walk_flags(parser)
    _leaf(parser, _cmd_walk)


def _cmd_walk(args: argparse.Namespace) -> int:
    import json

    from foothold import experiments

    config = experiments.WalkRunConfig(experiment=_experiment_config(args), strategy=args.strategy,
                                       terrain=args.terrain)
    results = experiments.walk_run(config, args.out, progress=not args.no_progress)
    print(json.dumps(results["conditions"], indent=1, default=lambda v: None)[:2000])

# --- render -------------------------------------------------------------------------------

def _headless_gl() -> None:
    """MuJoCo picks its OpenGL platform once, at ``import mujoco``: EGL (offscreen, no display
    needed) unless MUJOCO_GL names another or a display exists. Call before importing a stage."""
    import os

    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")


@_group
def _add_render(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("render", help="offscreen pictures of the simulation (MuJoCo Renderer, EGL)")
    what = parser.add_subparsers(dest="what", metavar="WHAT")
    what.required = True
    feet = what.add_parser(
        "trials", help="close-ups of a sweep's feet per class at the start and end of their loaded phase",
        description="Picks feet of each class (flat, concave, convex, slopes) and group (hole bowl, "
                    "foot of the step, peak tip) of a MuJoCo C sweep, re-simulates their trials "
                    "(checking the dataset's foot positions) and writes one PNG per group plus index.json.")
    feet.add_argument("--data", required=True, help="sweep run folder made with --backend c, e.g. runs/sweep_paper")
    feet.add_argument("--out", required=True, help="output folder, e.g. runs/sweep_paper/renders")
    _config_flags(feet, "foothold.trial_renders:render_trial_feet")(
        "--per-class", "feet per class or group, at evenly spaced quantiles of slippage", type=int)
    _leaf(feet, _cmd_render_trials)
    walk = what.add_parser(
        "walk", help="an animated GIF of one walker of a walk run, its chosen footholds marked",
        description="Replays the robot's recorded poses of a `foothold walk` (or experiments) run folder "
                    "over its terrain; the camera follows the trunk; chosen footholds are green dots.")
    walk.add_argument("--walk", required=True, help="walk run folder, e.g. runs/walk_random")
    walk.add_argument("--out", required=True, help="GIF file to write")
    add = _config_flags(walk, "foothold.experiments:render_walk")
    add("--walker", "walker (condition x run) index", type=int)
    add("--frames", "frames of the GIF, evenly spaced over the walk", type=int)
    add("--fps", "frames per second", type=float)
    _leaf(walk, _cmd_render_walk)


def _cmd_render_walk(args: argparse.Namespace) -> int:
    _headless_gl()
    from foothold import experiments

    print(experiments.render_walk(args.walk, args.out, **_given(args, "walker", "frames", "fps")))
    return 0


def _cmd_render_trials(args: argparse.Namespace) -> int:
    _headless_gl()
    from foothold import trial_renders

    for path in trial_renders.render_trial_feet(args.data, args.out, **_given(args, "per_class")):
        print(path)
    return 0


# --- reproduce (the paper end to end, walking included) ---------------------------------------

REPRODUCE_PRESETS = ("quick", "paper")  # foothold.reproduce.presets() (tested)


@_group
def _add_reproduce(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "reproduce", help="the paper end to end: primitive sweep, walking data, three fits, Fig. 9 and 10",
        description="Primitive sweep -> random-foothold walking data -> scorers walk_k123, prim_k12, "
                    "prim_k123 -> the five walking conditions on a test terrain no scorer was trained on "
                    "-> report.md with the figures, the results table, the config and the time per stage.")
    parser.add_argument("--preset", choices=REPRODUCE_PRESETS, default="quick",
                        help="quick: minutes on a 2-core CPU; paper: the paper's scale (default quick)")
    parser.add_argument("--out", required=True, help="run folder, e.g. runs/reproduce_quick")
    parser.add_argument("--terrain-seed", type=int, default=None,
                        help="test terrain seed (the walking data use seed + 1; default the preset's)")
    parser.add_argument("--backend", choices=BACKENDS, default="auto",
                        help="every stage's engine: auto = MJX on a GPU, MuJoCo C otherwise (default auto)")
    parser.add_argument("--walk-backend", choices=BACKENDS, default=None,
                        help="the walks' engine (walking data and experiments), default --backend's; a few "
                             "walkers walk faster on MuJoCo C than on MJX, also on a GPU (docs/design/walking.md)")
    parser.add_argument("--render-frames", type=int, default=None,
                        help="frames of the GIF of each condition's first run (0: no renders; "
                             "default the preset's)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    _leaf(parser, _cmd_reproduce)


def _cmd_reproduce(args: argparse.Namespace) -> int:
    import dataclasses
    import json

    _headless_gl()
    from foothold import reproduce

    config = reproduce.preset(args.preset).with_backend(args.backend, args.walk_backend)
    if args.terrain_seed is not None:
        config = config.with_terrain_seed(args.terrain_seed)
    if args.render_frames is not None:
        config = dataclasses.replace(config, render_frames=args.render_frames)
    summary = reproduce.reproduce(config, args.out, progress=not args.no_progress)
    print(json.dumps({"expected": summary["expected"], "seconds": summary["seconds"]}, indent=1))
    return 0


# --- bench (benchmark records and the tables made from them) ---------------------------------

# foothold.bench_stages.STAGES and DEFAULT_STAGES, spelled out so --help imports nothing (tested)
BENCH_STAGES = ("features", "trials_c", "trials_mjx", "sweep", "evolve", "scorer", "walk", "step_parts")
BENCH_DEFAULT_STAGES = ("features", "trials_c", "trials_mjx", "sweep", "evolve", "scorer", "walk")


@_group
def _add_bench(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "bench", help="time the stages; records into benchmarks/results/<device>.json; the docs' tables",
        description="Runs the stage benchmarks (peers side by side, compile time apart from run time) and "
                    "appends one record each to OUT_DIR/<device-kind>.json; prints their table. With "
                    "--table: no benchmarks, rewrites the generated tables of README.md and "
                    "docs/design/physics.md from the record files.")
    parser.add_argument("--quick", action="store_true", help="minutes on a 2-core CPU (CI)")
    parser.add_argument("--stage", nargs="+", choices=BENCH_STAGES, default=None, metavar="STAGE",
                        help=f"stages to run, of {', '.join(BENCH_STAGES)} (default: all but step_parts)")
    parser.add_argument("--out-dir", default=None, help="record folder (default: the checkout's benchmarks/results)")
    parser.add_argument("--batch", type=int, default=None, help="worlds per call of the trial stages")
    parser.add_argument("--set", default="", metavar="NAME=VALUE,...", type=_override_text, dest="overrides",
                        help="TrialConfig overrides for the trial and sweep stages (their physics fields for the walk stage), "
                             "e.g. iterations=5 (in the records)")
    parser.add_argument("--physics-only", action="store_true", help="trial stages: the physics alone")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per measure (default: per stage)")
    parser.add_argument("--compile-cache", action="store_true",
                        help="keep JAX's persistent compilation cache (compile_s then times cache loads)")
    parser.add_argument("--table", action="store_true", help="only rewrite the docs' tables from the records")
    _leaf(parser, _cmd_bench)


def _override_text(text: str) -> str:
    from foothold import bench

    return bench.override_text(text)


def _cmd_bench(args: argparse.Namespace) -> int:
    from foothold import bench, devices

    if not (args.compile_cache or args.table):  # compile_s times compiles, not cache loads
        devices.no_compilation_cache()

    out_dir = args.out_dir or bench.RESULTS
    if args.table:
        for path in bench.write_docs(out_dir):
            print(path)
        print(bench.block_text("summary", bench.all_records(out_dir)))
        return 0
    options = bench.BenchOptions(quick=args.quick, batch=args.batch, overrides=bench.parse_overrides(args.overrides),
                                 physics_only=args.physics_only, repeats=args.repeats)
    records = bench.run(args.stage or BENCH_DEFAULT_STAGES, options, out_dir)
    print(bench.table(bench.latest(records, with_overrides=True), [r["name"] for r in records], overrides_column=True))
    print(f"records appended to {out_dir}")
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
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    with interrupts.handling():  # a Ctrl-C that a callback dropped is raised again (foothold.interrupts)
        return _run(args, argv)


def _run(args: argparse.Namespace, argv: list[str]) -> int:
    """The command of ``args``; a stop or a named error becomes its line and exit code."""
    try:
        from foothold import devices

        devices.use_compilation_cache()  # FOOTHOLD_JAX_CACHE=off disables it (README)
        code = int(args.func(args) or 0)
        interrupts.check()  # a stop that a callback dropped, where no loop checked after it
        return code
    except KeyboardInterrupt:
        return _stopped(args, argv, "interrupted (Ctrl-C)", EXIT_INTERRUPT)
    except Terminated:
        return _stopped(args, argv, "terminated (SIGTERM)", EXIT_TERMINATED)
    except MemoryError:
        return _stopped(args, argv, "out of memory (a size too large for this machine?)", EXIT_MEMORY)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        # Named input errors (TerrainError, ScorerFormatError, RunError, ...) end with a clear
        # message, the flag that set a refused field, and exit code 2 (or the error's own
        # code, RunLockedError's 75), not a traceback.
        flag = _flag_of(args, getattr(exc, "field", None))
        where = f"{flag}: " if flag else ""
        _say(f"foothold: error: {type(exc).__name__}: {where}{exc}")
        return int(getattr(exc, "exit_code", EXIT_INPUT))
    except OSError as exc:
        what = f"{exc.strerror or exc}" + (f": {exc.filename}" if exc.filename else "")
        return _stopped(args, argv, f"error: {type(exc).__name__}: {what}", EXIT_OS)


def _stopped(args: argparse.Namespace, argv: list[str], what: str, code: int) -> int:
    """One line: what stopped the run, what its folder kept, and the command that continues."""
    out = getattr(args, "out", None)
    try:
        from foothold import runs

        kept = runs.describe_kept(out) if out else "nothing was written"
    except (OSError, ImportError):
        kept = f"see {out}"
    again = ["foothold", *argv]
    if hasattr(args, "resume") and not args.resume:
        again.append("--resume")
    _say(f"foothold: {what}; {kept}; to continue, run: {shlex.join(again)}")
    return code


def _say(line: str) -> None:
    print(" ".join(line.split()), file=sys.stderr)  # always one line


if __name__ == "__main__":
    sys.exit(main())
