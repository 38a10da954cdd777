"""The corrected MJX sphere-height-field collider against MuJoCo C (foothold.mjx_collision)."""

import contextlib
import importlib.metadata

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from mujoco.mjx._src import collision_driver, smooth
from mujoco.mjx._src.types import GeomType

from foothold import mjx_collision

RADIUS = 0.008
KEY = (GeomType.HFIELD, GeomType.SPHERE)


def _hfield_scene(heights: np.ndarray, size, sphere_pos) -> mujoco.MjModel:
    """A 21 x 21 hfield over +-size[0], +-size[1] (cells of size / 10), elevation size[2],
    with ``heights`` (21, 21), rows along y, and a free sphere of RADIUS at ``sphere_pos``."""
    xml = f"""<mujoco><asset><hfield name="h" nrow="21" ncol="21" size="{size[0]} {size[1]} {size[2]} 0.01"/>
    </asset><worldbody><geom type="hfield" hfield="h"/>
    <body pos="{sphere_pos[0]} {sphere_pos[1]} {sphere_pos[2]}"><freejoint/><geom type="sphere" size="{RADIUS}"/></body>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    model.hfield_data[:] = np.asarray(heights, np.float32).ravel()
    return model


def _scene(sphere_x: float, wall_side: int) -> mujoco.MjModel:
    """21 x 21 hfield over +-5 cm (5 mm cells), a 4 cm step rising between the vertices at
    |x| = 2.5 and 3.0 cm on one side of the hfield's centre, and a free sphere beside the wall."""
    x = np.linspace(-0.05, 0.05, 21)
    step = (x >= 0.0299) if wall_side > 0 else (x <= -0.0299)
    return _hfield_scene(np.broadcast_to(step, (21, 21)), (0.05, 0.05, 0.04), (sphere_x, 0.001, 0.0095))


def _c_contacts(model):
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return np.array([c.dist for c in data.contact]), np.array([c.frame[:3] for c in data.contact])


def _mjx_contacts(model, contacts: int | None = None):
    mx = mjx.put_model(model)
    contacts_per_foot = contacts

    @jax.jit
    def contacts(m):
        scope = (mjx_collision.use(contacts_per_foot) if contacts_per_foot is not None
                 else contextlib.nullcontext())
        with scope:
            d = smooth.kinematics(m, mjx.make_data(m))
            return collision_driver.collision(m, d)._impl.contact

    con = contacts(mx)
    dist, frame = np.asarray(con.dist), np.asarray(con.frame)[:, 0]
    hit = dist < 0
    return dist[hit], frame[hit]


@pytest.fixture
def stock_collider(monkeypatch):
    """MJX's own sphere-hfield function, whatever an earlier test installed."""
    from mujoco.mjx._src import collision_convex

    monkeypatch.setitem(collision_driver._COLLISION_FUNC, KEY, collision_convex.hfield_sphere)


@pytest.fixture(params=["prisms", "surface"])
def fixed_collider(monkeypatch, request):
    """The corrected prism collider and the triangle ("surface") one, four contacts each."""
    monkeypatch.setitem(collision_driver._COLLISION_FUNC, KEY, mjx_collision._TABLES[request.param][4])


# sphere 3.8 mm into a wall facing -x at x > 0 (the case MJX 3.17 gets wrong), the mirror case
# at x < 0, and a graze (0.5 mm) that both get right
CASES = [(0.022, +1), (-0.022, -1), (0.0186, +1)]


@pytest.mark.parametrize("sphere_x, wall_side", CASES)
def test_fixed_collider_matches_mujoco_c_beside_a_steep_wall(fixed_collider, sphere_x, wall_side):
    model = _scene(sphere_x, wall_side)
    c_dist, c_normal = _c_contacts(model)
    m_dist, m_normal = _mjx_contacts(model)
    assert len(c_dist) and len(m_dist)
    assert -RADIUS < c_dist.min() < 0
    assert abs(m_dist.min() - c_dist.min()) < 2e-4  # depth within 0.2 mm
    deepest_c, deepest_m = c_normal[c_dist.argmin()], m_normal[m_dist.argmin()]
    assert deepest_c[0] * wall_side < -0.9  # pushes the sphere away from the wall
    assert deepest_m @ deepest_c > 0.95


