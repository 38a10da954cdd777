"""Sliding at the contact (foothold.contact): a rolled sphere does not slide, a dragged one slides
by the drag, in MuJoCo C and in MJX-JAX; the robot's contact sensors are laid out as expected."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from foothold import contact, robot, sim

ROLL_SLIDE_MAX = 0.01  # sliding over the rolled distance
DRAG_REL_TOL = 0.05  # sliding against the dragged distance
ENGINE_AGREEMENT = 0.05  # MJX against MuJoCo C, relative, on the same scene

_FOOT = (f'friction="1 0.005 0.0001" solref="0.005 1" solimp="0.95 0.99 0.001" '
         f'contype="0" conaffinity="1" condim="3"')


def _scene(joints: str, extra: str = "") -> mujoco.MjModel:
    """A flat height field and one sphere foot (named like the robot's LF foot, with the same
    sensors as mjcf/ragno.xml) on the given joints."""
    r = robot.FOOT_RADIUS
    xml = f"""<mujoco><option timestep="0.002" cone="pyramidal" impratio="10"/>
      <asset><hfield name="t" nrow="81" ncol="81" size="0.2 0.2 0.05 0.01"/></asset>
      <worldbody>
        <geom name="terrain" type="hfield" hfield="t" contype="1" conaffinity="0" condim="3"
              friction="1 0.005 0.0001" solref="0.005 1" solimp="0.95 0.99 0.001"/>
        <body name="LF_tibia" pos="0 0 {r}">{joints}
          <geom name="LF_foot" type="sphere" size="{r}" mass="1.0" {_FOOT}/>
          <site name="foot_LF"/>
        </body>
      </worldbody>{extra}
      <sensor>
        <framelinvel name="foot_LF_vel" objtype="site" objname="foot_LF"/>
        <frameangvel name="foot_LF_angvel" objtype="site" objname="foot_LF"/>
        <framepos name="foot_LF" objtype="site" objname="foot_LF"/>
        <contact name="foot_LF_contact" geom1="LF_foot" data="found normal" reduce="mindist" num="1"/>
      </sensor></mujoco>"""
    return mujoco.MjModel.from_xml_string(xml)


DRAG_SPEED = 0.1  # m/s


def _rolling_scene():
    model = _scene("<freejoint/>")
    data = mujoco.MjData(model)
    data.qvel[0] = 0.1  # m/s along +x, turning about +y at v / r: rolling without sliding
    data.qvel[4] = 0.1 / robot.FOOT_RADIUS
    return model, data


def _dragging_scene():
    """The sphere on an x slide (a stiff position servo whose target moves at DRAG_SPEED) and a
    z slide (pressed down by its weight), no rotation: it must slide by as much as it travels."""
    joints = ('<joint name="x" type="slide" axis="1 0 0"/>'
              '<joint name="z" type="slide" axis="0 0 1"/>')
    model = _scene(joints, '<actuator><position joint="x" kp="20000" kv="400"/></actuator>')
    return model, mujoco.MjData(model)


def _ctrl(model, n_steps):
    """(n_steps, nu) servo targets: the drag ramp (nothing for the rolling scene)."""
    t = model.opt.timestep * np.arange(1, n_steps + 1)
    return (DRAG_SPEED * t)[:, None] if model.nu else np.zeros((n_steps, 0))


def _c_sliding(model, data, n_steps):
    """Sliding vector and path length (m) over the run, and the centre's travel, from the C
    sensors through foothold.contact."""
    layout = contact.c_sensor_layout(model, legs=("LF",))
    mujoco.mj_forward(model, data)
    start = data.site_xpos[0].copy()
    sensordata = []
    for u in _ctrl(model, n_steps):
        data.ctrl[:] = u
        mujoco.mj_step(model, data)
        sensordata.append(data.sensordata.copy())
    v = contact.c_slip_velocity(np.array(sensordata)[None], layout, model.opt.timestep)[0][0, :, 0]
    dt = model.opt.timestep
    return v.sum(axis=0) * dt, np.linalg.norm(v, axis=-1).sum() * dt, data.site_xpos[0] - start


def _mjx_sliding(model, data, n_steps):
    """The same from MJX-JAX's Data inside a jitted scan (foothold's sphere-hfield collider)."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from foothold import mjx_collision

    mujoco.mj_forward(model, data)
    mx = mjx.put_model(model)
    with mjx_collision.use(2, "surface"):
        slots = jnp.asarray(contact.mjx_contact_slots(model, mx, legs=("LF",)))
    body = jnp.asarray([model.body("LF_tibia").id])
    site = jnp.asarray([model.site("foot_LF").id])
    dt = model.opt.timestep
    hold = contact.hold_steps(dt)

    def step(carry, u):
        d, slide, path, held = carry
        d = mjx.step(mx, d.replace(ctrl=u))
        vel, omega, found, normal = contact.mjx_foot_contacts(mx, d, slots, body, site)
        held, touching, normal = contact.hold_contacts(held, found, normal, hold)
        v = contact.slip_velocity(contact.FootContacts(vel, omega, normal, touching))[0]
        return (d, slide + v * dt, path + jnp.linalg.norm(v) * dt, held), None

    ctrl = jnp.asarray(_ctrl(model, n_steps), jnp.float32)
    with mjx_collision.use(2, "surface"):  # traced with foothold's sphere-hfield collider
        d0 = mjx.make_data(mx).replace(qpos=jnp.asarray(data.qpos, jnp.float32),
                                       qvel=jnp.asarray(data.qvel, jnp.float32))
        carry0 = (d0, jnp.zeros(3), jnp.float32(0.0), contact.initial_hold(1))
        d, slide, path, _ = jax.jit(lambda c: jax.lax.scan(step, c, ctrl)[0])(carry0)
    return np.asarray(slide), float(path), np.asarray(d.site_xpos[0]) - data.site_xpos[0]


