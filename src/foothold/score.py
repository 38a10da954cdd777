"""The ``score`` stage (paper §4.3, eq. (14), Fig. 8): a terrain and a fitted scorer -> Q maps.

Writes the Q map and the verdicts of the whole terrain (K4 = 0: every cell judged as a nominal
foothold) and the assessment of one leg's 15 x 15 local map around a centre, with its figure,
and ``summary.json``: whether a foothold was found and the one-line answer the CLI prints. A
local map in which every cell is excluded has no foothold: ``found`` is false, no cell is named
(``best_rc``, ``best_xy``, ``best_q`` are null) and ``foothold score`` exits with
:data:`NO_FOOTHOLD_EXIT`, never reporting an excluded cell as the choice.
"""

from __future__ import annotations

import dataclasses
import io
import os

import numpy as np

from foothold import runs
from foothold.bounds import check_float, check_floats, field_error
from foothold.scorer import EXCLUSION, LOCAL_MAP, Assessment, Scorer, ScorerFormatError, local_maps

NO_FOOTHOLD_EXIT = 3  # exit code of `foothold score` when the local map has no admissible cell


@dataclasses.dataclass(frozen=True, kw_only=True)
class ScoreRunConfig:
    terrain: str  # .npy terrain with its .json sidecar (foothold.terrain.load_terrain)
    scorer: str  # scorer.json
    f: tuple[float, float, float] = (-0.04, 0.0, 0.0)  # foot movement in stance, world frame, m
    center: tuple[float, float] | None = None  # world xy (m) of the local map; None: terrain centre
    leg: str = "LF"  # whose workspace excludes cells (foothold.robot.reachable_mask)
    trunk_height: float | None = None  # m above the ground at the centre; None: robot.STAND_HEIGHT

    def __post_init__(self):
        from foothold import features, robot, terrain

        if self.leg not in robot.LEGS:
            raise field_error(ScorerFormatError, "leg", f"must be one of {robot.LEGS}, got {self.leg!r}")
        features.check_f(self.f)  # FeatureError for a zero, tiny, huge or non-finite movement vector
        if self.center is not None:
            check_floats(self.center, "center", 2, error=ScorerFormatError,
                         low=-terrain.MAX_COORDINATE, high=terrain.MAX_COORDINATE)
        if self.trunk_height is not None:
            check_float(self.trunk_height, "trunk_height", error=ScorerFormatError, low=0.0,
                        high=0.2, low_open=True)


@runs.locked_stage
def score_run(config: ScoreRunConfig, out: str | os.PathLike) -> Assessment:
    """Q map of a whole terrain (K4 = 0) and the assessment of one leg's local map (Fig. 8).
    ``found`` of the result (and of summary.json) is false when no cell is admissible."""
    from foothold import features, plots, robot
    from foothold.terrain import load_terrain

    scorer = Scorer.load(config.scorer)
    terrain = load_terrain(config.terrain)
    f = features.check_f(config.f).astype(np.float64)
    rows, cols = terrain.z.shape
    cx, cy = config.center if config.center is not None else terrain.center
    center_rc = terrain.cell_of(np.array([[cx, cy]]))
    if ((center_rc < 0) | (center_rc >= np.array(terrain.z.shape))).any():
        raise ScorerFormatError(f"centre ({cx}, {cy}) lies off the terrain")
    out = runs.prepare_run(out, config, kind="score")
    surface = np.asarray(scorer.heights_for_features(terrain.z, terrain.cell))  # what K1..K3 are of
    full = features.feature_maps(surface, terrain.cell, f)
    K_full = np.stack([np.asarray(m) for m in full], axis=-1)
    whole = scorer.select(K_full[None], np.zeros(terrain.z.shape))
    runs.atomic_write_bytes(out / "q_map.npy", _npy_bytes(whole.q[0]))
    runs.atomic_write_bytes(out / "verdict_map.npy", _npy_bytes(whole.verdict[0]))

    K, k4 = local_maps(surface, terrain.cell, center_rc, f[None])
    half = LOCAL_MAP // 2
    r_idx = np.clip(center_rc[0, 0] + np.arange(-half, half + 1), 0, rows - 1)
    c_idx = np.clip(center_rc[0, 1] + np.arange(-half, half + 1), 0, cols - 1)
    heights = terrain.z[np.ix_(r_idx, c_idx)]
    # Trunk placed so that the leg's nominal foothold falls on the map centre (level, yaw 0).
    height = robot.STAND_HEIGHT if config.trunk_height is None else float(config.trunk_height)
    nominal = robot.nominal_footholds(height)[robot.LEGS.index(config.leg)]
    ground = float(terrain.z[center_rc[0, 0], center_rc[0, 1]])
    trunk = np.array([cx - nominal[0], cy - nominal[1], ground + height])
    xs = cx + (np.arange(LOCAL_MAP) - half) * terrain.cell
    ys = cy + (np.arange(LOCAL_MAP) - half) * terrain.cell
    points = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None], heights), axis=-1)
    reachable = np.asarray(robot.reachable_mask(robot.LEGS.index(config.leg), trunk, 0.0, points))
    local = scorer.select(K, k4, reachable[None])
    found = bool(local.found[0])
    counts = {name: int((local.verdict[0] == code).sum()) for name, code in EXCLUSION.items()}
    best_xy = [float(xs[local.best_rc[0, 1]]), float(ys[local.best_rc[0, 0]])]
    result = {
        "center_xy": [cx, cy], "center_rc": center_rc[0].tolist(), "leg": config.leg, "found": found,
        "best_rc": local.best_rc[0].tolist() if found else None,
        "best_q": float(local.best_q[0]) if found else None,
        "best_xy": best_xy if found else None,
        "verdict_counts": counts,
        "whole_map_verdict_counts": {name: int((whole.verdict == code).sum()) for name, code in EXCLUSION.items()},
    }
    runs.atomic_write_json(out / "local_map.json", result)
    if found:
        message = (f"foothold at local-map cell {result['best_rc']} (x, y = {best_xy[0]:.4f}, "
                   f"{best_xy[1]:.4f} m), Q = {result['best_q']:.4g}")
    else:
        excluded = ", ".join(f"{n} {counts[n]}" for n in EXCLUSION if n != "ok" and counts[n])
        message = f"no admissible foothold: every cell of the {LOCAL_MAP} x {LOCAL_MAP} local map is excluded ({excluded})"
    runs.atomic_write_json(out / "summary.json", {"found": found, "exit_code": 0 if found else NO_FOOTHOLD_EXIT,
                                                  "message": message})
    plots.local_map_assessment(heights, terrain.cell, local.q[0], local.verdict[0], local.best_rc[0],
                               out / "local_map_assessment.png")
    return local


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(array))
    return buf.getvalue()