def test_stock_mjx_shoots_the_sphere_into_a_wall_away_from_the_origin(stock_collider):
    """Documents the defect the module corrects: for the prism at x > 0, stock MJX 3.17 takes
    the sphere centre (in front of the wall) for inside the prism and reports 3.8 mm of
    penetration as 19.6 mm, more than the radius."""
    model = _scene(*CASES[0])
    c_dist, _ = _c_contacts(model)
    m_dist, _ = _mjx_contacts(model)
    assert c_dist.min() > -0.005
    assert m_dist.min() < -RADIUS


@pytest.mark.parametrize("sphere_x, wall_side", CASES[:2])
def test_two_contact_collider_keeps_the_deepest_contact(monkeypatch, sphere_x, wall_side):
    monkeypatch.setitem(collision_driver._COLLISION_FUNC, KEY, collision_driver._COLLISION_FUNC[KEY])
    model = _scene(sphere_x, wall_side)
    c_dist, c_normal = _c_contacts(model)
    m_dist, m_normal = _mjx_contacts(model, contacts=2)
    assert 1 <= len(m_dist) <= 2
    assert abs(m_dist.min() - c_dist.min()) < 2e-4
    assert m_normal[m_dist.argmin()] @ c_normal[c_dist.argmin()] > 0.95


def test_use_is_scoped_nests_and_is_guarded(monkeypatch):
    """``use`` routes the pair to the chosen collider inside its block only and puts back the
    entry it found (MJX's own, or an enclosing block's), also when the block raises."""
    from mujoco.mjx._src import collision_convex

    monkeypatch.setitem(collision_driver._COLLISION_FUNC, KEY, collision_convex.hfield_sphere)
    with mjx_collision.use() as fn:
        assert mjx_collision.active() and fn is mjx_collision.collider_function()
        with mjx_collision.use(2, "surface"):
            assert mjx_collision.active(2, "surface") and not mjx_collision.active()
        assert mjx_collision.active()
    assert collision_driver._COLLISION_FUNC[KEY] is collision_convex.hfield_sphere
    with pytest.raises(KeyError), mjx_collision.use(2, "surface"):
        raise KeyError("inside the block")
    assert collision_driver._COLLISION_FUNC[KEY] is collision_convex.hfield_sphere
    with pytest.raises(ValueError, match="contacts per foot"):
        mjx_collision.use(3).__enter__()
    with pytest.raises(ValueError, match="collider must be"):
        mjx_collision.use(4, "mesh").__enter__()
    assert collision_driver._COLLISION_FUNC[KEY] is collision_convex.hfield_sphere


def test_a_changed_mjx_is_refused_naming_what_changed(monkeypatch):
    """The collider checks the MJX release and the source of every private MJX function it
    relies on; a mismatch is refused with the names of what changed, before the table is touched."""
    mjx_collision.check_mjx()  # the installed MJX is the audited one
    assert mjx_collision.fingerprint() == mjx_collision.AUDITED_FINGERPRINT
    monkeypatch.setattr(mjx_collision, "_CHECKED", [])
    monkeypatch.setattr(mjx_collision, "AUDITED_MJX", "0.0.0")
    with pytest.raises(mjx_collision.MJXChangedError, match="corrects mujoco-mjx 0.0.0"):
        mjx_collision.check_mjx()
    monkeypatch.setattr(mjx_collision, "AUDITED_MJX", importlib.metadata.version("mujoco-mjx"))
    stale = dict(mjx_collision.AUDITED_FINGERPRINT, **{"collision_convex._sphere_convex": "0" * 16})
    monkeypatch.setattr(mjx_collision, "AUDITED_FINGERPRINT", stale)
    before = collision_driver._COLLISION_FUNC[KEY]
    with pytest.raises(mjx_collision.MJXChangedError, match=r"changed since the audit: collision_convex\._sphere_convex"):
        with mjx_collision.use(2, "surface"):
            pass
    assert collision_driver._COLLISION_FUNC[KEY] is before


