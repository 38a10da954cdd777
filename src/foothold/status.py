"""Per-foot status codes of a stance trial (paper §4.1; SPEC §4: feet that do not come to rest
where they were sent are flagged, not mixed into the labels).

``foothold.trials`` sets them, ``foothold.dataset`` stores and documents them, and every reader
keeps the samples with ``STATUS["ok"]``. The table is a plain dict of name -> int8 code, in a
module of its own with no imports, so that the simulation and the numpy-only dataset both read
it from here and neither imports the other for it.
"""

from __future__ import annotations

STATUS = {
    "ok": 0,  # the foot stood where it was sent and its loaded phase was measured
    "nonfinite": 1,  # the world's state blew up (NaN/Inf): all six feet
    "fell": 2,  # the trunk dropped over its loaded feet or tilted too far: all six feet
    "unreachable": 3,  # the leg's inverse kinematics failed at some step
    # the foot rested, when its loaded phase started, more than TrialConfig.rest_tolerance above
    # the height where the sphere touches its cell: held up by other ground, not the cell's
    "off_cell": 4,
}


def describe_codes() -> str:
    """The codes as text, "0 ok, 1 nonfinite, ..." (the dataset schema's documentation)."""
    return ", ".join(f"{code} {name}" for name, code in STATUS.items())
