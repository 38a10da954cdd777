"""The terrain stage (paper §3.2, §5): a terrain's K1..K3 maps, computed, saved and drawn.

``foothold terrain show`` and the first stage of ``foothold run`` write, into one folder, the
feature maps of the whole terrain for one foot-movement vector f (``features.npz``: K1, K2 in m,
K3 in rad, with f, cell and origin) and their pictures (``terrain.png``, ``features.png``, drawn by
``foothold.plots``, which never computes them).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np

from foothold import runs


@dataclasses.dataclass(frozen=True, kw_only=True)
class TerrainShowConfig:
    """``foothold terrain show``: pictures of one terrain file and its K1-K3 maps."""

    terrain: str
    out: str
    f: tuple[float, float, float] = (1.0, 0.0, 0.0)  # foot movement vector, world frame

    def __post_init__(self):
        from foothold.features import check_f

        check_f(self.f)  # the same bounds as `score`: a K3 map of a huge f would be all NaN


def write_report(terrain, out_dir: str | os.PathLike, f=(1.0, 0.0, 0.0)) -> list[str]:
    """Writes ``features.npz`` (K1-K3 for movement vector f, world frame), ``terrain.png`` and
    ``features.png`` into ``out_dir``; returns the paths written."""
    from foothold import plots
    from foothold.features import feature_maps

    out = Path(out_dir)
    maps = {k: np.asarray(v) for k, v in feature_maps(terrain.z, terrain.cell, f)._asdict().items()}
    runs.atomic_write_npz(out / "features.npz", compressed=True, f=np.asarray(f, np.float32),
                          cell=terrain.cell, origin=np.asarray(terrain.origin), **maps)
    plots.terrain_map(terrain, out / "terrain.png")
    plots.feature_map_figure(terrain, maps, f, out / "features.png")
    return [str(out / name) for name in ("terrain.png", "features.png", "features.npz")]


@runs.locked_stage
def terrain_show(config: TerrainShowConfig) -> list[str]:
    """Loads ``config.terrain``, records the run in ``config.out`` and writes its report there."""
    from foothold.terrain import load_terrain

    terrain = load_terrain(config.terrain)
    runs.prepare_run(config.out, config, kind="terrain-show")
    return write_report(terrain, config.out, config.f)
