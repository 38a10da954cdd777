"""The whole method end to end (paper §4): data -> learning -> regular operation.

``foothold run --preset quick`` is the README's first command: it

1. draws the checked-in rough-terrain mock-up and its K1..K3 maps (paper §3.2, §5),
2. runs a primitive sweep of stance trials (paper §4.1, second strategy) into ``sweep/``,
3. fits the decision surface P by the EA over the polynomial basis with float64 Gram least
   squares (paper §4.2) into ``fit/`` (``scorer.json``, Fig. 7),
4. scores the rough terrain with Q = P + k K4 and assesses one leg's 15 x 15 local map
   (paper §4.3, Fig. 8) into ``score/``,

and writes ``summary.json`` with the numbers a reader checks first. Each stage is its own run
folder with config, versions, device and git revision, so stages can be rerun alone with the
``foothold terrain/collect/fit/score`` commands. Presets are config instances in one registry.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

from foothold import bounds, runs
from foothold.evolve import QUICK_EVOLVE, EvolveConfig
from foothold.scorer import FEATURES, check_features

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_TERRAIN = REPO_ROOT / "terrains" / "rough_default.npy"


class PipelineError(ValueError):
    """The pipeline cannot run as configured (unknown preset, missing terrain, ...)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class PipelineConfig:
    sweep: str = "quick"  # foothold.collect.PRESETS name
    features: tuple[str, ...] = FEATURES
    evolve: EvolveConfig = dataclasses.field(default_factory=EvolveConfig)
    terrain: str = str(DEFAULT_TERRAIN)
    backend: str = "auto"  # trial backend: auto (MuJoCo C on CPU, MJX on GPU), c, mjx, warp
    f: tuple[float, float, float] = (-0.04, 0.0, 0.0)  # stance foot movement for the maps, m

    def __post_init__(self):
        from foothold import collect, features, sim

        collect.preset(self.sweep)  # SweepConfigError for an unknown preset name
        check_features(self.features)
        if not isinstance(self.evolve, EvolveConfig):
            raise PipelineError(f"evolve must be an EvolveConfig, got {type(self.evolve).__name__}")
        if self.backend not in sim.BACKENDS:
            raise PipelineError(f"backend must be one of {sim.BACKENDS}, got {self.backend!r}")
        features.check_f(self.f)


def presets() -> dict[str, PipelineConfig]:
    """The named pipeline configs (`foothold run --preset NAME`)."""
    return {
        # 32 trials and a small EA: its time on a 2-core CPU is in the README.
        "quick": PipelineConfig(
            sweep="quick",
            evolve=QUICK_EVOLVE,
        ),
        # The paper's scale: 5,600 trials, population 256, m chosen among 4..12.
        "paper": PipelineConfig(sweep="paper", evolve=EvolveConfig()),
        "gpu": PipelineConfig(sweep="gpu", evolve=EvolveConfig()),
    }


def preset(name: str) -> PipelineConfig:
    return bounds.choose(presets(), name, error=PipelineError)


@runs.locked_stage
def run_pipeline(config: PipelineConfig | str, out: str, *, resume: bool = False,
                 progress: bool = True) -> dict[str, Any]:
    """Runs every stage into ``out``/{terrain,sweep,fit,score}; returns the summary (its
    ``local_map.found`` is false when the scored local map has no admissible cell)."""
    from foothold import collect, fit, score, scorer, terrain_report
    from foothold.terrain import load_terrain

    config = preset(config) if isinstance(config, str) else config
    # Before JAX starts any backend (run metadata names the device): GPU sweeps reproducible.
    collect.request_deterministic_xla()
    collect.request_lazy_gpu_memory()
    # Every input is checked before the first stage runs, so a bad flag never costs a sweep.
    if not Path(config.terrain).exists():
        raise PipelineError(f"terrain {config.terrain} not found")
    terrain = load_terrain(config.terrain)
    root = runs.prepare_run(out, config, kind="pipeline", resume=True)
    timings: dict[str, float] = {}

    def stage(name):
        def wrap(fn):
            tic = time.perf_counter()
            value = fn()
            timings[name] = round(time.perf_counter() - tic, 2)
            if progress:
                print(f"[foothold] {name}: done in {timings[name]:.1f} s", flush=True)
            return value
        return wrap

    terrain_dir = root / "terrain"
    stage("terrain")(lambda: (runs.prepare_run(terrain_dir, {"terrain": config.terrain, "f": config.f},
                                               kind="terrain", resume=True),
                              terrain_report.write_report(terrain, terrain_dir, config.f)))
    sweep_dir = stage("sweep")(lambda: collect.collect_primitives(
        config.sweep, root / "sweep", resume=resume or (root / "sweep" / "config.json").exists(),
        backend=config.backend, progress=progress))
    fit_config = fit.FitRunConfig(data=str(sweep_dir), features=config.features, evolve=config.evolve)
    stage("fit")(lambda: fit.fit_run(fit_config, root / "fit", progress=progress))
    score_config = score.ScoreRunConfig(terrain=config.terrain, scorer=str(root / "fit" / "scorer.json"),
                                         f=config.f)
    stage("score")(lambda: score.score_run(score_config, root / "score"))

    fit_report = json.loads((root / "fit" / "fit.json").read_text())
    manifest = json.loads((sweep_dir / "manifest.json").read_text())
    local = json.loads((root / "score" / "local_map.json").read_text())
    labels = json.loads((sweep_dir / "labels.json").read_text())
    fitted = scorer.Scorer.load(root / "fit" / "scorer.json")
    support = {"terrain": score.terrain_unknown_fraction(fitted, terrain, config.f),
               "straight_walk_local_maps": score.walk_map_report(fitted, terrain)}
    runs.atomic_write_json(root / "score" / "support.json", support)
    summary = {
        "preset_sweep": config.sweep,
        "trials": manifest.get("n_trials"),
        "sample_counts": manifest.get("counts"),
        "backend": manifest.get("backend"),
        "fit": {k: fit_report["surface"].get(k) for k in ("strategy", "n_genes", "train_mae", "heldout_mae",
                                                    "n_pf_points")},
        "primitive_ranking_holds": fit_report.get("primitive_ranking", {}).get("holds"),
        "mean_p_by_class": fit_report.get("mean_p_by_class"),
        # what the labels say (foothold.labels): slippage by class, feet standing on their cells
        "labels": {k: labels[k] for k in ("status", "slippage_by_class", "rest")},
        # cells the scorer cannot judge, on the terrain and on a straight walk's local maps, and
        # how often the distance term leaves the foot on its expected cell (k = 8)
        "unknown_fraction_terrain": support["terrain"]["unknown_fraction"],
        "unknown_fraction_walk_maps": support["straight_walk_local_maps"]["unknown_fraction"],
        "min_p_admissible": support["terrain"]["min_p_admissible"],
        "walk_maps": support["straight_walk_local_maps"],
        "local_map": {k: local.get(k) for k in ("leg", "found", "best_xy", "best_q", "verdict_counts")},
        "seconds": timings,
        "figures": sorted(str(p.relative_to(root)) for p in root.rglob("*.png")),
    }
    runs.atomic_write_json(root / "summary.json", summary)
    return summary
