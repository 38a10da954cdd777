"""Offscreen renders (foothold.render) and the trial-feet close-ups (foothold.trial_renders).

Every test that draws needs an OpenGL context (EGL on a headless machine, see conftest.py); where
none can be made at all they skip with the reason.
"""

from __future__ import annotations

import dataclasses
import json

import mujoco
import numpy as np
import pytest

from foothold import cli, collect, dataset, render, robot, sim, trial_renders, trials

# A sweep small enough to re-simulate in a few seconds: 2 variants x 1 direction x 2 repeats =
# 4 trials of one shard, MuJoCo C.
TINY = collect.SweepConfig(n_variants=2, directions_deg=(0.0,), repeats=2, shard_trials=4, seed=3,
                           trial=dataclasses.replace(trials.TrialConfig(), backend="c"))
SMALL = (160, 120)  # px


@pytest.fixture(scope="module")
def gl():
    try:
        render.check_gl()
    except render.GLContextError as exc:
        pytest.skip(f"no OpenGL context for offscreen rendering: {exc}")


@pytest.fixture(scope="module")
def scene():
    """The trial world's render model and a terrain with a 2 cm block and a 1 cm pit."""
    heights = np.zeros((1,) + trials.WORLD_SHAPE, np.float32)
    heights[0, 60:70, 20:30] = 0.02
    heights[0, 20:26, 50:56] = -0.01
    model = render.scene_model(trials.WORLD_SHAPE, trials.WORLD_CELL, trials.WORLD_ORIGIN, trials.STANCE_PHYSICS)
    return model, sim.hfield_batch(heights)[0]


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("render") / "sweep"
    collect.collect_primitives(TINY, out, progress=False, figures=False)
    return out


def standing(model) -> np.ndarray:
    return model.key("stand").qpos.copy()


# --- frames and markers -------------------------------------------------------------------------

def test_frames_have_the_size_asked_and_are_not_blank(gl, scene):
    model, hfield = scene
    with render.SceneRenderer(model, *SMALL) as renderer:
        renderer.set_terrain(hfield)
        frame = renderer.render(standing(model), render.Camera((0.0, 0.0, 0.0), 0.6, 120, -30))
    assert frame.shape == (SMALL[1], SMALL[0], 3) and frame.dtype == np.uint8
    assert frame.std() > 10 and len(np.unique(frame.reshape(-1, 3), axis=0)) > 50


def test_markers_change_the_pixels_where_they_are_drawn(gl, scene):
    model, hfield = scene
    camera = render.Camera((0.19, 0.0, 0.0), 0.15, 90, -45)  # beside the robot, flat ground
    point = (0.2, -0.01, 0.004)
    with render.SceneRenderer(model, *SMALL) as renderer:
        renderer.set_terrain(hfield)
        plain = renderer.render(standing(model), camera)
        marked = renderer.render(standing(model), camera, [render.Marker(point, render.RED, 0.004)])
        crossed = renderer.render(standing(model), camera, [render.Marker(point, render.GREEN, 0.01, "cross")])
        row, col = renderer.project(camera, point)
    changed = np.abs(marked.astype(int) - plain).sum(axis=-1) > 30
    rows, cols = np.nonzero(changed)
    assert 0 < changed.mean() < 0.1
    assert rows.min() - 1 <= row <= rows.max() + 1 and cols.min() - 1 <= col <= cols.max() + 1
    assert abs(rows.mean() - row) < 3 and abs(cols.mean() - col) < 3  # centred on the projection
    red = marked[changed].astype(int)
    assert np.all(red[:, 0] > red[:, 1])
    assert (np.abs(crossed.astype(int) - plain).sum(axis=-1) > 30).any()


