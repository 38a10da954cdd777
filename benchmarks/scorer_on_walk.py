"""How each fitted scorer of a reproduction rates the footholds a walk really measured.

The `random` condition of ``foothold reproduce`` places feet on uniformly drawn cells of the unseen
test terrain, so its stances are an unbiased sample of what walking slippage looks like there. For
each scorer of the run (``fit_*/scorer.json``) this compares its P(K1..K3) with that slippage
(rank correlation, mean absolute error, P on the worst decile, P's spread), and for each scorer's
own condition what it chose (K4: distance to the expected foothold; slippage median and tails).
It also sets the walk's slippage on convex, flat and concave cells beside the stance trials' of
the run's primitive sweep: the scale the primitive-trained scorers learned.

    python benchmarks/scorer_on_walk.py runs/NAME

Writes benchmarks/acceptance/scorer_on_walk_<NAME>.json and prints it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from _common import write_acceptance  # noqa: E402
from foothold import dataset  # noqa: E402
from foothold.runs import run_metadata  # noqa: E402
from foothold.scorer import Scorer  # noqa: E402
from foothold.status import STATUS  # noqa: E402

CLASS_K1 = 0.005  # m: |K1| above this is concave / convex, as in slippage_by_class.py


def _classes(k1: np.ndarray) -> dict[str, np.ndarray]:
    return {"concave": k1 < -CLASS_K1, "flat-ish": np.abs(k1) <= CLASS_K1, "convex": k1 > CLASS_K1}


def _tail(slip: np.ndarray) -> dict[str, float]:
    return {"n": int(slip.size), "median": float(np.median(slip)), "p90": float(np.percentile(slip, 90)),
            "p99": float(np.percentile(slip, 99)), "mean": float(slip.mean())}


def analyse(run: Path) -> dict:
    exp = run / "experiments"
    stances = np.load(exp / "stances.npz")
    with np.load(exp / "walks.npz") as walks:
        conditions = [str(c) for c in walks["conditions"]]
        n_runs = int(walks["runs"])
    ok = stances["status"] == STATUS["ok"]
    condition = np.array(conditions)[stances["walker"] // n_runs]
    slip, K = stances["slippage"], stances["features"].astype(np.float64)

    rnd = ok & (condition == "random")
    worst = rnd & (slip >= np.percentile(slip[rnd], 90))
    out: dict = {"run": str(run), "random_stances_ok": int(rnd.sum()), "scorers": {}, "chosen": {}}
    for fit in sorted(run.glob("fit_*/scorer.json")):
        name = fit.parent.name.removeprefix("fit_")
        s = Scorer.load(fit)
        p = s.surface.predict(K[:, list(s.feature_columns)])
        good = rnd & np.isfinite(p)
        out["scorers"][name] = {
            "spearman_p_vs_slippage": float(spearmanr(p[good], slip[good]).statistic),
            "mae": float(np.mean(np.abs(p[good] - slip[good]))),
            "mean_p_worst_decile": float(p[good & worst].mean()),
            "mean_slippage_worst_decile": float(slip[good & worst].mean()),
            "p_p05_p95": [float(np.percentile(p[good], 5)), float(np.percentile(p[good], 95))],
            "k": float(s.config.k),
        }
    for name in conditions:
        mine = ok & (condition == name)
        out["chosen"][name] = {**_tail(slip[mine]), "mean_k4_mm": float(K[mine, 3].mean() * 1e3)}

    walk_by_class = {c: _tail(slip[rnd & m]) for c, m in _classes(K[:, 0]).items()}
    out["random_walk_by_class"] = walk_by_class
    sweep = run / "sweep"
    if (sweep / dataset.MANIFEST_NAME).is_file():
        samples = dataset.load_samples(sweep)
        keep = (samples["status"] == STATUS["ok"]) & np.isfinite(samples["slippage"])
        trial_slip, trial_k1 = samples["slippage"][keep], samples["k1"][keep]
        out["stance_trials_by_class"] = {c: _tail(trial_slip[m]) for c, m in _classes(trial_k1).items()}
        out["walk_over_trial_median"] = {c: walk_by_class[c]["median"] / out["stance_trials_by_class"][c]["median"]
                                         for c in walk_by_class}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", help="a foothold reproduce run folder")
    parser.add_argument("--out", default=None, help="JSON path (default benchmarks/acceptance/...)")
    args = parser.parse_args(argv)
    run = Path(args.run)
    result = analyse(run)
    result["meta"] = run_metadata()
    write_acceptance(result, f"scorer_on_walk_{run.name}", args.out, meta_key="meta")
    return 0


if __name__ == "__main__":
    sys.exit(main())
