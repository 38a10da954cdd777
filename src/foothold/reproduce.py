"""The paper, end to end (§4, §5): data, learning, and the walking experiments of Fig. 9/10.

``foothold reproduce --preset quick`` runs, each stage a run folder under ``--out``:

1. ``sweep/``: the primitive sweep (§4.1, second strategy; ``foothold.collect``);
2. ``walkdata/``: random-foothold walks on a training terrain (§4.1, first strategy), in the
   same dataset format (``foothold.walkdata.collect_walk``);
3. ``fit_walk_k123/``, ``fit_prim_k12/``, ``fit_prim_k123/``: the three scorers of Fig. 9
   (``foothold.fit``);
4. ``experiments/``: the five conditions on a test terrain that no scorer was trained on
   (``foothold.experiments``): results.json, Fig. 9, Fig. 10;
5. ``report.md``: the figures, the results table, the config and the time of every stage.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from foothold import bounds, collect, experiments, gait, runs, sim, walk, walkdata
from foothold.evolve import QUICK_EVOLVE, EvolveConfig

CONDITIONS = ("flat", "random", "walk_k123", "prim_k12", "prim_k123")
FITS = {"walk_k123": ("walkdata", ("k1", "k2", "k3")), "prim_k12": ("sweep", ("k1", "k2")),
        "prim_k123": ("sweep", ("k1", "k2", "k3"))}


class ReproduceError(ValueError):
    """The reproduction is configured wrongly."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReproduceConfig:
    sweep: collect.SweepConfig = dataclasses.field(default_factory=lambda: collect.preset("paper"))
    walk_data: walkdata.WalkDataConfig = dataclasses.field(default_factory=walkdata.WalkDataConfig)
    evolve: EvolveConfig = dataclasses.field(default_factory=EvolveConfig)
    experiment: experiments.ExperimentConfig = dataclasses.field(default_factory=experiments.ExperimentConfig)
    # frames of the GIF of each condition's first run (experiments/renders/; 0: no renders)
    render_frames: int = 48

    def __post_init__(self):
        if not (isinstance(self.render_frames, int) and not isinstance(self.render_frames, bool)
                and (self.render_frames == 0 or 2 <= self.render_frames <= 2000)):
            raise ReproduceError(f"render_frames must be 0 or an integer in [2, 2000], got {self.render_frames!r}")
        if self.walk_data.terrain_seed == self.experiment.terrain_seed:
            raise ReproduceError("the walking data must come from another terrain than the test terrain "
                                 f"(both seed {self.experiment.terrain_seed})")

    def with_backend(self, backend: str, walk_backend: str | None = None) -> "ReproduceConfig":
        """Every stage on ``backend``, or the walks (walking data and experiments) on
        ``walk_backend`` when it is given; ``auto`` keeps what the config says."""
        walk_backend = backend if walk_backend is None else walk_backend
        sweep, data, exp = self.sweep, self.walk_data, self.experiment
        if backend != "auto":
            sweep = dataclasses.replace(sweep, trial=dataclasses.replace(sweep.trial, backend=backend))
        if walk_backend != "auto":
            data = dataclasses.replace(data, walk=dataclasses.replace(data.walk, backend=walk_backend))
            exp = dataclasses.replace(exp, walk=dataclasses.replace(exp.walk, backend=walk_backend))
        return dataclasses.replace(self, sweep=sweep, walk_data=data, experiment=exp)

    def resolved(self) -> "ReproduceConfig":
        """Each stage's ``auto`` engine made explicit (MJX on a GPU, MuJoCo C otherwise)."""
        walk_of = lambda c: dataclasses.replace(c, walk=dataclasses.replace(  # noqa: E731
            c.walk, backend=sim.resolve_backend(c.walk.backend)))
        trial = dataclasses.replace(self.sweep.trial, backend=sim.resolve_backend(self.sweep.trial.backend))
        return dataclasses.replace(self, sweep=dataclasses.replace(self.sweep, trial=trial),
                                   walk_data=walk_of(self.walk_data), experiment=walk_of(self.experiment))

    def with_terrain_seed(self, seed: int) -> "ReproduceConfig":
        """Test terrain ``seed``; the walking data then come from ``seed + 1``."""
        return dataclasses.replace(self, experiment=dataclasses.replace(self.experiment, terrain_seed=seed),
                                   walk_data=dataclasses.replace(self.walk_data, terrain_seed=seed + 1))