def test_audited_mjx_is_the_pinned_release():
    """AUDITED_MJX is the mujoco-mjx version pyproject.toml pins, so a pin bump meets the audit."""
    import tomllib
    from pathlib import Path

    project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
    pins = [d.split("==")[1] for d in project["dependencies"] if d.split("==")[0].strip() == "mujoco-mjx"]
    assert pins == [mjx_collision.AUDITED_MJX]


def test_engine_tag_carries_the_collider_version():
    from foothold import sim

    assert sim.engine("mjx").endswith(f"foothold.mjx_collision/{mjx_collision.COLLIDER_VERSION}")
    assert sim.engine("c") == "mujoco-c"
    with pytest.raises(sim.BackendError):
        sim.engine("auto")


def test_closest_point_on_triangle_against_dense_sampling():
    """The branch-free Ericson routine of the surface collider: the distance it finds is the
    minimum over a dense barycentric sampling of the triangle (to the sampling's resolution),
    and its point lies on the triangle."""
    rng = np.random.default_rng(3)
    u, v = np.meshgrid(np.linspace(0, 1, 201), np.linspace(0, 1, 201))
    keep = u + v <= 1
    u, v = u[keep], v[keep]
    fn = jax.jit(jax.vmap(mjx_collision._closest_point_on_triangle))
    tri = rng.normal(size=(200, 3, 3))
    p = rng.normal(size=(200, 3)) * 2
    pt, inside = map(np.asarray, fn(p, tri[:, 0], tri[:, 1], tri[:, 2]))
    samples = tri[:, None, 0] + u[None, :, None] * (tri[:, None, 1] - tri[:, None, 0]) \
        + v[None, :, None] * (tri[:, None, 2] - tri[:, None, 0])
    brute = np.linalg.norm(samples - p[:, None], axis=-1).min(axis=1)
    found = np.linalg.norm(pt - p, axis=-1)
    edge = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=-1).max(axis=1)
    assert np.all(found <= brute + 1e-5)
    assert np.all(found >= brute - edge / 200 - 1e-5)
    assert inside.any() and (~inside).any()


def _surface_samples(heights, size, samples=61):
    """Dense points on a MuJoCo height field's triangulated surface (vertex (r, c) at
    x = c dx - size[0], y = r dy - size[1]; each cell split along its (c, r)-(c+1, r+1) diagonal,
    as MJX splits it), (N, 3)."""
    nrow, ncol = heights.shape
    xs = np.linspace(-size[0], size[0], ncol)
    ys = np.linspace(-size[1], size[1], nrow)
    vert = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None], heights * size[2]), axis=-1)
    p00, p10, p01, p11 = vert[:-1, :-1], vert[:-1, 1:], vert[1:, :-1], vert[1:, 1:]  # p<dc><dr>
    tris = np.concatenate([np.stack([p00, p11, p01], -2), np.stack([p00, p10, p11], -2)]).reshape(-1, 3, 3)
    u, v = np.meshgrid(np.linspace(0, 1, samples), np.linspace(0, 1, samples))
    keep = u + v <= 1
    pts = tris[:, None, 0] + u[keep][None, :, None] * (tris[:, None, 1] - tris[:, None, 0]) \
        + v[keep][None, :, None] * (tris[:, None, 2] - tris[:, None, 0])
    return pts.reshape(-1, 3)


def _height_over(pts, xy):
    """Surface height straight over or under ``xy`` (the nearest sample in x, y)."""
    return pts[np.linalg.norm(pts[:, :2] - xy, axis=1).argmin(), 2]


def _surface_signed_distance(pts, centre):
    """Brute force: signed distance from ``centre`` to the sampled surface ``pts``, negative
    where the centre lies under it. Returns (distance, nearest surface point)."""
    near = np.linalg.norm(pts - centre, axis=1).argmin()
    sign = -1.0 if centre[2] < _height_over(pts, centre[:2]) else 1.0
    return sign * np.linalg.norm(pts[near] - centre), pts[near]


