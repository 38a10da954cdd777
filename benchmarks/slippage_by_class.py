"""Slippage / |f| by terrain class over a whole sweep dataset (issue 3 criterion (b), paper Fig. 7).

Classes come from each sample's foothold features, as in benchmarks/trial_acceptance.py
(`_common.classify`): flat, hole, deep depression (K1 <= -8 r / 2), slope into / away from f, peak/edge;
"unsplit" repeats the table with deep depressions counted as holes. Only samples with status ok.

    PYTHONPATH=src python benchmarks/slippage_by_class.py --data runs/paper_c

Writes benchmarks/acceptance/slippage_by_class_<run name>.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from _common import classify, write_acceptance  # noqa: E402

from foothold import dataset  # noqa: E402
from foothold.runs import run_metadata  # noqa: E402
from foothold.scorer import FEATURES  # noqa: E402
from foothold.status import STATUS  # noqa: E402

CLASSES = ("flat", "hole", "deep depression", "slope into", "slope away", "peak/edge")


def table(slippage: np.ndarray, cls: np.ndarray) -> dict:
    return {c: {"n": int((cls == c).sum()), "median": float(np.median(slippage[cls == c])),
                "p90": float(np.percentile(slippage[cls == c], 90))}
            for c in CLASSES if (cls == c).any()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a complete sweep run folder")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    samples = dataset.load_samples(args.data)
    ok = samples["status"] == STATUS["ok"]
    features = SimpleNamespace(features=np.stack([samples[k] for k in FEATURES], -1)[ok])
    slippage = samples["slippage"][ok]
    manifest = dataset.read_manifest(args.data)
    report = {"benchmark": "slippage_by_class", "data": str(args.data), "backend": manifest.get("backend"),
              "config_hash": manifest.get("config_hash"), "samples_ok": int(ok.sum()),
              "p90_order_holds": None,
              "by_class": table(slippage, classify(None, features)),
              "by_class_unsplit": table(slippage, classify(None, features, split_deep=False)),
              "metadata": run_metadata()}
    p90 = {c: v["p90"] for c, v in report["by_class"].items()}
    report["p90_order_holds"] = bool(min(p90["peak/edge"], p90["slope away"]) > max(p90["hole"], p90["flat"]))
    write_acceptance(report, f"slippage_by_class_{Path(args.data).name}", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