def test_the_terrain_texture_follows_the_heights(gl, scene):
    model, hfield = scene
    block = (trials.world_rc_to_xy(np.array([65, 25])), 0.02)
    pit = (trials.world_rc_to_xy(np.array([23, 53])), -0.01)
    with render.SceneRenderer(model, *SMALL) as renderer:
        renderer.set_terrain(hfield)
        q = standing(model)
        q[:3] = (0.0, 0.0, 0.3)  # the robot out of the way
        colours = []
        for xy, z in (block, pit):
            camera = render.Camera((xy[0], xy[1], z), 0.05, 90, -89)
            colours.append(renderer.render(q, camera)[SMALL[1] // 2 - 5:SMALL[1] // 2 + 5,
                                                      SMALL[0] // 2 - 5:SMALL[0] // 2 + 5].reshape(-1, 3).mean(0))
    (r1, g1, b1), (r2, g2, b2) = colours
    assert r1 > b1 + 40  # brown above the ground level
    assert b2 > r2 + 40  # blue below it


def test_terrain_colours_put_texture_row_zero_at_plus_y():
    z = np.zeros((11, 11))
    z[10, 0] = 0.02  # the +y, -x corner cell
    image = render.terrain_colours(z, 40, 40)
    assert image.shape == (40, 40, 3)
    assert image[0, 0, 0] > image[0, 0, 2] + 40  # texture row 0, column 0: brown
    assert abs(int(image[-1, -1, 0]) - int(image[-1, -1, 2])) < 30  # the opposite corner: flat


def test_switching_terrain_matches_a_fresh_renderer(gl, scene):
    model, hfield = scene
    camera = render.Camera((0.0, 0.1, 0.0), 0.3, 60, -40)
    flat = sim.hfield_batch(np.zeros((1,) + trials.WORLD_SHAPE, np.float32))[0]
    with render.SceneRenderer(model, *SMALL) as renderer:
        renderer.set_terrain(flat)
        before = renderer.render(standing(model), camera)
        renderer.set_terrain(hfield)
        switched = renderer.render(standing(model), camera)
    with render.SceneRenderer(model, *SMALL) as renderer:
        renderer.set_terrain(hfield)
        fresh = renderer.render(standing(model), camera)
    assert np.abs(before.astype(int) - switched).max() > 50
    np.testing.assert_array_equal(switched, fresh)


def test_bad_requests_raise_named_errors(gl, scene):
    model, hfield = scene
    with pytest.raises(render.RenderError, match="offscreen buffer"):
        render.SceneRenderer(model, 5000, 100).render(standing(model), render.Camera((0, 0, 0), 0.3))
    with render.SceneRenderer(model, *SMALL) as renderer:
        with pytest.raises(render.RenderError, match="qpos"):
            renderer.render(np.zeros(3), render.Camera((0, 0, 0), 0.3))
        with pytest.raises(render.RenderError, match="shape"):
            renderer.render(standing(model), render.Camera((0, 0, 0), 0.3), [render.Marker((0, 0, 0), shape="cube")])
        with pytest.raises(render.RenderError, match="hfield data"):
            renderer.set_terrain(hfield[:10])
    with pytest.raises(render.RenderError, match="closed"):
        renderer.render(standing(model), render.Camera((0, 0, 0), 0.3))


def test_no_gl_context_is_a_named_error_saying_what_to_set(monkeypatch):
    def fail(*args, **kwargs):
        raise mujoco.FatalError("an OpenGL platform library has not been loaded into this process")

    monkeypatch.setattr(mujoco, "Renderer", fail)
    with pytest.raises(render.GLContextError, match="MUJOCO_GL=egl"):
        render.check_gl()


# --- files ----------------------------------------------------------------------------------------

def test_grid_and_gif_files(tmp_path):
    from PIL import Image

    rng = np.random.default_rng(0)
    frames = [[rng.integers(0, 255, (30, 40, 3), dtype=np.uint8) for _ in range(2)] for _ in range(3)]
    path = render.write_grid(frames, tmp_path / "grid.png", title="a title " * 30,
                             column_titles=["start", "end"], row_captions=["one", "two\nlines", ""])
    with Image.open(path) as image:
        assert image.width == 2 * 40 + 3 * 6 and image.height > 3 * 30
    gif = render.write_gif([f for row in frames for f in row], tmp_path / "a.gif", fps=10)
    with Image.open(gif) as image:
        assert image.n_frames == 6 and image.size == (40, 30)
    with pytest.raises(render.RenderError, match="GIF"):
        render.write_gif(frames[0], tmp_path / "a.mp4")
    with pytest.raises(render.RenderError, match="one shape"):
        render.write_grid([[frames[0][0], frames[0][0][:10]]], tmp_path / "bad.png")


def test_render_trajectory_of_a_swaying_robot(gl, scene, tmp_path):
    from PIL import Image

    model, hfield = scene
    t = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    qpos = np.tile(standing(model), (t.size, 1))
    qpos[:, 0] += 0.02 * np.sin(t)  # sway along x and bob, m
    qpos[:, 2] += 0.005 * np.cos(t)
    markers = [[render.Marker((float(x), 0.14, 0.0), render.GREEN, 0.006)] for x in qpos[:, 0]]
    path = render.render_trajectory(model, hfield, qpos, tmp_path / "walk.gif", markers_per_frame=markers,
                                    fps=8, width=SMALL[0], height=SMALL[1], distance=0.5, shadows=False)
    with Image.open(path) as image:
        assert image.n_frames == t.size and image.size == SMALL
        frames = []
        for k in (0, 2):
            image.seek(k)
            frames.append(np.asarray(image.convert("RGB"), dtype=int))
    assert np.abs(frames[0] - frames[1]).max() > 30  # the robot moved
    with pytest.raises(render.RenderError, match="markers_per_frame"):
        render.render_trajectory(model, hfield, qpos, tmp_path / "w.gif", markers_per_frame=markers[:2])
    with pytest.raises(render.RenderError, match="qpos"):
        render.render_trajectory(model, hfield, qpos[:, :5], tmp_path / "w.gif")


# --- trial feet -----------------------------------------------------------------------------------

def test_the_sweep_config_is_rebuilt_from_its_manifest(tiny_sweep):
    config, hash_ok = trial_renders.sweep_trial_config(dataset.read_manifest(tiny_sweep))
    assert hash_ok and config == collect.resolve_backend(TINY, "c").trial


def test_replay_reproduces_the_dataset_and_catches_a_mismatch(tiny_sweep):
    samples = dataset.load_samples(tiny_sweep)
    config, _ = trial_renders.sweep_trial_config(dataset.read_manifest(tiny_sweep))
    replay = trial_renders.replay_trial(samples, 1, config)
    rows = trial_renders.trial_rows(samples, 1)
    np.testing.assert_allclose(replay.p_start, samples["p_start"][rows], atol=trial_renders.REPLAY_TOLERANCE)
    assert replay.qpos.shape == (4, trials.world_model(config).nq)

    moved = dict(samples, p_start=samples["p_start"].copy())
    moved["p_start"][rows[4], 0] += 5e-6  # m: what another engine would give
    with pytest.raises(trial_renders.ReplayMismatchError, match="RM.*p_start.*mjx"):
        trial_renders.replay_trial(moved, 1, config, engine="mjx-jax")
    other = config.with_overrides(friction=0.6)  # another physics config
    with pytest.raises(trial_renders.ReplayMismatchError):
        trial_renders.replay_trial(samples, 1, other)


def test_pick_feet_spreads_over_slippage(tiny_sweep):
    samples = dataset.load_samples(tiny_sweep)
    picked = trial_renders.pick_feet(samples, 2)
    assert set(picked) >= {"flat", "concave", "convex", "hole bowl (hole, terrain K1 < -0.5 cm)"}
    for name, rows in picked.items():
        assert rows.size <= 2
        assert np.all(np.isin(samples["status"][rows], trial_renders.MEASURED))
        assert np.all(np.diff(samples["slippage"][rows]) >= 0)
        for row in rows:
            text = trial_renders.caption(samples, row)
            assert text.count("\n") == 2 and "-0.00" not in text and "slippage" in text
    with pytest.raises(trial_renders.ReplayError):
        trial_renders.pick_feet(samples, 0)


def test_cli_render_trials_writes_one_png_per_group(gl, tiny_sweep, tmp_path):
    from PIL import Image

    out = tmp_path / "renders"
    assert cli.main(["render", "trials", "--data", str(tiny_sweep), "--out", str(out), "--per-class", "1"]) == 0
    index = json.loads((out / "index.json").read_text())
    drawn = [g for g in index["groups"].values() if g["feet"]]
    assert drawn and all((out / g["png"]).exists() for g in drawn)
    assert index["engine"] == "mujoco-c" and index["config_hash_matches"]
    with Image.open(out / drawn[0]["png"]) as image:
        assert image.width == 2 * trial_renders.FRAME[0] + 3 * 6
        assert image.height > trial_renders.FRAME[1]
        assert np.asarray(image).std() > 10


def test_cli_refuses_a_sweep_the_replay_does_not_reproduce(tiny_sweep, tmp_path):
    copy = tmp_path / "sweep"
    copy.mkdir()
    for path in tiny_sweep.iterdir():
        (copy / path.name).write_bytes(path.read_bytes())
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["config"]["trial"]["sim"]["friction"] = 0.6  # the data no longer match the config
    (copy / "manifest.json").write_text(json.dumps(manifest))
    assert cli.main(["render", "trials", "--data", str(copy), "--out", str(tmp_path / "r")]) == 2


def test_collect_writes_renders_when_asked(gl, tmp_path):
    small = dataclasses.replace(TINY, n_variants=1, repeats=1, shard_trials=1)
    out = collect.collect_primitives(small, tmp_path / "sweep", progress=False, figures=False, renders=True)
    assert (out / "renders" / "index.json").exists() and list((out / "renders").glob("*.png"))
    mjx = dataclasses.replace(small, trial=dataclasses.replace(small.trial, backend="mjx"))
    with pytest.raises(collect.SweepConfigError, match="MuJoCo C"):
        collect.collect_primitives(mjx, tmp_path / "mjx", progress=False, renders=True)


@pytest.mark.slow
def test_cli_quick_sweep_with_renders(tmp_path):
    out = tmp_path / "quick"
    assert cli.main(["collect", "primitives", "--preset", "quick", "--backend", "c", "--out", str(out),
                     "--no-progress", "--renders"]) == 0
    index = json.loads((out / "renders" / "index.json").read_text())
    assert sum(bool(g["feet"]) for g in index["groups"].values()) >= 5
