"""Close-up renders of sweep feet at the start and end of their loaded phase (issue 16: "render a
few feet of each class before and after into the run folder"; SPEC §4: a ranking that differs
from the paper's must be shown with renders and numbers).

From a primitive-sweep folder (``foothold.dataset.load_samples``) a few feet of each class of
``foothold.labels.classify`` (flat, concave, convex, slopes into / away from f, by the features
on the foot surface) and of each group of ``foothold.labels.rest_groups`` (hole bowl, foot of the
step, peak tip, by terrain K1) are picked: ``per_class`` feet at evenly spaced quantiles of their
slippage, among the measured feet (status ok or off_cell). Their trials are re-simulated one by
one in MuJoCo C (the world rebuilt with ``trials.primitive_batch``, the servo targets of
``trials.plan_trials`` fed to ``mujoco.mj_step``), and every re-simulated foot must stand where
the dataset says, at the start and at the end of its loaded phase, within
:data:`REPLAY_TOLERANCE`: MuJoCo C is deterministic, so a difference means the data came from
another engine (MJX), another physics config or another code revision, and
:class:`ReplayMismatchError` says so instead of drawing a picture of something else.

Each group gives one PNG (rows: feet; columns: start, end) with a caption of the foot's numbers,
and ``index.json`` lists what was drawn.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import re
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import mujoco
import numpy as np

from foothold import dataset, labels, render, robot, runs, sim, terrain, trials
from foothold.status import STATUS

REPLAY_TOLERANCE = 1e-6  # m: re-simulated foot centres vs the dataset's (float32-stored, ~1e-8)
FRAME = (420, 340)  # px, one close-up (width, height)
CLOSE_UP = 0.085  # m, camera distance to the looked-at point
ELEVATION = -40.0  # deg
MEASURED = (STATUS["ok"], STATUS["off_cell"])  # feet that stood and were measured


class ReplayError(ValueError):
    """A sweep's trials cannot be re-simulated here (unknown variant, config, sample rows)."""


class ReplayMismatchError(ReplayError):
    """A re-simulated trial does not reproduce the dataset's foot positions."""


class TrialReplay(NamedTuple):
    """One trial re-simulated in MuJoCo C."""

    trial: int
    hfield: np.ndarray  # (nhfielddata,) normalised height-field data of its world
    qpos: np.ndarray  # (4, nq) at the plan's marks: start B, end B, start A, end A
    p_start: np.ndarray  # (6, 3) foot centres at the start of their loaded phase, world, m
    p_end: np.ndarray  # (6, 3) ... at its end


# --- the sweep's config -----------------------------------------------------------------------

