"""What the labels of a sweep say: slippage by terrain class, and whether feet stood on their
cells (SPEC §4; the paper's ranking, Fig. 7 and §4.2).

Classes of a foot sample, from its foothold cell's K1..K3:

* flat: K2 < 1 mm; concave: K1 < -0.5 cm (holes, grooves, the foot of a wall); convex:
  K1 > 0.5 cm (peaks, ridges, top edges); in between, slopes: *into f* (K3 >= pi/2, the surface
  faces the foot's movement) or *away from f*.

A sweep carries two sets of K1..K3 per sample: on the foot surface (``k1``.., what the learner
sees) and on the terrain itself (``terrain_k1``..). The rest table answers "does a foot sent to
a cell stand on it": for the feet sent into the hole bowl and to the foot of the step (terrain
K1 < -0.5 cm) and to the peak's tip (terrain K1 > 0.5 cm), how far the foot centre stands, when
its loaded phase starts, above (a) its cell's terrain height + the foot radius and (b) its
target, the height at which the sphere rests over the cell.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from foothold import robot
from foothold.status import STATUS
from foothold.terrain import PRIMITIVES

FLAT_K2 = 0.001  # m
CURVED_K1 = 0.005  # m: |K1| above this is concave / convex
ON_CELL = 0.002  # m: a foot centre this close above its height stands on its cell
CLASSES = ("flat", "concave", "convex", "slope into f", "slope away from f")


def classify(k1: np.ndarray, k2: np.ndarray, k3: np.ndarray) -> np.ndarray:
    """Class name of each sample (object array), see the module docstring."""
    cls = np.where(k3 >= np.pi / 2, "slope into f", "slope away from f").astype(object)
    cls[k2 < FLAT_K2] = "flat"
    cls[k1 < -CURVED_K1] = "concave"
    cls[k1 > CURVED_K1] = "convex"
    return cls


def _stats(values: np.ndarray) -> dict[str, float | int]:
    if values.size == 0:
        return {"n": 0}
    return {"n": int(values.size), "median": float(np.median(values)),
            "p90": float(np.percentile(values, 90))}


def class_table(samples: Mapping[str, np.ndarray], *, on: str = "foot surface") -> dict[str, dict]:
    """Slippage median and p90 per class over the ok samples, classes from the features on the
    foot surface (``on="foot surface"``) or on the terrain (``on="terrain"``); plus flat ground
    (primitives of height 0, every foot on flat ground)."""
    prefix = "" if on == "foot surface" else "terrain_"
    ok = samples["status"] == STATUS["ok"]
    cls = classify(samples[prefix + "k1"], samples[prefix + "k2"], samples[prefix + "k3"])
    slip = samples["slippage"]
    table = {"flat ground (height 0)": _stats(slip[ok & (samples["height"] == 0)])}
    table.update({c: _stats(slip[ok & (cls == c)]) for c in CLASSES})
    return table


def rest_groups(samples: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The feet of the rest table, by terrain K1: name -> boolean mask over the samples."""
    kind, tk1 = samples["kind"], samples["terrain_k1"]
    return {"hole bowl (hole, terrain K1 < -0.5 cm)": (kind == PRIMITIVES.index("hole")) & (tk1 < -CURVED_K1),
            "foot of the step (step, terrain K1 < -0.5 cm)": (kind == PRIMITIVES.index("step")) & (tk1 < -CURVED_K1),
            "peak tip (peak, terrain K1 > 0.5 cm)": (kind == PRIMITIVES.index("peak")) & (tk1 > CURVED_K1)}


def rest_table(samples: Mapping[str, np.ndarray]) -> dict[str, dict]:
    """Per group of feet (hole bowl, foot of the step, peak tip: by terrain K1), how far the
    foot centre stands above its cell's terrain height + radius and above its target when its
    loaded phase starts (mm), the fraction within ON_CELL of each, the slippage (all / on
    the cell / above it, by the target measure) and the off_cell count."""
    groups = rest_groups(samples)
    z = samples["p_start"][:, 2]
    above_cell = z - (samples["cell_height"] + robot.FOOT_RADIUS)
    above_target = z - samples["target"][:, 2]
    status, slip = samples["status"], samples["slippage"]
    sent = (status == STATUS["ok"]) | (status == STATUS["off_cell"])  # reachable, stood, finite
    out = {}
    for name, group in groups.items():
        m = group & sent
        on = above_target[m] < ON_CELL
        out[name] = {
            "n": int(m.sum()),
            "above_cell_mm": _stats(above_cell[m] * 1e3),
            "above_target_mm": _stats(above_target[m] * 1e3),
            "on_cell_fraction_by_cell_height": float(np.mean(above_cell[m] < ON_CELL)) if m.any() else None,
            "on_cell_fraction_by_target": float(np.mean(on)) if m.any() else None,
            "off_cell": int((status[m] == STATUS["off_cell"]).sum()),
            "slippage_median": {"all": _median(slip[m]), "on the cell": _median(slip[m][on]),
                                "above it": _median(slip[m][~on])},
        }
    return out


def _median(values: np.ndarray) -> float | None:
    values = values[np.isfinite(values)]
    return float(np.median(values)) if values.size else None


def label_report(samples: Mapping[str, np.ndarray]) -> dict:
    """The label summary of a sweep (written as ``labels.json`` next to its shards)."""
    codes = {v: k for k, v in STATUS.items()}
    status, counts = np.unique(samples["status"], return_counts=True)
    rest = np.asarray(samples["rest_offset"])
    return {
        "samples": int(samples["status"].size),
        "status": {codes[int(s)]: int(n) for s, n in zip(status, counts)},
        "rest_offset_mm": _stats(rest[np.isfinite(rest)] * 1e3),
        "slippage_by_class": class_table(samples),
        "slippage_by_terrain_class": class_table(samples, on="terrain"),
        "rest": rest_table(samples),
    }
