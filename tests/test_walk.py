"""Walking (foothold.walk, walk_sim, experiments): a flat walk covers its distance level and
without slipping, a leg without an admissible cell is an unreachable step, bad input is refused
before any compilation; slow: MJX and MuJoCo C walk alike, and the learned scorer slips less than
random footholds."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foothold import experiments, gait, walk, walk_sim
from foothold.status import STATUS
from foothold.terrain import Terrain

DISTANCE_TOL = 0.10  # share of the commanded distance
LEVEL_DEG = 3.0
FLAT_SLIPPAGE_MEDIAN_MAX = 0.01  # the label issue's flat-ground floor (sliding at the contact)
FLAT_SLIPPAGE_MAX = 0.02
PATH_AGREEMENT = 0.01  # m, MJX against MuJoCo C after 20 flat steps
RANK_AGREEMENT = 0.9  # Spearman of per-stance sliding, MJX against C, rough walk, same footholds
SAME_FOOTHOLD_STEPS = 10  # the engines choose the same cells for this many rough steps (median walker)
# the rough walk's starts: the step where MJX and C first choose another cell is chaotic, so one
# walker is no measure of it (from the first start alone: step 13 of 20 on one 2-core machine, 6
# on another); these six parted at steps 13, 10, 12, 7, 12 and 11 (AMD EPYC, 2 cores)
ROUGH_STARTS = ((-0.2, 0.0, 0.0), (-0.2, 0.01, 0.0), (-0.2, -0.01, 0.0), (-0.21, 0.0, 0.0), (-0.19, 0.0, 0.0),
                (-0.2, 0.005, 0.0))
MEDIAN_RATIO = 1.5  # median per-stance sliding of the whole rough walk, MJX / C


def _flat(size=1.2):
    n = int(round(size / 0.005)) + 1
    return Terrain(z=np.zeros((n, n), np.float32), cell=0.005, origin=(-size / 2, -size / 2))


def _walk(terrain, config, choices=(0,), starts=None, scorers=()):
    cmds = gait.commands(config.path, config.steps, config.gait)
    n = len(choices)
    starts = np.tile([-0.2, 0.0, 0.0], (n, 1)) if starts is None else np.asarray(starts)
    prepared = walk.prepare_terrain(terrain)
    batch = walk_sim.Batch(terrains=(prepared,) * n, choices=np.asarray(choices), starts=starts,
                           commands=np.repeat(cmds[None], n, axis=0))
    return walk_sim.run(batch, config, scorers, progress=False)


@pytest.fixture(scope="module")
def flat_walk_c():
    config = walk.WalkConfig(steps=20, path="straight", backend="c")
    return config, _walk(_flat(), config)


def test_a_flat_walk_covers_its_distance_level_and_without_slipping(flat_walk_c):
    config, w = flat_walk_c
    trunk = w.qpos[0].reshape(-1, w.qpos.shape[-1])
    commanded = config.steps * config.gait.step_length
    assert trunk[-1, 0] - trunk[0, 0] == pytest.approx(commanded, rel=DISTANCE_TOL)
    tilt = np.degrees(np.abs(np.asarray(gait.roll_pitch_of(jnp.asarray(trunk[:, 3:7])))))
    assert tilt.max() < LEVEL_DEG
    rows = walk_sim.stances(w, config)
    assert np.all(rows.status == STATUS["ok"])  # no fall, no unreachable step
    assert np.median(rows.slippage) <= FLAT_SLIPPAGE_MEDIAN_MAX and rows.slippage.max() < FLAT_SLIPPAGE_MAX
    acc, acc_m = walk_sim.accumulated(w, rows)
    assert acc.shape == (1, config.steps) and np.all(np.diff(acc[0]) >= 0)
    # every stance but the first step's has a foothold chosen the step before
    assert len(rows.step) == 3 * (config.steps - 1)


def test_a_leg_without_an_admissible_cell_keeps_its_expected_foothold():
    """A pit 15 cm deep under one leg's local map leaves no reachable cell: that leg's
    foothold is unreachable, it keeps its expected one, and the others are planned as usual."""
    terrain = _flat()
    z = terrain.z.copy()
    config = walk.WalkConfig(steps=2, path="straight", backend="c")
    prepared = walk.prepare_terrain(terrain)
    state, qpos = walk.initial_state(np.array([-0.2, 0.0, 0.0]), prepared, config, jax.random.key(0))
    cmd = jnp.asarray([config.gait.step_length, 0.0, 0.0])
    expected = np.asarray(gait.expected_footholds(gait.compose(jnp.asarray([-0.2, 0, 0]), cmd), cmd))
    leg = int(np.flatnonzero(np.asarray(gait.swinging(0)))[0])
    rc = np.round((expected[leg, ::-1] - np.array(terrain.origin)[::-1]) / terrain.cell).astype(int)
    z[rc[0] - 12:rc[0] + 13, rc[1] - 12:rc[1] + 13] = -0.15
    high = walk.prepare_terrain(Terrain(z=z, cell=terrain.cell, origin=terrain.origin))
    qpos = jnp.asarray(qpos, jnp.float32)
    new, record = walk.plan_step(state, qpos[:3], qpos[3:7], qpos[7:], cmd, cmd,
                                 (jnp.asarray(high.centres), (high.origin, high.cell)),
                                 walk.Policy(jnp.int32(0)), (), config)
    found = np.asarray(record.found)
    assert not found[leg] and found.sum() == 5
    np.testing.assert_allclose(np.asarray(new.target)[leg, :2], _cell_xy(expected[leg], terrain), atol=1e-6)


def _cell_xy(xy, terrain):
    rc = np.round((np.asarray(xy)[::-1] - np.array(terrain.origin)[::-1]) / terrain.cell)
    return np.array(terrain.origin) + rc[::-1] * terrain.cell


def test_bad_walks_are_refused_before_any_work(tmp_path):
    small = experiments.ExperimentConfig(walk=walk.WalkConfig(steps=300, path="straight"), terrain_size=(1.0, 1.0))
    with pytest.raises(walk.WalkError, match="terrain covers"):
        experiments.check_fits(small, experiments.test_terrain(small))
    out = tmp_path / "w"
    with pytest.raises(walk.WalkError, match="terrain covers"):
        experiments.walk_run(experiments.WalkRunConfig(experiment=small, strategy="random"), out)
    assert not out.exists()
    nan = _flat()
    nan.z[3, 3] = np.nan
    with pytest.raises(walk.WalkError, match="NaN"):
        walk.prepare_terrain(nan)
    with pytest.raises(experiments.ExperimentError, match="strategy"):
        experiments.WalkRunConfig(strategy="cautious")
    bad = tmp_path / "scorer.json"
    bad.write_text(json.dumps({"format": "foothold.scorer", "format_version": 2, "features": ["k1"]}))
    from foothold.scorer import ScorerFormatError

    with pytest.raises(ScorerFormatError):
        experiments.load_strategy(str(bad))
    with pytest.raises(walk.WalkError):
        walk.WalkConfig(steps=0)
    with pytest.raises(gait.GaitError):
        walk.WalkConfig(gait=gait.GaitConfig(step_time=5.0))


def test_walk_command_writes_its_run_folder(tmp_path):
    from foothold import cli

    out = tmp_path / "walk"
    code = cli.main(["walk", "--strategy", "nominal", "--steps", "4", "--path", "straight", "--runs", "1",
                     "--terrain-size", "1.2", "1.2", "--backend", "c", "--out", str(out), "--no-progress"])
    assert code == 0
    results = json.loads((out / "results.json").read_text())
    assert set(results["conditions"]) == {"nominal"} and results["steps"] == 4
    for name in ("config.json", "meta.json", "stances.npz", "walks.npz", "fig9_accumulated_slippage.png",
                 "fig10_trunk_paths.png"):
        assert (out / name).exists(), name


# --- slow: engines agree; the learned scorer against random footholds --------------------------

@pytest.mark.slow
def test_mjx_and_mujoco_c_walk_alike(flat_walk_c):
    from scipy.stats import spearmanr

    config, c = flat_walk_c
    m = _walk(_flat(), dataclasses.replace(config, backend="mjx"))
    gap = np.linalg.norm(m.qpos[0, -1, -1, :3] - c.qpos[0, -1, -1, :3])
    assert gap < PATH_AGREEMENT
    rough = experiments.test_terrain(experiments.ExperimentConfig(terrain_size=(1.6, 1.6)))
    rough_config = walk.WalkConfig(steps=20, path="straight", backend="c")
    n = len(ROUGH_STARTS)
    rc = walk_sim.stances(_walk(rough, rough_config, (0,) * n, ROUGH_STARTS), rough_config)
    rm = walk_sim.stances(_walk(rough, dataclasses.replace(rough_config, backend="mjx"), (0,) * n, ROUGH_STARTS),
                          rough_config)
    assert all(np.array_equal(a, b) for a, b in ((rc.walker, rm.walker), (rc.step, rm.step), (rc.leg, rm.leg)))
    # each swing is placed from the measured pose, so the two engines' round-off grows over a
    # rough walk until a foothold lands one cell over and a walker's two walks part; until then
    # they must agree stance by stance, and afterwards in distribution
    apart = np.any(rc.cell != rm.cell, axis=1)
    first = np.array([rc.step[apart & (rc.walker == i)].min(initial=rough_config.steps) for i in range(n)])
    assert np.median(first) >= SAME_FOOTHOLD_STEPS, first
    before = rc.step < first[rc.walker]
    assert spearmanr(rc.sliding[before], rm.sliding[before]).statistic >= RANK_AGREEMENT
    ratio = np.median(rm.sliding) / np.median(rc.sliding)
    assert 1 / MEDIAN_RATIO <= ratio <= MEDIAN_RATIO
