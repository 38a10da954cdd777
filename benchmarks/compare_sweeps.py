"""MJX against MuJoCo C (or any two engines) over two sweeps of the same plan (paper §4.1 data).

Pairs the foot samples of two complete primitive-sweep run folders by (trial, leg), keeps the
pairs whose status is ok in both, and reports Spearman's rho of slippage, the median relative
difference, the status agreement and the per-class medians of both (foothold.labels classes on
the foot surface). The two sweeps must come from the same plan (same trials and targets).

    PYTHONPATH=src python benchmarks/compare_sweeps.py runs/paper_c runs/paper_mjx_cpu

Writes benchmarks/acceptance/sweep_parity_<a>_vs_<b>.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from foothold import dataset, labels  # noqa: E402
from foothold.runs import atomic_write_json, run_metadata  # noqa: E402
from foothold.status import STATUS  # noqa: E402


def _keyed(samples: dict) -> dict[str, np.ndarray]:
    order = np.lexsort((samples["leg"], samples["trial"]))
    return {k: v[order] for k, v in samples.items()}


def compare(a_dir: str, b_dir: str) -> dict:
    from scipy.stats import spearmanr

    a, b = (_keyed(dataset.load_samples(d)) for d in (a_dir, b_dir))
    if not (np.array_equal(a["trial"], b["trial"]) and np.array_equal(a["leg"], b["leg"])):
        raise SystemExit("the two sweeps do not hold the same (trial, leg) samples")
    if "target" in a and not np.allclose(a["target"], b["target"], atol=1e-6):
        raise SystemExit("the two sweeps do not share a plan: foot targets differ")
    ok_a, ok_b = a["status"] == STATUS["ok"], b["status"] == STATUS["ok"]
    both = ok_a & ok_b
    sa, sb = a["slippage"][both], b["slippage"][both]
    rel = np.abs(sb - sa) / np.maximum(np.maximum(sa, sb), 1e-4)
    status_names = {v: k for k, v in STATUS.items()}
    agree = {}
    for code in np.unique(np.concatenate([a["status"], b["status"]])):
        agree[status_names.get(int(code), str(code))] = {
            "a": int((a["status"] == code).sum()), "b": int((b["status"] == code).sum()),
            "both": int(((a["status"] == code) & (b["status"] == code)).sum())}
    cls = labels.classify(a["k1"][both], a["k2"][both], a["k3"][both])
    by_class = {c: {"n": int((cls == c).sum()),
                    "median_a": float(np.median(sa[cls == c])), "median_b": float(np.median(sb[cls == c])),
                    "spearman": float(spearmanr(sa[cls == c], sb[cls == c]).statistic)}
                for c in labels.CLASSES if (cls == c).sum() > 2}
    ma, mb = (dataset.read_manifest(d) for d in (a_dir, b_dir))
    return {
        "a": {"run": str(a_dir), "engine": ma.get("engine"), "device": ma.get("device")},
        "b": {"run": str(b_dir), "engine": mb.get("engine"), "device": mb.get("device")},
        "samples": int(a["trial"].size), "ok_both": int(both.sum()),
        "spearman": float(spearmanr(sa, sb).statistic),
        "pearson": float(np.corrcoef(sa, sb)[0, 1]),
        "median_relative_difference": float(np.median(rel)),
        "p90_relative_difference": float(np.percentile(rel, 90)),
        "median_slippage": {"a": float(np.median(sa)), "b": float(np.median(sb))},
        "status": agree, "by_class": by_class,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("a", help="first sweep run folder (e.g. MuJoCo C)")
    parser.add_argument("b", help="second sweep run folder of the same plan (e.g. MJX)")
    parser.add_argument("--out", default=None, help="JSON path (default benchmarks/acceptance/...)")
    args = parser.parse_args(argv)
    result = compare(args.a, args.b)
    result["meta"] = run_metadata()
    out = Path(args.out or Path(__file__).parent / "acceptance"
               / f"sweep_parity_{Path(args.a).name}_vs_{Path(args.b).name}.json")
    atomic_write_json(out, result)
    print(f"spearman {result['spearman']:.4f} over {result['ok_both']} samples ok in both; "
          f"median relative difference {result['median_relative_difference']:.3f}; -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