def _from_json(cls, values: Mapping[str, Any]):
    """A frozen config dataclass from its ``runs.to_jsonable`` form (nested configs, tuples)."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if unknown := sorted(set(values) - set(fields)):
        raise ReplayError(f"the sweep's config has fields {unknown} that {cls.__name__} no longer has")
    kwargs = {}
    for name, value in values.items():
        field = fields[name]
        default = (field.default_factory() if field.default_factory is not dataclasses.MISSING
                   else field.default)
        if dataclasses.is_dataclass(default):
            value = _from_json(type(default), value)
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def sweep_trial_config(manifest: Mapping[str, Any]) -> tuple[trials.TrialConfig, bool]:
    """The trial config a sweep ran with, rebuilt from its manifest, and whether it hashes as
    recorded (False: this code revision's config has changed since; the replay check decides)."""
    from foothold import collect

    config = _from_json(collect.SweepConfig, manifest["config"])
    return config.trial, runs.config_hash(config) == manifest.get("config_hash")


# --- re-simulation ----------------------------------------------------------------------------

def _variant(kind: int, height: float, rotation: float) -> tuple[str, float, float]:
    """The primitive_grid entry of a sample (the dataset stores height and rotation as float32)."""
    name = terrain.PRIMITIVES[int(kind)]
    for variant in terrain.primitive_grid():
        if variant[0] == name and abs(variant[1] - height) < 1e-6 and abs(variant[2] - rotation) < 1e-3:
            return variant
    raise ReplayError(f"no primitive variant ({name}, {height} m, {rotation} deg) in terrain.primitive_grid()")


def trial_rows(samples: Mapping[str, np.ndarray], trial: int) -> np.ndarray:
    """The six sample rows of ``trial``, in leg order."""
    rows = np.flatnonzero(samples["trial"] == trial)
    if rows.size != 6 or not np.array_equal(samples["leg"][rows], np.arange(6)):
        raise ReplayError(f"trial {trial} has {rows.size} sample rows, not one per leg")
    return rows


def replay_trial(samples: Mapping[str, np.ndarray], trial: int, config: trials.TrialConfig, *,
                 engine: str = "unknown", tolerance: float = REPLAY_TOLERANCE) -> TrialReplay:
    """Re-simulates ``trial`` of a sweep's ``samples`` in MuJoCo C with ``config`` and checks
    every foot's p_start and p_end against the samples (:class:`ReplayMismatchError` beyond
    ``tolerance`` m; ``engine`` names where the data came from, for that message)."""
    rows = trial_rows(samples, trial)
    first = rows[0]
    variant = _variant(samples["kind"][first], float(samples["height"][first]), float(samples["rotation"][first]))
    batch = trials.validate_batch(trials.primitive_batch(
        [variant], samples["offset"][rows][None], samples["direction"][first][None]))
    plan = trials.plan_trials(batch, config)
    model = copy.copy(trials.world_model(config))  # its own hfield data
    hfield = sim.hfield_batch(batch.heights)[0]
    model.hfield_data[:] = hfield
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)
    data.qpos[:] = plan.qpos0[0]
    data.qvel[:] = 0.0
    sites = sim.foot_site_ids(model)
    marks = list(plan.marks)
    qpos = np.zeros((len(marks), model.nq))
    feet = np.zeros((len(marks), 6, 3))
    for k, ctrl in enumerate(plan.ctrl[0]):
        data.ctrl[:] = ctrl
        if k in marks:  # the recorded step's state: its kinematics are computed in this step
            qpos[marks.index(k)] = data.qpos
        mujoco.mj_step(model, data)
        if k in marks:
            feet[marks.index(k)] = data.site_xpos[sites]
    in_a = np.isin(np.arange(6), robot.TRIPODS[0])[:, None]
    p_start = np.where(in_a, feet[2], feet[0])
    p_end = np.where(in_a, feet[3], feet[1])
    for name, mine in (("p_start", p_start), ("p_end", p_end)):
        error = np.abs(mine - samples[name][rows]).max(axis=1)
        if not np.all(error <= tolerance):
            leg = int(np.argmax(error))
            raise ReplayMismatchError(
                f"trial {trial}, leg {robot.LEGS[leg]}: re-simulated {name} differs from the dataset's "
                f"by {error[leg]:.3g} m (tolerance {tolerance:g} m). MuJoCo C is deterministic, so the "
                f"data came from another engine (the sweep's: {engine!r}), another physics config or "
                f"another code revision; re-run the sweep with --backend c to render it")
    return TrialReplay(trial=int(trial), hfield=hfield, qpos=qpos, p_start=p_start, p_end=p_end)


# --- which feet -------------------------------------------------------------------------------