def test_surface_collider_depth_is_the_signed_distance_to_the_surface(monkeypatch):
    """The triangle collider's deepest contact is radius minus the signed distance from the
    sphere centre to the height-field surface, on rough random terrain (slopes up to 2) and with
    centres above and under the surface; its normal points from the surface to the centre,
    or from the centre out to the nearest surface point where the centre is under it. Two
    contacts per foot, which always keep the deepest (MJX's four-point manifold can drop it for
    points up to 1 mm shallower)."""
    monkeypatch.setitem(collision_driver._COLLISION_FUNC, KEY, mjx_collision._TABLES["surface"][2])
    rng = np.random.default_rng(7)
    size = (0.05, 0.05, 0.01)
    checked = under = 0
    for _ in range(16):
        heights = rng.uniform(0, 1, (21, 21)).astype(np.float32)
        centre = np.array([*rng.uniform(-0.03, 0.03, 2), 0.0])
        pts = _surface_samples(heights, size)
        centre[2] = _height_over(pts, centre[:2]) + rng.uniform(-0.004, 0.006)
        model = _hfield_scene(heights, size, centre)
        signed, nearest = _surface_signed_distance(pts, centre)
        m_dist, m_normal = _mjx_contacts(model)
        if signed >= RADIUS:
            assert len(m_dist) == 0
            continue
        assert abs(m_dist.min() - (signed - RADIUS)) < 3e-4  # to the sampling's resolution
        outward = (centre - nearest) * np.sign(signed)
        assert m_normal[m_dist.argmin()] @ (outward / np.linalg.norm(outward)) > 0.9
        checked += 1
        under += signed < 0
    assert checked >= 12 and under >= 3


# --- the collider's output is versioned ------------------------------------------------------

GOLDEN_TOLERANCE = 1e-5  # m and unit-normal components: float32 round-off, far below any real change


def _golden_contacts(collider: str, contacts: int) -> dict:
    """Contacts of a sphere at 8 seeded positions over one seeded rough height field (steep
    cells included): the deepest first, non-contacts dropped, per position."""
    rng = np.random.default_rng(11)
    size = (0.05, 0.05, 0.02)
    model = _hfield_scene(rng.uniform(0, 1, (21, 21)), size, (0.0, 0.0, 0.0))
    mx = mjx.put_model(model)
    heights = model.hfield_data.reshape(21, 21) * size[2]
    xy = rng.uniform(-0.03, 0.03, (8, 2))
    cols = np.clip(np.round((xy[:, 0] + size[0]) / 0.005).astype(int), 0, 20)
    rows = np.clip(np.round((xy[:, 1] + size[1]) / 0.005).astype(int), 0, 20)
    z = heights[rows, cols] + rng.uniform(-0.002, 0.006, 8)
    qpos = np.concatenate([xy, z[:, None], np.tile([1.0, 0, 0, 0], (8, 1))], axis=1).astype(np.float32)

    @jax.jit
    def run(q):
        with mjx_collision.use(contacts, collider):
            def one(q):
                d = smooth.kinematics(mx, mjx.make_data(mx).replace(qpos=q))
                con = collision_driver.collision(mx, d)._impl.contact
                return con.dist, con.pos, con.frame[:, 0]
            return jax.vmap(one)(q)

    dist, pos, normal = (np.asarray(x, np.float64) for x in run(qpos))
    out = []
    for i in range(len(qpos)):
        hit = np.flatnonzero(dist[i] < 0)
        hit = hit[np.argsort(dist[i][hit], kind="stable")]
        out.append({"dist": dist[i][hit].tolist(), "pos": pos[i][hit].tolist(), "normal": normal[i][hit].tolist()})
    return out


