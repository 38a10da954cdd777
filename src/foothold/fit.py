"""The ``fit`` stage (paper §4.2): a dataset run folder -> a fitted scorer run folder.

Loads the samples of a sweep (``foothold.dataset.load_samples``), keeps those with status ok,
reduces them to cell means pf and evolves the decision surface over them (``foothold.evolve``),
and writes ``scorer.json`` (``foothold.scorer.Scorer``), ``fit.json`` (the surface's record and
the primitive ranking check of the paper's finding), ``pf.npz`` and Fig. 7.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from foothold import evolve, runs
from foothold.bounds import check_float
from foothold.evolve import EvolveConfig
from foothold.scorer import (
    FEATURES, K_DISTANCE, Scorer, ScorerConfig, ScorerFormatError, Support, check_features,
)
from foothold.status import STATUS


@dataclasses.dataclass(frozen=True, kw_only=True)
class FitRunConfig:
    data: str  # dataset run folder (foothold.dataset.load_samples)
    features: tuple[str, ...] = FEATURES
    evolve: EvolveConfig = dataclasses.field(default_factory=EvolveConfig)
    threshold_quantile: float = 0.9  # Q threshold = this quantile of the pf slippage means
    k: float = K_DISTANCE

    def __post_init__(self):
        check_features(self.features)
        if not isinstance(self.evolve, EvolveConfig):
            raise ScorerFormatError(f"evolve must be an EvolveConfig, got {type(self.evolve).__name__}")
        check_float(self.threshold_quantile, "threshold_quantile", error=ScorerFormatError, low=0.0,
                    high=1.0, low_open=True)
        ScorerConfig(k=self.k)  # the scorer's own bounds on k, checked before any work


def samples_matrix(samples, features: tuple[str, ...]):
    """K (N, d) of the chosen features and slippage r (N,) of the samples with status ok."""
    missing = [name for name in (*features, "slippage", "status") if name not in samples]
    if missing:
        raise ScorerFormatError(f"samples lack fields {missing}")
    ok = np.asarray(samples["status"]) == STATUS["ok"]
    K = np.stack([np.asarray(samples[name], np.float64)[ok] for name in features], axis=1)
    return K, np.asarray(samples["slippage"], np.float64)[ok]


@runs.locked_stage
def fit_run(config: FitRunConfig, out: str | os.PathLike, *, progress: bool = True) -> Scorer:
    """Fits a scorer on a dataset run and writes scorer.json, fit.json, pf.npz and Fig. 7.
    Sizes are checked against the data (``evolve.check_fit_size``) before the run folder is."""
    from foothold import dataset, plots

    samples = dataset.load_samples(config.data)
    K, r = samples_matrix(samples, config.features)
    pf, bounds = evolve.prepare_pf(K, r, config.evolve)
    evolve.check_fit_size(pf, config.evolve)
    out = runs.prepare_run(out, config, kind="fit", resume=True)
    surface = evolve.fit_pf(pf, bounds, config.evolve, checkpoint_dir=out / "checkpoints",
                            progress=progress)
    surface.metadata.update(n_samples=int(len(r)), data=str(config.data))
    threshold = float(np.quantile(pf.mean, config.threshold_quantile))
    where = dataset.feature_surface(config.data)
    scorer = Scorer(surface, ScorerConfig(k=config.k, q_threshold=threshold), tuple(config.features),
                    support=Support.from_bins(pf.edges, pf.index),
                    feature_surface=where["surface"],
                    foot_radius=float(where.get("foot_radius", Scorer.foot_radius)))
    scorer.save(out / "scorer.json")
    runs.atomic_write_npz(out / "pf.npz", centers=pf.centers, mean=pf.mean, count=pf.count,
                          index=pf.index, **{f"edges_{j}": e for j, e in enumerate(pf.edges)})
    report = {"surface": surface.metadata, "q_threshold": threshold, "features": list(config.features),
              "mean_p_by_class": mean_p_by_class(scorer, samples)}
    if "kind" in samples and "height" in samples:
        report["primitive_ranking"] = primitive_ranking(scorer, samples)
    runs.atomic_write_json(out / "fit.json", report)
    plots.decision_surface_figure(surface, pf, out / "decision_surface.png")
    return scorer


def primitive_ranking(scorer: Scorer, samples, *, flat_k2: float = 1e-4) -> dict:
    """Mean learned P over the ok samples of each primitive where the foot stood on the feature
    (K2 > ``flat_k2`` m), and over flat samples (K2 <= flat_k2). The paper's result holds when
    peaks and step edges score worse (higher P) than holes and flat cells (``holds``)."""
    from foothold.terrain import PRIMITIVES

    K, _ = samples_matrix(samples, FEATURES)
    ok = np.asarray(samples["status"]) == STATUS["ok"]
    kind = np.asarray(samples["kind"])[ok]
    columns = list(scorer.feature_columns)
    p = scorer.surface.predict(K[:, columns])
    on_feature = K[:, 1] > flat_k2
    means = {}
    for i, name in enumerate(PRIMITIVES):
        sel = on_feature & (kind == i)
        if sel.any():
            means[name] = {"mean_p": float(p[sel].mean()), "n": int(sel.sum())}
    if (~on_feature).any():
        means["flat"] = {"mean_p": float(p[~on_feature].mean()), "n": int((~on_feature).sum())}
    worse, better = ("peak", "step"), ("hole", "flat")
    present = all(name in means for name in worse + better)
    holds = present and min(means[w]["mean_p"] for w in worse) > max(means[b]["mean_p"] for b in better)
    return {"mean_p": means, "worse": list(worse), "better": list(better), "holds": bool(holds)}


def mean_p_by_class(scorer: Scorer, samples) -> dict:
    """Mean learned P over the ok samples of each terrain class (``foothold.labels.classify`` on
    the K1..K3 the scorer reads), with the samples' own mean slippage beside it; ``order`` says
    whether P ranks concave <= flat < convex, the paper's ranking."""
    from foothold import labels

    K, r = samples_matrix(samples, FEATURES)
    cls = labels.classify(K[:, 0], K[:, 1], K[:, 2])
    p = scorer.surface.predict(K[:, list(scorer.feature_columns)])
    out = {c: {"mean_p": float(p[cls == c].mean()), "mean_slippage": float(r[cls == c].mean()),
               "n": int((cls == c).sum())} for c in labels.CLASSES if (cls == c).any()}
    if all(c in out for c in ("concave", "flat", "convex")):
        out["order"] = {"concave <= flat": out["concave"]["mean_p"] <= out["flat"]["mean_p"],
                        "flat < convex": out["flat"]["mean_p"] < out["convex"]["mean_p"]}
    return out