def presets() -> dict[str, ReproduceConfig]:
    quick_walk = walk.WalkConfig(steps=60, path="straight")
    square = walk.WalkConfig(gait=gait.GaitConfig(step_length=0.014), steps=350, path="square")
    return {
        # 2-core CPU: a 560-trial sweep, four 60-step random walks, a small EA, 15 walks of 60 steps
        "quick": ReproduceConfig(
            sweep=collect.SweepConfig(directions_deg=(0.0, 180.0), repeats=1, shard_trials=280),
            walk_data=walkdata.WalkDataConfig(walk=dataclasses.replace(quick_walk, seed=1), runs=4,
                                             runs_per_shard=4, terrain_seed=1),
            evolve=QUICK_EVOLVE,
            experiment=experiments.ExperimentConfig(walk=quick_walk, terrain_seed=0, runs=3),
            render_frames=24),
        # the paper: 5,600 trials, 8 square walks of 350 steps, the full EA, the 350-step square
        "paper": ReproduceConfig(
            walk_data=walkdata.WalkDataConfig(walk=dataclasses.replace(square, seed=1), runs=8,
                                             runs_per_shard=8, terrain_seed=1),
            experiment=experiments.ExperimentConfig(walk=square, terrain_seed=0, runs=3)),
    }


def preset(name: str) -> ReproduceConfig:
    return bounds.choose(presets(), name, error=ReproduceError)


@runs.locked_stage
def reproduce(config: ReproduceConfig, out, *, progress: bool = True) -> dict:
    """Runs every stage into ``out``; returns the summary (also ``summary.json``)."""
    from foothold import fit
    from foothold.scorer import Scorer

    collect.request_deterministic_xla()
    collect.request_lazy_gpu_memory()
    config = config.resolved()  # recorded resolved
    test = experiments.test_terrain(config.experiment)
    experiments.check_fits(config.experiment, test)  # before any stage runs
    root = runs.prepare_run(out, config, kind="reproduce", resume=True)
    seconds: dict[str, float] = {}

    def timed(name, fn):
        tic = time.perf_counter()
        value = fn()
        seconds[name] = round(time.perf_counter() - tic, 2)
        if progress:
            print(f"[foothold] {name}: done in {seconds[name]:.1f} s", flush=True)
        return value

    resume = lambda path: (root / path / "config.json").exists()  # noqa: E731
    timed("sweep", lambda: collect.collect_primitives(config.sweep, root / "sweep", resume=resume("sweep"),
                                                       progress=progress))
    timed("walkdata", lambda: walkdata.collect_walk(config.walk_data, root / "walkdata",
                                                    resume=resume("walkdata"), progress=progress))
    scorers = {}
    for name, (data, features) in FITS.items():
        fit_config = fit.FitRunConfig(data=str(root / data), features=features, evolve=config.evolve)
        scorers[name] = timed(f"fit_{name}", lambda c=fit_config, n=name: fit.fit_run(c, root / f"fit_{n}",
                                                                                   progress=progress))
    support = timed("support", lambda: {name: _support(s, test) for name, s in scorers.items()})
    results = timed("experiments", lambda: experiments.run_conditions(config.experiment, CONDITIONS, scorers,
                                                                      terrain=test, progress=progress))
    exp_dir = root / "experiments"
    exp_dir.mkdir(exist_ok=True)
    experiments.write_results(results, exp_dir, test, conditions=CONDITIONS)
    renders = timed("renders", lambda: _render_conditions(config, exp_dir)) if config.render_frames else {}
    summary = {
        "conditions": {c: {k: v for k, v in r.items() if "curves" not in k} for c, r in results["conditions"].items()},
        "expected": _expected(results),
        "support": support,
        "test_terrain_seed": config.experiment.terrain_seed,
        "walking_data_terrain_seed": config.walk_data.terrain_seed,
        "backend": config.sweep.trial.backend,
        "walk_backend": config.experiment.walk.backend,
        "seconds": seconds,
        "walk_env_steps_per_s": results["env_steps_per_s"],
        "renders": renders,
    }
    runs.atomic_write_json(root / "summary.json", summary)
    (root / "report.md").write_text(report_markdown(summary, config, root))
    return summary


def _expected(results: dict) -> dict:
    """The paper's findings, as measured here: prim_k123 at most half of random, flat lowest,
    primitives-trained at most walking-trained."""
    final = {c: r["final_slippage_mean"] for c, r in results["conditions"].items()}
    return {
        "prim_k123 <= random / 2": final["prim_k123"] <= 0.5 * final["random"],
        "flat lowest": final["flat"] == min(final.values()),
        "prim_k123 <= walk_k123": final["prim_k123"] <= final["walk_k123"],
        "ratio prim_k123 / random": round(final["prim_k123"] / max(final["random"], 1e-12), 3),
    }


