"""Where each scorer of a reproduction can judge a terrain (the label issue's support figures).

For every ``fit_*/scorer.json`` of a ``foothold reproduce`` run folder, on a terrain file (default:
the checked-in rough mock-up ``terrains/rough_default.npy``): the share of unknown cells over the
whole terrain and the lowest admissible P there (``score.terrain_unknown_fraction``), and over
the local maps of a straight walk across it (``score.walk_map_report``: unknown cells, how often
the map centre is chosen, the spread of P and of k K4); plus the fit's mean P by terrain class.

    python benchmarks/support_check.py runs/NAME [--terrain T.npy]

Writes benchmarks/acceptance/support_check_<NAME>.json and prints it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from _common import write_acceptance  # noqa: E402
from foothold import score, terrain  # noqa: E402
from foothold.runs import run_metadata  # noqa: E402
from foothold.scorer import Scorer  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def check(run: Path, terrain_path: Path) -> dict:
    t = terrain.load_terrain(terrain_path)
    out: dict = {"run": str(run), "terrain": str(terrain_path), "scorers": {}}
    for path in sorted(run.glob("fit_*/scorer.json")):
        s = Scorer.load(path)
        fit = json.loads((path.parent / "fit.json").read_text())
        out["scorers"][path.parent.name] = {"terrain": score.terrain_unknown_fraction(s, t),
                                            "walk": score.walk_map_report(s, t),
                                            "mean_p_by_class": fit.get("mean_p_by_class")}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", help="a foothold reproduce run folder")
    parser.add_argument("--terrain", default=str(ROOT / "terrains" / "rough_default.npy"))
    parser.add_argument("--out", default=None, help="JSON path (default benchmarks/acceptance/...)")
    args = parser.parse_args(argv)
    result = check(Path(args.run), Path(args.terrain))
    result["meta"] = run_metadata()
    write_acceptance(result, f"support_check_{Path(args.run).name}", args.out, meta_key="meta")
    return 0


if __name__ == "__main__":
    sys.exit(main())
