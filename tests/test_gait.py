"""Tripod gait geometry (foothold.gait): poses, commands, expected footholds, swing, IK, levelling."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from foothold import gait, robot


def test_pose_frames_are_inverse(rng):
    pose = jnp.asarray([0.3, -0.2, 0.7])
    xy = jnp.asarray(rng.normal(size=(6, 2)))
    np.testing.assert_allclose(gait.to_trunk(pose, gait.to_world(pose, xy)), xy, atol=1e-6)
    # composing a forward step with the pose's heading moves along that heading
    moved = gait.compose(pose, jnp.asarray([0.02, 0.0, 0.1]))
    np.testing.assert_allclose(moved, [0.3 + 0.02 * np.cos(0.7), -0.2 + 0.02 * np.sin(0.7), 0.8], atol=1e-7)


def test_quaternion_angles():
    yaw, roll = 0.4, 0.1
    q = np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])
    assert float(gait.yaw_of(jnp.asarray(q))) == pytest.approx(yaw, abs=1e-6)
    qr = jnp.asarray([np.cos(roll / 2), np.sin(roll / 2), 0, 0])
    np.testing.assert_allclose(gait.roll_pitch_of(qr), [roll, 0.0], atol=1e-6)


def test_square_path_turns_four_times_and_closes():
    config = gait.GaitConfig(step_length=0.02)
    cmds = gait.square_commands(255, config)
    assert np.sum(cmds[:, 2]) == pytest.approx(5 * np.pi / 2)  # left at the side's middle, then 4 corners
    poses = gait.planned_poses(np.zeros(3), cmds)
    # it ends back on the first side's middle, facing the way it first turned
    np.testing.assert_allclose(poses[-1, :2], [0.5, 0.0], atol=1e-6)
    assert set(np.round(cmds[:, 0], 6)) == {0.0, 0.02} and np.all((cmds[:, 0] == 0) | (cmds[:, 2] == 0))
    with pytest.raises(gait.GaitError):
        gait.commands("zigzag", 10, config)
    with pytest.raises(gait.GaitError):
        gait.GaitConfig(height=0.2)


def test_expected_footholds_are_half_a_stance_ahead():
    pose = jnp.zeros(3)
    step = jnp.asarray([0.02, 0.0, 0.0])
    np.testing.assert_allclose(gait.expected_footholds(pose, step), robot.NOMINAL_XY + [0.01, 0.0], atol=1e-7)
    legs = np.asarray(gait.swinging(0))
    assert legs.sum() == 3 and np.array_equal(np.asarray(gait.swinging(1)), ~legs)
    assert set(np.flatnonzero(legs)) in ({*robot.TRIPODS[0]}, {*robot.TRIPODS[1]})


def test_swing_rises_to_its_peak_and_lands_on_target():
    start, end = jnp.asarray([[0.0, 0.0, 0.01]]), jnp.asarray([[0.04, 0.0, 0.02]])
    peak = jnp.asarray([0.05])
    np.testing.assert_allclose(gait.swing_point(start, end, peak, 0.0), start, atol=1e-7)
    np.testing.assert_allclose(gait.swing_point(start, end, peak, 1.0), end, atol=1e-7)
    mid = gait.swing_point(start, end, peak, 0.5)
    assert float(mid[0, 2]) == pytest.approx(0.05) and float(mid[0, 0]) == pytest.approx(0.02)


def test_leg_targets_reproduce_the_stand_pose():
    height = robot.STAND_HEIGHT
    feet = jnp.asarray(np.concatenate([robot.NOMINAL_XY, np.full((6, 1), robot.FOOT_RADIUS)], axis=1))
    q, ok = gait.leg_targets(feet, jnp.asarray([0.0, 0.0, height]), 0.0, jnp.zeros(2))
    assert bool(jnp.all(ok))
    np.testing.assert_allclose(q, robot.stand_pose(height), atol=1e-5)
    # a tilted trunk frame moves the feet's targets the other way: the legs push back to level
    q_tilt, _ = gait.leg_targets(feet, jnp.asarray([0.0, 0.0, height]), 0.0, jnp.asarray([0.1, 0.0]))
    assert not np.allclose(q_tilt, q)


def test_levelling_is_proportional_and_integral():
    config = gait.GaitConfig(tilt_kp=0.5, tilt_ki=2.0)
    tilt, correction = gait.tilt_correction(gait.Tilt(jnp.zeros(2)), jnp.asarray([0.02, -0.01]), 0.01, config)
    np.testing.assert_allclose(correction, -(0.5 * np.array([0.02, -0.01]) + 2.0 * 0.01 * np.array([0.02, -0.01])),
                               rtol=1e-6)
    _, big = gait.tilt_correction(tilt, jnp.asarray([1.0, 1.0]), 0.01, config)
    assert np.all(np.abs(np.asarray(big)) <= config.tilt_limit + 1e-7)