def test_collider_output_matches_the_record_of_its_version():
    """The colliders' contacts on a fixed scene equal the record kept for COLLIDER_VERSION, so
    a change of their output cannot keep the engine tag of data made before it: changing the
    output means bumping COLLIDER_VERSION and recording the new output (FOOTHOLD_RECORD_COLLIDER=1
    writes tests/data/mjx_collider_v<version>.json)."""
    import json
    import os
    from pathlib import Path

    path = Path(__file__).parent / "data" / f"mjx_collider_v{mjx_collision.COLLIDER_VERSION}.json"
    found = {f"{name}{n}": _golden_contacts(name, n) for name in ("prisms", "surface") for n in (4, 2)}
    if os.environ.get("FOOTHOLD_RECORD_COLLIDER") == "1":
        path.parent.mkdir(exist_ok=True)
        path.write_text(json.dumps(found, indent=1) + "\n")
    assert path.exists(), f"no recorded output for COLLIDER_VERSION {mjx_collision.COLLIDER_VERSION}"
    recorded = json.loads(path.read_text())
    assert sorted(recorded) == sorted(found)
    touching = 0
    for key, cases in recorded.items():
        for i, (want, got) in enumerate(zip(cases, found[key], strict=True)):
            assert len(got["dist"]) == len(want["dist"]), (key, i)
            for field in ("dist", "pos", "normal"):
                np.testing.assert_allclose(got[field], want[field], atol=GOLDEN_TOLERANCE, err_msg=f"{key} {i} {field}")
            touching += bool(want["dist"])
    assert touching >= 12  # most positions touch the terrain, in every collider


# the kernel swaps of MJX's solver functions: (module, the solver function it swaps, a function
# of the fingerprint it audits)
KERNEL_SWAPS = [("mjx_linesearch", "_linesearch", "solver._LSPoint"),
                ("mjx_newton", "_update_gradient", "solver.Context")]


@pytest.mark.parametrize("module, name, audited", KERNEL_SWAPS)
def test_a_kernel_swap_is_in_force_in_its_thread_only_and_undone(module, name, audited):
    """``use`` swaps the solver's function in its block and thread only (others trace MJX's
    own: ``_in_force`` is None there), undoes it at the end and on an error, keeps MJX's own
    for ``"auto"`` off a GPU (the XLA form inside ``mjx_collision.xla_off_gpu``), and refuses
    an unknown form."""
    import importlib
    import threading

    from mujoco.mjx._src import solver

    from foothold import trials

    swap = importlib.import_module(f"foothold.{module}")
    model = trials.world_model(trials.TrialConfig(backend="mjx"))
    before, seen = getattr(solver, name), {}
    with swap.use(model, "xla"):
        assert getattr(solver, name) is getattr(swap, name)
        other = threading.Thread(target=lambda: seen.update(found=swap._in_force()))
        other.start()
        other.join()
        assert swap._in_force() is not None and seen == {"found": None}
    assert getattr(solver, name) is before and not swap._ACTIVE
    with pytest.raises(RuntimeError, match="inside"):
        with swap.use(model, "xla"):
            raise RuntimeError("inside")
    assert getattr(solver, name) is before
    with swap.use(model, "auto"):  # no GPU here: MJX's own
        assert getattr(solver, name) is before
    with mjx_collision.xla_off_gpu():  # ... unless asked for the XLA form, in every thread
        other = threading.Thread(target=lambda: seen.update(form=mjx_collision.kernel_form("auto", swap.KERNEL_FORMS)))
        other.start()
        other.join()
        with swap.use(model, "auto"):
            found = swap._in_force()  # the form, or (form, tree)
            assert getattr(solver, name) is getattr(swap, name) and "xla" in (found, found[0])
    assert seen["form"] == "xla" and mjx_collision.kernel_form("auto", swap.KERNEL_FORMS) is None
    with pytest.raises(ValueError, match="form must be one of"):
        with swap.use(model, "cuda"):
            pass


@pytest.mark.parametrize("module, name, audited", KERNEL_SWAPS)
def test_a_kernel_swap_refuses_a_changed_mjx_before_swapping(module, name, audited, monkeypatch):
    import importlib

    from mujoco.mjx._src import solver

    from foothold import trials

    swap = importlib.import_module(f"foothold.{module}")
    swap.check_mjx()
    assert swap.fingerprint() == swap.AUDITED_FINGERPRINT
    monkeypatch.setattr(swap, "_CHECKED", [])
    monkeypatch.setattr(swap, "AUDITED_FINGERPRINT", dict(swap.AUDITED_FINGERPRINT, **{audited: "0" * 16}))
    before = getattr(solver, name)
    with pytest.raises(mjx_collision.MJXChangedError, match="changed: " + audited.replace(".", r"\.")):
        with swap.use(trials.world_model(trials.TrialConfig(backend="mjx")), "xla"):
            pass
    assert getattr(solver, name) is before
