"""Robot model (mjcf/ragno.xml) and foothold.robot: mass, size, sensors, contacts, FK/IK, servo."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from foothold import robot, sim

FK_IK_TOL = 1e-6  # m
SITE_TOL = 1e-6  # m, robot.leg_fk (float32) against MuJoCo (float64)


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_path(str(sim.MJCF_PATH))


@pytest.fixture(scope="module")
def stand(model):
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("stand").id)
    mujoco.mj_forward(model, data)
    return data


def test_mass_and_structure(model):
    assert abs(model.body_mass.sum() - 2.155) <= 0.01
    assert abs(robot.TOTAL_MASS - 2.155) < 1e-9
    hinges = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    assert len(hinges) == 18 and model.nu == 18
    np.testing.assert_allclose(model.actuator_forcerange, np.tile([-0.9, 0.9], (18, 1)))
    assert np.all(model.actuator_forcelimited)
    for leg in robot.LEGS:
        assert model.geom(f"{leg}_foot").type == mujoco.mjtGeom.mjGEOM_SPHERE
        model.site(f"foot_{leg}")
        model.sensor(f"foot_{leg}")
    for name in ("trunk_quat", "trunk_gyro", "trunk_accel"):
        model.sensor(name)
    assert model.site_bodyid[model.site("imu").id] == model.body("trunk").id
    assert model.opt.timestep == pytest.approx(0.002)


def test_stand_keyframe_footprint_and_clearance(model, stand):
    clearance = stand.qpos[2] - robot.TRUNK_HALF[2]  # flat ground at z = 0
    assert 0.015 <= clearance <= 0.070
    feet = np.array([stand.site_xpos[model.site(f"foot_{leg}").id] for leg in robot.LEGS])
    np.testing.assert_allclose(feet[:, 2], robot.FOOT_RADIUS, atol=1e-6)  # feet on the ground
    # legs (joint axes and feet, plus link/foot radius) and trunk box inside a 30 x 30 cm box,
    # which fits the paper's 33 x 30 cm either way round
    points = np.vstack([stand.xpos[1:], feet])[:, :2]
    extent = np.abs(points).max(axis=0) + max(robot.FOOT_RADIUS, 0.006)
    assert np.all(extent <= 0.15)
    assert robot.TRUNK_HALF[0] <= 0.15 and robot.TRUNK_HALF[1] <= 0.15
    np.testing.assert_allclose(stand.qpos[7:], robot.stand_pose(), atol=1e-7)


def test_only_feet_collide_with_terrain():
    model = sim.build_model((11, 11), 0.005, (-0.025, -0.025))
    terrain = model.geom("terrain").id
    feet = {model.geom(f"{leg}_foot").id for leg in robot.LEGS}
    for a in range(model.ngeom):
        for b in range(a + 1, model.ngeom):
            collide = bool(model.geom_contype[a] & model.geom_conaffinity[b]) or bool(
                model.geom_contype[b] & model.geom_conaffinity[a])
            expected = (a == terrain and b in feet) or (b == terrain and a in feet)
            assert collide == expected, (model.geom(a).name, model.geom(b).name)


def _joint_samples(n, rng):
    lo, hi = robot.JOINT_RANGE[:, 0], robot.JOINT_RANGE[:, 1]
    return rng.uniform(lo, hi, (n, 6, 3))


def test_fk_matches_mujoco_sites(model, rng):
    data = mujoco.MjData(model)
    for q in _joint_samples(20, rng):
        data.qpos[:7] = [0, 0, 0, 1, 0, 0, 0]  # trunk frame = world frame
        data.qpos[7:] = q.reshape(-1)
        mujoco.mj_kinematics(model, data)
        sites = np.array([data.site_xpos[model.site(f"foot_{leg}").id] for leg in robot.LEGS])
        np.testing.assert_allclose(robot.leg_fk(np.arange(6), q), sites, atol=SITE_TOL)


@settings(deadline=None, max_examples=60)
@given(leg=st.integers(0, 5),
       u=st.tuples(*[st.floats(0.0, 1.0) for _ in range(3)]))
def test_fk_of_ik_is_identity_over_the_workspace(leg, u):
    lo, hi = robot.JOINT_RANGE[:, 0], robot.JOINT_RANGE[:, 1]
    q = lo + np.asarray(u) * (hi - lo)
    p = np.asarray(robot.leg_fk(leg, q))
    # signed reach in the leg plane: a foot behind the coxa axis (radial <= 0) is the same point
    # as another yaw's, and near the axis yaw is undefined; neither is a usable workspace
    radial = robot.COXA + robot.FEMUR * np.cos(q[1]) + robot.TIBIA * np.cos(q[1] + q[2])
    if radial < 0.01:
        return
    q_ik, ok = robot.leg_ik(leg, p)
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(robot.leg_fk(leg, q_ik)), p, atol=FK_IK_TOL)


def test_ik_flags_unreachable_points():
    far = robot.MOUNTS[0] + np.array([0.3, 0.3, 0.0])  # beyond the 19 cm leg
    above = robot.nominal_footholds()[0] + np.array([0.0, 0.0, 0.12])  # needs femur above range
    q, ok = robot.leg_ik(np.array([0, 0]), np.stack([far, above]))
    assert not np.any(np.asarray(ok))
    assert np.all(np.asarray(q) >= robot.JOINT_RANGE[:, 0] - 1e-7)
    assert np.all(np.asarray(q) <= robot.JOINT_RANGE[:, 1] + 1e-7)
    _, ok = robot.leg_ik(np.arange(6), robot.nominal_footholds())
    assert np.all(np.asarray(ok))


def test_reachable_mask_ground_points():
    ground = np.concatenate([robot.NOMINAL_XY, np.zeros((6, 1))], axis=1)  # flat ground z = 0
    trunk = np.array([0.0, 0.0, robot.STAND_HEIGHT])
    assert np.all(np.asarray(robot.reachable_mask(np.arange(6), trunk, 0.0, ground)))
    # a trunk turned by 90 deg no longer reaches the same world points with the same legs
    turned = np.asarray(robot.reachable_mask(np.arange(6), trunk, np.pi / 2, ground))
    assert not np.all(turned)


def test_rate_limit_caps_speed_and_reaches_target():
    dt, vmax = 0.002, robot.SERVO_SPEED
    q0 = np.zeros(3)
    targets = np.tile([1.0, -0.5, 0.001], (400, 1))
    out = np.asarray(robot.rate_limit(targets, q0, dt))
    steps = np.diff(np.vstack([q0, out]), axis=0)
    assert np.all(np.abs(steps) <= vmax * dt + 1e-6)
    np.testing.assert_allclose(out[-1], targets[-1], atol=1e-6)
    assert out[0, 2] == pytest.approx(0.001)  # small moves pass through unchanged
    batched = np.asarray(robot.rate_limit(np.stack([targets, -targets]), np.zeros((2, 3)), dt))
    np.testing.assert_allclose(batched[0], out)
    np.testing.assert_allclose(batched[1], -out)