def walk_map_report(scorer: Scorer, terrain, *, margin: float = 0.25) -> dict:
    """What the scorer sees on a straight walk across ``terrain`` (along +x through its centre,
    the flat-terrain gait's expected footholds, no physics): over the local maps of every
    swinging leg, the share of cells that are unknown (outside the learned bounds or far from
    every pf point), how often the chosen cell is the map's centre (distance dominating the
    choice, k = ``scorer.config.k``), and the spread of P and of k K4 over a map's admissible
    cells."""
    import jax
    import jax.numpy as jnp

    from foothold import gait, walk

    prepared = walk.prepare_terrain(terrain)
    config = gait.GaitConfig()
    x0, x1, _, _ = terrain.extent
    n_steps = int((x1 - x0 - 2 * margin) / config.step_length)
    if n_steps < 3:
        raise ScorerFormatError(f"the terrain is too short for a walk with {margin} m margins")
    cmds = gait.straight_commands(n_steps, config)
    poses = gait.planned_poses([x0 + margin, terrain.center[1], 0.0], cmds)
    centres = jnp.asarray(prepared.centres)
    meta = (prepared.origin, prepared.cell)
    n = LOCAL_MAP

    def one(k):
        pose1, pose2 = jnp.asarray(poses)[k + 1], jnp.asarray(poses)[k + 2]
        maps = walk.local_maps(centres, meta, pose1, pose2, gait.expected_footholds(pose1, jnp.asarray(cmds[0])))
        ground = walk._centre_at(centres, maps.centre_rc) - walk.robot.FOOT_RADIUS
        admissible = maps.admissible(pose1, pose2, jnp.mean(ground) + config.height)
        return maps.K123, maps.k4, admissible, gait.swinging(k)

    K, k4, admissible, swing = jax.jit(jax.vmap(one))(jnp.arange(n_steps - 1))
    K, admissible = np.asarray(K)[np.asarray(swing)], np.asarray(admissible)[np.asarray(swing)]
    a = scorer.select(K, np.asarray(k4[0]), admissible)
    unknown = a.verdict == EXCLUSION["unknown"]
    reachable = a.verdict != EXCLUSION["unreachable"]
    p = a.q - scorer.config.k * np.asarray(k4[0])  # the support part of Q
    ok = a.verdict == EXCLUSION["ok"]
    spread_p = [np.ptp(p[i][ok[i]]) for i in range(len(p)) if ok[i].sum() > 1]
    spread_k4 = [np.ptp((scorer.config.k * np.asarray(k4[0]))[ok[i]]) for i in range(len(p)) if ok[i].sum() > 1]
    centre = (a.best_rc[:, 0] == n // 2) & (a.best_rc[:, 1] == n // 2) & a.found
    return {
        "maps": int(len(a.q)), "steps": n_steps, "k": scorer.config.k,
        "unknown_fraction": float(unknown.mean()),
        "unknown_fraction_of_reachable": float(unknown.sum() / max(reachable.sum(), 1)),
        "no_admissible_cell": int((~a.found).sum()),
        "chosen_centre_fraction": float(centre.sum() / max(a.found.sum(), 1)),
        "median_spread_p": float(np.median(spread_p)) if spread_p else None,
        "median_spread_k_k4": float(np.median(spread_k4)) if spread_k4 else None,
        "min_p_admissible": float(p[ok].min()) if ok.any() else None,
    }


def terrain_unknown_fraction(scorer: Scorer, terrain, f=(-0.04, 0.0, 0.0)) -> dict:
    """Whole-terrain verdicts (every cell judged as a nominal foothold, K4 = 0): the share of
    unknown cells and the lowest P of an admissible one."""
    from foothold import features

    surface = np.asarray(scorer.heights_for_features(terrain.z, terrain.cell))
    K = np.stack([np.asarray(m) for m in features.feature_maps(surface, terrain.cell, np.asarray(f))], axis=-1)
    a = scorer.select(K[None], np.zeros(terrain.z.shape))
    ok = a.verdict[0] == EXCLUSION["ok"]
    return {"unknown_fraction": float(np.mean(a.verdict[0] == EXCLUSION["unknown"])),
            "weak_fraction": float(np.mean(a.verdict[0] == EXCLUSION["weak"])),
            "min_p_admissible": float(a.q[0][ok].min()) if ok.any() else None,
            "negative_p_admissible": int((a.q[0][ok] < 0).sum())}