def feet_groups(samples: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Group name -> boolean mask: the classes of ``labels.classify`` (foot surface features)
    and the rest groups of ``labels.rest_groups`` (terrain K1)."""
    cls = labels.classify(samples["k1"], samples["k2"], samples["k3"])
    return {**{name: cls == name for name in labels.CLASSES}, **labels.rest_groups(samples)}


def pick_feet(samples: Mapping[str, np.ndarray], per_class: int) -> dict[str, np.ndarray]:
    """Group name -> up to ``per_class`` sample rows of measured feet (ok or off_cell), at
    evenly spaced quantiles of their slippage (lowest first; NaN last)."""
    if per_class < 1:
        raise ReplayError(f"per_class must be >= 1, got {per_class}")
    measured = np.isin(samples["status"], MEASURED)
    picked = {}
    for name, mask in feet_groups(samples).items():
        rows = np.flatnonzero(mask & measured)
        rows = rows[np.argsort(samples["slippage"][rows], kind="stable")]  # NaN sorts last
        if rows.size > per_class:
            rows = rows[np.unique(np.round(np.linspace(0, rows.size - 1, per_class)).astype(int))]
        picked[name] = rows
    return picked


# --- pictures ---------------------------------------------------------------------------------

def slug(name: str) -> str:
    """File stem of a group: "hole bowl (hole, ...)" -> "hole_bowl"."""
    return re.sub(r"[^a-z0-9]+", "_", name.split(" (")[0].lower()).strip("_")


def foot_camera(samples: Mapping[str, np.ndarray], row: int) -> render.Camera:
    """Close-up of one foot, looking inwards from outside the robot, at the middle of its
    target and where it stood at the start and the end of its loaded phase, backed off as far
    as those lie apart (all three in view)."""
    points = np.stack([samples[k][row] for k in ("target", "p_start", "p_end")]).astype(np.float64)
    centre = (points.min(axis=0) + points.max(axis=0)) / 2
    spread = float(np.linalg.norm(points - centre, axis=1).max())
    nominal = robot.NOMINAL_XY[int(samples["leg"][row])]
    azimuth = float(np.degrees(np.arctan2(-nominal[1], -nominal[0])))
    return render.Camera(tuple(centre), CLOSE_UP + 2.5 * spread, azimuth, ELEVATION)


def foot_markers(samples: Mapping[str, np.ndarray], row: int, *, at_end: bool) -> list[render.Marker]:
    """Target (green flat cross, and a translucent green foot there) and foot centre (red
    cross); at the end also the centre at the start (orange)."""
    target = tuple(samples["target"][row].astype(np.float64))
    arm = robot.FOOT_RADIUS + 0.004  # m: the bars stick out of the sphere
    markers = [render.Marker(target, (0.1, 0.85, 0.2, 0.22), robot.FOOT_RADIUS, "sphere"),
               render.Marker(target, render.GREEN, arm, "xcross")]
    if at_end:  # the start's bars thinner and longer: where the two crosses overlap both show
        markers.append(render.Marker(tuple(samples["p_end"][row].astype(np.float64)), render.RED, arm, "cross"))
        markers.append(render.Marker(tuple(samples["p_start"][row].astype(np.float64)), render.ORANGE,
                                     1.4 * arm, "cross", width=arm / 30))
    else:
        markers.append(render.Marker(tuple(samples["p_start"][row].astype(np.float64)), render.RED, arm, "cross"))
    return markers


def caption(samples: Mapping[str, np.ndarray], row: int) -> str:
    """The numbers of one foot, three lines."""
    s = {k: v[row] for k, v in samples.items()}
    codes = {v: k for k, v in STATUS.items()}
    cls = labels.classify(np.atleast_1d(s["k1"]), np.atleast_1d(s["k2"]), np.atleast_1d(s["k3"]))[0]

    def num(value, scale: float = 1.0, digits: int = 2) -> float:  # rounded, never "-0.00"
        return round(float(value) * scale, digits) + 0.0

    above = num(s["p_start"][2] - s["target"][2], 1e3)
    return (f"trial {int(s['trial'])}, leg {robot.LEGS[int(s['leg'])]}: {terrain.PRIMITIVES[int(s['kind'])]} "
            f"{s['height'] * 100:.0f} cm, rot {s['rotation']:.0f}°, offset ({num(s['offset'][0], 1e3, 0):+.0f}, "
            f"{num(s['offset'][1], 1e3, 0):+.0f}) mm, f ({num(s['f'][0], 1e3, 0):+.0f}, "
            f"{num(s['f'][1], 1e3, 0):+.0f}) mm\n"
            f"class {cls} · slippage {s['slippage']:.3f} (sliding {s['sliding'] * 1e3:.2f} mm) · "
            f"rest offset {s['rest_offset'] * 1e3:.2f} mm ({above:+.2f} mm above target) · "
            f"status {codes.get(int(s['status']), s['status'])}\n"
            f"foot surface K1 {num(s['k1'], 100):+.2f} cm, K2 {num(s['k2'], 100):.2f} cm, "
            f"K3 {np.degrees(s['k3']):.0f}° · terrain K1 {num(s['terrain_k1'], 100):+.2f} cm, "
            f"K2 {num(s['terrain_k2'], 100):.2f} cm")


LEGEND = ("Green bars and translucent green sphere: the target (the sphere resting on its cell's "
          "centre); red bars: the foot centre; thin long orange bars: the foot centre at the start. Cells 5 mm, "
          "coloured by height (blue below the ground level, brown above, full colour at 2 cm).")


def render_trial_feet(data: str | os.PathLike, out: str | os.PathLike, *, per_class: int = 3,
                      frame: tuple[int, int] = FRAME, samples: Mapping[str, np.ndarray] | None = None) -> list[Path]:
    """Renders ``per_class`` feet of each group of sweep folder ``data`` into ``out``: one PNG
    per group with feet (rows: feet; columns: start, end of the loaded phase) and
    ``index.json``; returns the paths written. ``samples`` (default: the folder's) lets a
    caller pass altered samples; the replay check still applies."""
    data, out = Path(data), Path(out)
    manifest = dataset.read_manifest(data)
    samples = dataset.load_samples(data) if samples is None else samples
    config, hash_ok = sweep_trial_config(manifest)
    engine = manifest.get("engine", manifest.get("backend", "unknown"))
    picked = pick_feet(samples, per_class)
    replays = {}
    for trial in sorted({int(samples["trial"][r]) for rows in picked.values() for r in rows}):
        replays[trial] = replay_trial(samples, trial, config, engine=engine)
    model = render.scene_model(trials.WORLD_SHAPE, trials.WORLD_CELL, trials.WORLD_ORIGIN, config.sim,
                               see_through=[f"{leg}_tibia" for leg in robot.LEGS])  # the foot behind its tibia
    in_a = np.isin(np.arange(6), robot.TRIPODS[0])
    paths, index = [], {"data": str(data), "engine": engine, "config_hash_matches": hash_ok,
                        "per_class": per_class, "replay_tolerance_m": REPLAY_TOLERANCE,
                        "meta": runs.run_metadata(), "groups": {}}
    frames: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    with render.SceneRenderer(model, *frame, shadow_radius=0.1) as renderer:
        for trial, replay in replays.items():  # one world (GL context) per trial
            renderer.set_terrain(replay.hfield)
            for rows in picked.values():
                for row in rows:
                    if int(samples["trial"][row]) != trial or row in frames:
                        continue
                    start, end = (2, 3) if in_a[int(samples["leg"][row])] else (0, 1)
                    camera = foot_camera(samples, row)
                    frames[row] = (renderer.render(replay.qpos[start], camera, foot_markers(samples, row, at_end=False)),
                                   renderer.render(replay.qpos[end], camera, foot_markers(samples, row, at_end=True)))
    out.mkdir(parents=True, exist_ok=True)
    for name, rows in picked.items():
        n_measured = int((feet_groups(samples)[name] & np.isin(samples["status"], MEASURED)).sum())
        entry = {"measured_feet": n_measured, "feet": [
            {"trial": int(samples["trial"][r]), "leg": robot.LEGS[int(samples["leg"][r])],
             "slippage": float(samples["slippage"][r]), "rest_offset_m": float(samples["rest_offset"][r]),
             "status": int(samples["status"][r])} for r in rows]}
        if rows.size:
            path = out / f"{slug(name)}.png"
            title = (f"{name}: {rows.size} of {n_measured} measured feet, at evenly spaced quantiles of "
                     f"slippage\nsweep {data} ({engine}); close-ups re-simulated in MuJoCo C\n{LEGEND}")
            render.write_grid([list(frames[r]) for r in rows], path, title=title,
                              column_titles=["start of the loaded phase", "end of the loaded phase"],
                              row_captions=[caption(samples, r) for r in rows])
            entry["png"] = path.name
            paths.append(path)
        index["groups"][name] = entry
    runs.atomic_write_json(out / "index.json", index)
    return [*paths, out / "index.json"]