def test_a_rolled_sphere_does_not_slide():
    model, data = _rolling_scene()
    slide, path, travel = _c_sliding(model, data, 150)
    rolled = np.linalg.norm(travel[:2])
    assert rolled > 0.02  # it rolled 2-3 cm ...
    assert path < ROLL_SLIDE_MAX * rolled  # ... while its contact hardly slid
    # the displacement of the centre, the old measure, reads the whole roll as slippage
    assert np.linalg.norm(travel) > 50 * path


def test_a_dragged_sphere_slides_by_the_drag():
    model, data = _dragging_scene()
    slide, path, travel = _c_sliding(model, data, 250)
    assert travel[0] == pytest.approx(DRAG_SPEED * 0.5, rel=0.1)
    assert np.linalg.norm(slide) == pytest.approx(travel[0], rel=DRAG_REL_TOL)
    assert slide[0] > 0 and path == pytest.approx(travel[0], rel=DRAG_REL_TOL)


def test_mjx_measures_the_same_sliding_as_mujoco_c():
    model, data = _dragging_scene()
    _, c_path, _ = _c_sliding(model, data, 100)
    model, data = _dragging_scene()
    _, m_path, _ = _mjx_sliding(model, data, 100)
    assert m_path == pytest.approx(c_path, rel=ENGINE_AGREEMENT)
    model, data = _rolling_scene()
    _, roll_path, travel = _mjx_sliding(model, data, 100)
    assert roll_path < ROLL_SLIDE_MAX * np.linalg.norm(travel[:2])


def test_the_robot_carries_the_foot_sensors():
    """mjcf/ragno.xml carries the sensors foothold.contact reads for MuJoCo C; standing on flat
    ground every foot has a contact whose normal (turned to point at the foot) is +z."""
    import copy

    from foothold import trials

    model = copy.copy(trials.world_model(trials.TrialConfig()))
    model.hfield_data[:] = sim.hfield_batch(np.zeros((1,) + trials.WORLD_SHAPE, np.float32))[0]
    layout = contact.c_sensor_layout(model)
    assert {k: v.shape for k, v in layout.items()} == {
        "pos": (6, 3), "vel": (6, 3), "angvel": (6, 3), "found": (6,), "normal": (6, 3)}
    data = mujoco.MjData(model)
    data.qpos[:] = model.key("stand").qpos
    data.qpos[2] -= 0.0005  # feet 0.5 mm into the ground
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.sensordata[layout["pos"]], data.site_xpos[sim.foot_site_ids(model)])
    assert np.all(data.sensordata[layout["found"]] >= 1)
    np.testing.assert_allclose(-data.sensordata[layout["normal"]], np.tile([0, 0, 1.0], (6, 1)), atol=1e-6)


def test_c_slip_velocity_of_a_world_does_not_depend_on_its_batch():
    """One world alone gives the bytes it gives inside a batch (XLA:CPU compiles a batch of one
    to other round-off, so a single world runs as a pair), and so does the hold's carry."""
    import jax

    from foothold import trials

    model = trials.world_model(trials.TrialConfig(backend="c"))
    layout = contact.c_sensor_layout(model)
    rng = np.random.default_rng(3)
    sensordata = rng.normal(0.0, 0.05, (5, 300, model.nsensordata))
    sensordata[..., layout["found"]] = rng.random((5, 300, 6)) < 0.8
    whole, held = contact.c_slip_velocity(sensordata, layout, model.opt.timestep)
    for w in range(5):
        alone, held_alone = contact.c_slip_velocity(sensordata[w:w + 1], layout, model.opt.timestep)
        assert np.array_equal(alone, whole[w:w + 1]), w
        for a, b in zip(jax.tree_util.tree_leaves(held_alone), jax.tree_util.tree_leaves(held)):
            assert np.array_equal(np.asarray(a), np.asarray(b)[w:w + 1]), w
        again, _ = contact.c_slip_velocity(sensordata[w:w + 1], layout, model.opt.timestep, held_alone)
        both, _ = contact.c_slip_velocity(sensordata, layout, model.opt.timestep, held)
        assert np.array_equal(again, both[w:w + 1]), w