def _support(scorer, terrain) -> dict:
    """Where a scorer can judge the test terrain: the share of unknown cells over the whole
    terrain and over a straight walk's local maps (outside the learned bounds or far from every
    pf point), how often the map centre is chosen there, the lowest admissible P (below zero: a
    negative slippage predicted)."""
    from foothold import score

    whole = score.terrain_unknown_fraction(scorer, terrain)
    walk = score.walk_map_report(scorer, terrain)
    return {"terrain_unknown_fraction": whole["unknown_fraction"],
            "walk_map_unknown_fraction": walk["unknown_fraction"],
            "chosen_centre_fraction": walk["chosen_centre_fraction"],
            "min_p_admissible": whole["min_p_admissible"]}


def _render_conditions(config: ReproduceConfig, exp_dir: Path) -> dict:
    """One GIF per condition (its first run) under ``experiments/renders/``; {condition: path
    relative to the run folder}, or {"skipped": why} where no OpenGL context can be made."""
    from foothold import render

    try:
        render.check_gl()
    except render.GLContextError as exc:
        return {"skipped": str(exc).splitlines()[0]}
    out = exp_dir / "renders"
    out.mkdir(exist_ok=True)
    return {c: str(experiments.render_walk(exp_dir, out / f"{c}.gif", walker=i * config.experiment.runs,
                                           frames=config.render_frames, size=(320, 240))
                   .relative_to(exp_dir.parent))
            for i, c in enumerate(CONDITIONS)}


def report_markdown(summary: dict, config: ReproduceConfig, root: Path) -> str:
    lines = ["# Adaptive foothold selection, reproduced", "",
             f"Test terrain: rough mock-up seed {summary['test_terrain_seed']} "
             f"({config.experiment.terrain_size[0]} m × {config.experiment.terrain_size[1]} m); walking data "
             f"from seed {summary['walking_data_terrain_seed']}; {config.experiment.runs} runs per condition, "
             f"{config.experiment.walk.steps} steps, path `{config.experiment.walk.path}`; sweep on "
             f"`{summary['backend']}`, walks on `{summary.get('walk_backend', summary['backend'])}`.", "",
             "![Fig. 9](experiments/fig9_accumulated_slippage.png)", "",
             "![Fig. 10](experiments/fig10_trunk_paths.png)", "",
             "| condition | accumulated slippage (mean ± std) | sliding, m (mean ± std) | median slippage per stance | mean K4, mm | unreachable stances | runs that fell |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for c, r in summary["conditions"].items():
        lines.append(f"| {c} | {r['final_slippage_mean']:.3f} ± {r['final_slippage_std']:.3f} | "
                     f"{r['final_sliding_m_mean']:.4f} ± {r['final_sliding_m_std']:.4f} | "
                     f"{r['median_slippage']:.4f} | {r['mean_k4_mm']:.1f} | {r['unreachable_stances']} | {r['falls']} |")
    renders = summary.get("renders", {})
    if "skipped" in renders:
        lines += ["", f"Renders skipped: {renders['skipped']}"]
    elif renders:
        lines += ["", "Renders (each condition's first run, chosen footholds green): "
                  + ", ".join(f"[{c}]({p})" for c, p in renders.items())]
    lines += ["", "Where each scorer can judge the test terrain (unknown: outside the learned bounds or far "
              "from every pf point):", "",
              "| scorer | unknown cells, whole terrain | unknown cells, straight walk's local maps | "
              "map centre chosen | lowest admissible P |", "| --- | --- | --- | --- | --- |"]
    for name, r in summary["support"].items():
        low = "none" if r["min_p_admissible"] is None else f"{r['min_p_admissible']:.4f}"
        lines.append(f"| {name} | {r['terrain_unknown_fraction']:.2%} | {r['walk_map_unknown_fraction']:.2%} | "
                     f"{r['chosen_centre_fraction']:.2%} | {low} |")
    lines += ["", "The paper's findings, measured here:", ""]
    lines += [f"- {k}: **{v}**" for k, v in summary["expected"].items()]
    lines += ["", "Time per stage (s): " + ", ".join(f"{k} {v}" for k, v in summary["seconds"].items()),
              f"; walks at {summary['walk_env_steps_per_s']:,} env-steps/s.", "",
              "Config (`config.json` holds all of it):", "", "```json",
              json.dumps(runs.to_jsonable(config), indent=1)[:4000], "```", ""]
    return "\n".join(lines)
