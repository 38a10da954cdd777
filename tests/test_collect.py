"""Primitive sweep (foothold.collect): presets, plan, sharding, resume, faults, CLI."""

from __future__ import annotations

import dataclasses
import json
import sys

import numpy as np
import pytest

from foothold import cli, collect, dataset, runs, sim, terrain, trials

# A sweep small enough for MuJoCo C in seconds: 3 variants x 1 direction x 3 repeats = 9 trials
# in shards of 4 -> 3 shards, the last one padded with 3 copies.
TINY = collect.SweepConfig(n_variants=3, directions_deg=(30.0,), repeats=3, shard_trials=4,
                           trial=dataclasses.replace(trials.TrialConfig(), backend="c"))


def shard_bytes(run_dir):
    return {p.name: p.read_bytes() for p in sorted(run_dir.glob("shard_*.npz"))}


@pytest.fixture(scope="module")
def clean_tiny(tmp_path_factory):
    """One uninterrupted tiny sweep, shared by the comparisons below."""
    out = tmp_path_factory.mktemp("clean") / "sweep"
    collect.collect_primitives(TINY, out, progress=False, figures=False)
    return out


def test_the_sweep_imports_its_plotting_module_while_it_runs(tmp_path, monkeypatch, fake_run_trials):
    """matplotlib's import starts with the sweep (off its end) where the sweep draws its
    pictures, and not where it draws none; the helper does import on its thread."""
    sys.modules.pop("tabnanny", None)
    collect._import_in_background("tabnanny").join(timeout=30)
    assert "tabnanny" in sys.modules
    started = []
    monkeypatch.setattr(collect, "_import_in_background", started.append)
    monkeypatch.setattr(collect, "write_figures", lambda out: [])
    collect.collect_primitives(TINY, tmp_path / "a", progress=False, run_batch=fake_run_trials)
    assert started == ["foothold.plots"]
    collect.collect_primitives(TINY, tmp_path / "b", progress=False, figures=False, run_batch=fake_run_trials)
    assert started == ["foothold.plots"]


# --- presets and plan ---------------------------------------------------------------------

def test_presets_match_the_cli_and_their_sizes():
    assert tuple(collect.PRESETS) == cli.COLLECT_PRESETS
    paper, quick, gpu = (collect.PRESETS[k] for k in ("paper", "quick", "gpu"))
    assert paper.n_variants is None and paper.n_trials >= 5000 and paper.n_trials * 6 >= 30000
    assert quick.n_trials <= 64 and quick.n_trials % quick.shard_trials == 0
    assert gpu.n_trials > paper.n_trials and gpu.shard_trials >= 4096
    with pytest.raises(dataclasses.FrozenInstanceError):
        paper.seed = 1  # type: ignore[misc]
    with pytest.raises(TypeError):
        collect.SweepConfig(0)  # type: ignore[misc]  # keyword-only
    with pytest.raises(collect.SweepConfigError, match="unknown preset"):
        collect.preset("huge")


@pytest.mark.parametrize("bad", [
    {"repeats": 0}, {"shard_trials": 0}, {"directions_deg": ()}, {"directions_deg": (float("nan"),)},
    {"offset_extent": 0.0}, {"offset_extent": 0.2}, {"n_variants": 0}, {"n_variants": 281},
])
def test_bad_config_raises_named_error(bad):
    with pytest.raises(collect.SweepConfigError):
        collect.SweepConfig(**bad)


def test_plan_covers_every_variant_direction_and_the_primitive():
    config = collect.PRESETS["paper"]
    plan = collect.plan_sweep(config)
    grid = terrain.primitive_grid()
    assert plan.offset.shape == (config.n_trials, 6, 2)
    counts = np.bincount(plan.variant, minlength=len(grid))
    assert (counts == len(config.directions_deg) * config.repeats).all()
    for v in (0, 137, 279):  # the plan's labels agree with primitive_grid
        row = int(np.flatnonzero(plan.variant == v)[0])
        kind, height, rotation = grid[v]
        assert terrain.PRIMITIVES[plan.kind[row]] == kind
        assert plan.height[row] == np.float32(height) and plan.rotation[row] == rotation
    np.testing.assert_allclose(np.linalg.norm(plan.direction, axis=-1), 1.0, rtol=1e-6)
    assert np.abs(plan.offset).max() <= config.offset_extent
    # a foot is sent to a cell: offsets lie on the 5 mm grid of the primitive's cells
    cell = trials.WORLD_CELL
    np.testing.assert_allclose(plan.offset / cell, np.round(plan.offset / cell), atol=1e-4)
    # Latin hypercube per variant, rounded to the cells: each of the n strata along x and y is
    # hit once, so every cell column gets the strata it covers (half a cell's worth at the two
    # ends of the square), whatever the seed.
    feet = plan.offset[plan.variant == 5].reshape(-1, 2)
    n = feet.shape[0]
    per_cell = n * cell / (2 * config.offset_extent)
    n_cells = int(round(2 * config.offset_extent / cell)) + 1
    expected = np.full(n_cells, per_cell)
    expected[[0, -1]] = per_cell / 2
    for axis in range(2):
        index = np.round((feet[:, axis] + config.offset_extent) / cell).astype(int)
        np.testing.assert_array_equal(np.bincount(index, minlength=n_cells), expected)


def test_plan_is_seeded():
    a = collect.plan_sweep(collect.PRESETS["quick"])
    b = collect.plan_sweep(collect.PRESETS["quick"])
    c = collect.plan_sweep(dataclasses.replace(collect.PRESETS["quick"], seed=1))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.offset, c.offset)


def test_shard_rows_pad_with_the_last_real_trial():
    rows, valid = collect.shard_rows(9, 4, 2)
    np.testing.assert_array_equal(rows, [8, 8, 8, 8])
    np.testing.assert_array_equal(valid, [True, False, False, False])
    rows, valid = collect.shard_rows(9, 4, 0)
    np.testing.assert_array_equal(rows, [0, 1, 2, 3])
    assert valid.all()
    with pytest.raises(collect.SweepConfigError):
        collect.shard_rows(9, 4, 3)


# --- real sweeps on MuJoCo C --------------------------------------------------------------

def test_clean_sweep_writes_a_complete_dataset(clean_tiny):
    manifest = dataset.read_manifest(clean_tiny)
    assert manifest["complete"] and manifest["n_shards"] == 3 and len(manifest["shards"]) == 3
    assert manifest["backend"] == "c" and manifest["seed"] == TINY.seed
    assert manifest["config_hash"] == runs.config_hash(TINY)
    assert manifest["counts"]["trials"] == 9 and manifest["counts"]["padding_trials"] == 3
    assert sum(manifest["counts"]["status"].values()) == 9 * 6
    assert manifest["schema"]["slippage"]["unit"] == "1" and manifest["schema"]["p_end"]["unit"] == "m"
    assert set(manifest["timing"]) == {r["name"] for r in manifest["shards"]}
    assert all(t["env_steps"] > 0 and t["trials"] == TINY.shard_trials for t in manifest["timing"].values())
    samples = dataset.load_samples(clean_tiny)
    assert samples["slippage"].shape == (9 * 6,)
    np.testing.assert_array_equal(samples["trial"], np.repeat(np.arange(9), 6))
    plan = collect.plan_sweep(TINY)
    np.testing.assert_array_equal(samples["kind"], np.repeat(plan.kind, 6))
    np.testing.assert_array_equal(samples["offset"], plan.offset.reshape(-1, 2))
    ok = samples["status"] == trials.STATUS["ok"]
    assert ok.any() and np.isfinite(samples["slippage"][ok]).all()


def test_same_seed_and_config_give_identical_shards(clean_tiny, tmp_path):
    again = collect.collect_primitives(TINY, tmp_path / "again", progress=False, figures=False)
    assert shard_bytes(again) == shard_bytes(clean_tiny)


class Interrupt(Exception):
    pass


def test_interrupted_sweep_resumes_to_the_same_bytes(clean_tiny, tmp_path):
    out = tmp_path / "resumed"
    calls = []

    def dies_on_second_batch(batch, config):
        calls.append(1)
        if len(calls) == 2:
            raise Interrupt("killed mid-sweep")
        return trials.run_trials(batch, config)

    with pytest.raises(Interrupt):
        collect.collect_primitives(TINY, out, progress=False, figures=False, run_batch=dies_on_second_batch)
    assert len(shard_bytes(out)) == 1 and not dataset.read_manifest(out)["complete"]
    with pytest.raises(runs.RunError, match="--resume"):
        collect.collect_primitives(TINY, out, progress=False, figures=False)
    # Stop after one more shard, then finish: three calls in all, same bytes as one clean run.
    collect.collect_primitives(TINY, out, resume=True, max_shards=1, progress=False, figures=False)
    assert len(shard_bytes(out)) == 2
    with pytest.raises(dataset.DatasetError, match="unfinished"):
        dataset.load_samples(out)
    collect.collect_primitives(TINY, out, resume=True, progress=False, figures=False)
    assert shard_bytes(out) == shard_bytes(clean_tiny)
    assert dataset.read_manifest(out)["complete"]


def test_resume_recomputes_a_corrupt_shard(clean_tiny, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(clean_tiny, out)
    (out / dataset.shard_name(1)).write_bytes(b"garbage")
    collect.collect_primitives(TINY, out, resume=True, progress=False, figures=False)
    assert shard_bytes(out) == shard_bytes(clean_tiny)


def test_changed_config_refuses_to_resume(clean_tiny, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(clean_tiny, out)
    before = shard_bytes(out)
    with pytest.raises(runs.RunError):
        collect.collect_primitives(dataclasses.replace(TINY, seed=7), out, resume=True, progress=False)
    with pytest.raises(runs.RunError):
        collect.collect_primitives(TINY, out, resume=True, backend="mjx", progress=False)
    assert shard_bytes(out) == before


def test_resume_refuses_shards_of_another_engine_revision(clean_tiny, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(clean_tiny, out)
    manifest = dataset.read_manifest(out)
    assert manifest["engine"] == sim.engine("c")
    manifest["engine"] = "mujoco-c/old"
    (out / dataset.MANIFEST_NAME).write_text(json.dumps(manifest))
    before = shard_bytes(out)
    with pytest.raises(runs.RunError, match="engine 'mujoco-c/old'"):
        collect.collect_primitives(TINY, out, resume=True, progress=False, figures=False)
    assert shard_bytes(out) == before
    del manifest["engine"]  # a manifest from before the field: MuJoCo C shards still resume
    (out / dataset.MANIFEST_NAME).write_text(json.dumps(manifest))
    collect.collect_primitives(TINY, out, resume=True, progress=False, figures=False)
    assert shard_bytes(out) == shard_bytes(clean_tiny)


def test_injected_nan_is_flagged_counted_and_isolated(clean_tiny, tmp_path):
    """A NaN initial velocity in one world of shard 0 marks that trial non-finite; the other
    trials of the batch keep exactly the values of the clean run."""
    bad_world = 2

    def nan_in_one_world(batch, config):
        nv = trials.world_model(config).nv
        qvel = np.zeros((batch.heights.shape[0], nv))
        if int(batch_marker[0]) == 0:
            qvel[bad_world, :] = np.nan
        batch_marker[0] += 1
        return trials.run_trials(batch, config, initial_qvel=qvel)

    batch_marker = [0]
    out = collect.collect_primitives(TINY, tmp_path / "nan", progress=False, figures=False,
                                     run_batch=nan_in_one_world)
    manifest = dataset.read_manifest(out)
    assert manifest["counts"]["status"].get(str(trials.STATUS["nonfinite"]), 0) == 6
    assert manifest["shards"][0]["status_counts"][str(trials.STATUS["nonfinite"])] == 6
    samples = dataset.load_samples(out)
    clean = dataset.load_samples(clean_tiny)
    flagged = samples["trial"] == bad_world
    assert (samples["status"][flagged] == trials.STATUS["nonfinite"]).all()
    assert samples["slippage"].size == clean["slippage"].size  # nothing dropped
    for name in ("slippage", "p_start", "p_end", "k1", "k3", "status"):
        np.testing.assert_array_equal(samples[name][~flagged], clean[name][~flagged])


def test_cli_quick_sweep_with_pictures(tmp_path):
    out = tmp_path / "quick"
    assert cli.main(["collect", "primitives", "--preset", "quick", "--out", str(out),
                     "--backend", "c", "--no-progress"]) == 0
    manifest = json.loads((out / dataset.MANIFEST_NAME).read_text())
    assert manifest["complete"] and manifest["counts"]["trials"] == collect.PRESETS["quick"].n_trials
    for name in ("slippage_k1_k2.png", "slippage_by_primitive.png", "config.json", "meta.json"):
        assert (out / name).stat().st_size > 0
    # A rerun into the same folder without --resume is a clear error, not a traceback.
    assert cli.main(["collect", "primitives", "--preset", "quick", "--out", str(out),
                     "--backend", "c", "--no-progress"]) == 2


@pytest.mark.slow
def test_mjx_sweep_is_deterministic_and_close_to_c(clean_tiny, tmp_path):
    """The same tiny sweep on MJX-JAX (one compiled shape of 4 worlds): complete, identical bytes
    on a rerun, and slippage of the ok samples rank-correlated with MuJoCo C's."""
    from scipy.stats import spearmanr

    config = dataclasses.replace(TINY, trial=dataclasses.replace(TINY.trial, backend="mjx"))
    first = collect.collect_primitives(config, tmp_path / "mjx1", progress=False, figures=False)
    second = collect.collect_primitives(config, tmp_path / "mjx2", progress=False, figures=False)
    assert shard_bytes(first) == shard_bytes(second)
    assert dataset.read_manifest(first)["backend"] == "mjx"
    mjx, c = dataset.load_samples(first), dataset.load_samples(clean_tiny)
    both = (mjx["status"] == 0) & (c["status"] == 0)
    assert both.sum() >= 20
    assert spearmanr(mjx["slippage"][both], c["slippage"][both]).statistic >= 0.7


def test_mjx_sweep_builds_its_program_ahead_and_plans_while_the_devices_run(tmp_path, monkeypatch):
    """MJX-JAX sweep: the program is built (once) in the MJX thread, asked for before the first
    shard is planned; the host plans once it is traced and lowered, while XLA compiles it; each
    rollout runs in that thread, and the host plans shard k + 1 before shard k is done, not
    after it. The shards have the bytes of a sweep whose program is built on the first
    rollout."""
    import threading
    import time

    config = dataclasses.replace(TINY, trial=dataclasses.replace(TINY.trial, backend="mjx"))
    events = []
    note = lambda *e: events.append((time.perf_counter(), threading.current_thread().name, *e))  # noqa: E731
    build, plan, prepare, settle = sim._mjx_runner, trials.plan_trials, trials.prepare_trials, sim._settle

    def traced_build(*args, **kwargs):
        note("build")
        runner = build(*args, **kwargs)
        note("built")

        def run(*inputs):
            note("run start")
            time.sleep(2.0)  # physics slower than the host's work on a shard, as on a GPU
            out = runner(*inputs)
            out = [np.asarray(x) for x in out]  # done on the devices
            note("run end")
            return out
        return run

    monkeypatch.setattr(sim, "_mjx_runner", traced_build)
    monkeypatch.setattr(trials, "plan_trials", lambda *a, **k: (note("plan"), plan(*a, **k))[1])
    monkeypatch.setattr(trials, "prepare_trials", lambda *a, **k: (note("prepare"), prepare(*a, **k))[1])
    monkeypatch.setattr(sim, "_settle", lambda *a: (note("settle"), settle(*a))[1])
    monkeypatch.setattr(sim, "_RUNNERS", {})
    ahead = collect.collect_primitives(config, tmp_path / "ahead", progress=False, figures=False)
    kinds = [e[2] for e in events]
    # lowered (the first settle) before the first plan, which comes while XLA compiles
    assert kinds.index("prepare") < kinds.index("build") < kinds.index("settle") < kinds.index("plan")
    assert kinds.index("plan") < kinds.index("built")
    assert {name for _, name, kind in events if kind in ("build", "run start")} == {"foothold-mjx_0"}
    assert kinds.count("run start") == config.n_shards
    runs_at = [t for t, _, kind in events if kind in ("run start", "run end")]
    plans_at = [t for t, _, kind in events if kind == "plan"]
    assert plans_at[1] < runs_at[1] and plans_at[2] < runs_at[3]  # shard k + 1 planned before shard k is done

    monkeypatch.setattr(trials, "prepare_trials", lambda *a, **k: None)
    monkeypatch.setattr(sim, "_RUNNERS", {})
    on_demand = collect.collect_primitives(config, tmp_path / "on_demand", progress=False, figures=False)
    assert shard_bytes(ahead) == shard_bytes(on_demand)


def test_a_repeated_mjx_sweep_loads_its_traced_program_and_gives_the_same_bytes(tmp_path, monkeypatch):
    """With the persistent compilation cache on, the second process-like run (no program in
    memory) loads the rollout kept by the first (sim._kept_program) instead of tracing it, and
    writes the same shards."""
    from foothold import devices

    config = dataclasses.replace(TINY, trial=dataclasses.replace(TINY.trial, backend="mjx"))
    monkeypatch.setattr(devices, "compilation_cache_in_use", lambda: str(tmp_path / "cache"))
    monkeypatch.setattr(sim, "_RUNNERS", {})
    traced = collect.collect_primitives(config, tmp_path / "traced", progress=False, figures=False)
    assert list((tmp_path / "cache" / sim.PROGRAMS_FOLDER).glob("rollout-*.jaxexport"))

    def refuse(*args, **kwargs):
        raise AssertionError("the rollout was traced again")

    monkeypatch.setattr(sim, "_rollout_program", refuse)
    monkeypatch.setattr(sim, "_RUNNERS", {})
    loaded = collect.collect_primitives(config, tmp_path / "loaded", progress=False, figures=False)
    assert shard_bytes(traced) == shard_bytes(loaded)


def test_deterministic_xla_request(monkeypatch):
    import os

    import jax.numpy as jnp

    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=true")
    assert collect.request_deterministic_xla()
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=false")
    assert not collect.request_deterministic_xla()  # an explicit choice is kept
    monkeypatch.setenv("XLA_FLAGS", "")
    jnp.zeros(1).block_until_ready()  # a JAX backend exists now: too late for the flag
    assert not collect.request_deterministic_xla()
    assert os.environ["XLA_FLAGS"] == ""


def test_lazy_gpu_memory_request(monkeypatch):
    import os

    import jax.numpy as jnp
    from jax._src import xla_bridge

    monkeypatch.setenv(collect.PREALLOCATE_ENV, "true")
    assert not collect.request_lazy_gpu_memory()  # the user's choice is kept
    monkeypatch.setenv(collect.PREALLOCATE_ENV, "false")
    assert collect.request_lazy_gpu_memory()
    monkeypatch.delenv(collect.PREALLOCATE_ENV)
    jnp.zeros(1).block_until_ready()  # a JAX backend exists now: too late
    assert not collect.request_lazy_gpu_memory() and collect.PREALLOCATE_ENV not in os.environ
    monkeypatch.setattr(xla_bridge, "_backends", {})  # as before JAX starts
    assert collect.request_lazy_gpu_memory() and os.environ[collect.PREALLOCATE_ENV] == "false"


# --- concurrent writers, damaged manifests, interrupts (issue 14) -------------------------

# The sweep of the subprocess tests: TINY on MuJoCo C, each batch slowed by 1 s so that runs overlap
_SLOW_TINY = """
import dataclasses, sys, time
from foothold import collect, devices, runs, trials
TINY = collect.SweepConfig(n_variants=3, directions_deg=(30.0,), repeats=3, shard_trials=4,
                           trial=dataclasses.replace(trials.TrialConfig(), backend="c"))
def slow(batch, config):
    time.sleep(1.0)
    return trials.run_trials(batch, config)
"""
# One sweep process of the test below: it waits for "go" on stdin, so two start together, and
# exits with the code the CLI would give a run folder in use (75).
_CONCURRENT = _SLOW_TINY + """
max_shards = None if sys.argv[2] == "all" else int(sys.argv[2])
print("ready", flush=True)
sys.stdin.readline()
try:
    collect.collect_primitives(TINY, sys.argv[1], resume=sys.argv[3] == "resume", max_shards=max_shards,
                               progress=False, figures=False, run_batch=slow)
except runs.RunLockedError as exc:
    print(exc, file=sys.stderr)
    sys.exit(exc.exit_code)
"""


@pytest.mark.parametrize("mode", ["resume", "start"])
def test_two_concurrent_runs_end_with_a_correct_manifest(clean_tiny, tmp_path, mode):
    """The issue's races: `--resume` and `--resume --max-shards 1` on one folder at once, and
    two starts on one new folder. One run holds the folder's lock, the other is refused naming
    it (75); the manifest lists exactly the shards on disk, and a last resume ends
    byte-identical to a clean run."""
    import subprocess
    import sys

    assert TINY == collect.SweepConfig(n_variants=3, directions_deg=(30.0,), repeats=3, shard_trials=4,
                                       trial=dataclasses.replace(trials.TrialConfig(), backend="c"))
    out = tmp_path / "shared"
    procs = [subprocess.Popen([sys.executable, "-c", _CONCURRENT, str(out), arg, mode], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for arg in ("all", "1")]
    for proc in procs:
        assert proc.stdout.readline().strip() == "ready"
    for proc in procs:
        proc.stdin.write("go\n")
        proc.stdin.flush()
    results = [proc.communicate(timeout=300) for proc in procs]
    codes = sorted(proc.returncode for proc in procs)
    assert codes == [0, 75], results
    refused = results[[p.returncode for p in procs].index(75)][1]
    winner = procs[[p.returncode for p in procs].index(0)]
    assert f"process {winner.pid} " in refused
    manifest = dataset.read_manifest(out)
    records = dataset.check_manifest(manifest)
    assert sorted(r["name"] for r in records) == sorted(shard_bytes(out))
    assert all(dataset.file_sha256(out / r["name"]) == r["sha256"] for r in records)
    collect.collect_primitives(TINY, out, resume=True, progress=False, figures=False)
    assert shard_bytes(out) == shard_bytes(clean_tiny)
    assert dataset.read_manifest(out)["complete"]


@pytest.mark.parametrize("damage", ["lost", "doubled", "renamed", "counts", "record_counts", "moved"])
def test_resume_repairs_a_damaged_manifest(clean_tiny, tmp_path, damage):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(clean_tiny, out)
    manifest = dataset.read_manifest(out)
    if damage == "lost":  # the record the race dropped
        del manifest["shards"][1]
    elif damage == "doubled":
        manifest["shards"].append(dict(manifest["shards"][0]))
    elif damage == "renamed":  # a name that would lead out of the folder
        manifest["shards"][2]["name"] = "../" + manifest["shards"][2]["name"]
    elif damage == "record_counts":  # the checksum still matches, the record's counts do not
        manifest["shards"][0]["n_nonfinite"] = 1
    elif damage == "moved":  # shard 0's file and record put in the place of shard 1
        (out / dataset.shard_name(1)).write_bytes((out / dataset.shard_name(0)).read_bytes())
        manifest["shards"][1] = {**manifest["shards"][0], "index": 1, "name": dataset.shard_name(1)}
    else:
        manifest["counts"]["trials"] += 1
    (out / dataset.MANIFEST_NAME).write_text(json.dumps(manifest))
    with pytest.raises(dataset.DatasetError):
        dataset.load_samples(out)
    collect.collect_primitives(TINY, out, resume=True, progress=False, figures=False)
    assert shard_bytes(out) == shard_bytes(clean_tiny)
    assert dataset.load_samples(out)["slippage"].size == 9 * 6


def test_refused_resume_leaves_every_file_byte_identical(clean_tiny, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(clean_tiny, out)
    manifest = dataset.read_manifest(out)
    manifest["engine"] = "mujoco-c/old"
    (out / dataset.MANIFEST_NAME).write_text(json.dumps(manifest))
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    for refused in (lambda: collect.collect_primitives(TINY, out, resume=True, progress=False),
                    lambda: collect.collect_primitives(dataclasses.replace(TINY, seed=7), out, resume=True),
                    lambda: collect.collect_primitives(TINY, out, progress=False)):
        with pytest.raises(runs.RunError):
            refused()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_cli_refuses_a_folder_in_use_and_reports_a_ctrl_c(tmp_path, capsys, monkeypatch, fake_run_trials):
    """Another process's lock: exit 75 naming it, nothing changed. Ctrl-C: one line, exit 130,
    saying what was kept and how to resume; the resume then finishes the sweep."""
    import subprocess
    import sys

    out = tmp_path / "quick"
    args = ["collect", "primitives", "--preset", "quick", "--out", str(out), "--backend", "c", "--no-progress"]
    calls = []

    def interrupted_on_the_second_batch(batch, config):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return fake_run_trials(batch, config)

    # the sweep starts a batch's trials (trials.start_trials) and finishes them later
    # (trials.finish_trials), planning the next batch in between
    monkeypatch.setattr(trials, "start_trials", lambda batch, config: (batch, config))
    monkeypatch.setattr(trials, "finish_trials", lambda started: interrupted_on_the_second_batch(*started))
    monkeypatch.setattr(collect, "write_figures", lambda out: [])
    assert cli.main(args) == cli.EXIT_INTERRUPT
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "interrupted (Ctrl-C)" in err and "keeps 1 of 2 shards" in err
    assert err.strip().endswith("--no-progress --resume")
    assert len(shard_bytes(out)) == 1

    holder = subprocess.Popen([sys.executable, "-c", "import sys; from foothold import runs; "
                               "runs.lock_run_folder(sys.argv[1]); print('locked', flush=True); sys.stdin.read()",
                               str(out)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        before = {p.name: p.read_bytes() for p in out.iterdir() if p.name != runs.LOCK_NAME}
        assert cli.main([*args, "--resume"]) == 75
        err = capsys.readouterr().err
        assert f"in use by process {holder.pid} " in err and len(err.strip().splitlines()) == 1
        assert {p.name: p.read_bytes() for p in out.iterdir() if p.name != runs.LOCK_NAME} == before
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    monkeypatch.setattr(trials, "finish_trials", lambda started: fake_run_trials(*started))
    assert cli.main([*args, "--resume"]) == 0
    assert dataset.read_manifest(out)["complete"] and len(shard_bytes(out)) == 2


def test_sigint_during_a_real_sweep_ends_in_one_line(tmp_path):
    """A real Ctrl-C (SIGINT to the `foothold` process) once the first shard is recorded."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "quick"
    # Python's own Ctrl-C handler even where this test runs with SIGINT ignored (a background job)
    foothold = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
                "from foothold.cli import main; sys.exit(main(sys.argv[1:]))")
    args = [sys.executable, "-c", foothold, "collect", "primitives", "--preset", "quick",
            "--out", str(out), "--backend", "c", "--no-progress"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and proc.poll() is None:
        manifest = out / dataset.MANIFEST_NAME
        try:
            if json.loads(manifest.read_text())["shards"]:
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.skip("the sweep finished before the signal arrived")
    assert proc.returncode == cli.EXIT_INTERRUPT, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("foothold: interrupted (Ctrl-C)") and "--resume" in last
    # what was kept is consistent (the resume itself is tested in-process above)
    assert dataset.check_manifest(dataset.read_manifest(out))
    assert (out / runs.LOCK_NAME).read_text() == ""  # released on the way out


# A Ctrl-C whose handler runs inside a garbage-collector callback (as JAX's runs at every
# collection): Python prints the KeyboardInterrupt as "Exception ignored" and drops it.
_CTRL_C_IN_GC = """
import gc, os, signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)
manifest, sent = os.path.join(sys.argv[1], "manifest.json"), []
def callback(phase, info):
    if phase == "start" and not sent and os.path.exists(manifest):  # the sweep has begun
        sent.append(1)
        signal.raise_signal(signal.SIGINT)
        for _ in range(1000):  # the handler runs here, inside the callback
            pass
gc.callbacks.append(callback)
from foothold.cli import main
sys.exit(main(sys.argv[2:]))
"""


def test_a_ctrl_c_that_a_gc_callback_dropped_still_stops_the_sweep(tmp_path):
    import subprocess

    out = tmp_path / "quick"
    args = [sys.executable, "-c", _CTRL_C_IN_GC, str(out), "collect", "primitives", "--preset", "quick",
            "--out", str(out), "--backend", "c", "--no-progress"]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert proc.returncode == cli.EXIT_INTERRUPT, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and "Exception ignored" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("foothold: interrupted (Ctrl-C)") and "--resume" in last
    assert not dataset.read_manifest(out)["complete"]  # stopped where it was, not at the end
    assert not (out / "labels.json").exists()


# --- several processes, several devices (issue 18) ----------------------------------------

_GROUP_MEMBER = _SLOW_TINY + """
group = devices.ProcessGroup(coordinator=sys.argv[2], num_processes=2, process_id=int(sys.argv[3]))
collect.collect_primitives(TINY, sys.argv[1], progress=False, figures=False, run_batch=slow, processes=group)
"""


def _free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        return sock.getsockname()[1]


def test_a_sweep_run_as_two_processes_ends_with_the_shards_of_one(clean_tiny, tmp_path):
    """Two local processes and a coordinator on localhost (jax.distributed) share one run
    folder: process 0 computes shards 0 and 2, process 1 shard 1, into one manifest; while they
    run, the folder refuses any other writer; at the end the shards are byte-identical to one
    process's, and a resume by one process finds nothing left to do."""
    import subprocess
    import sys
    import time

    out = tmp_path / "two"
    coordinator = f"localhost:{_free_port()}"
    procs = [subprocess.Popen([sys.executable, "-c", _GROUP_MEMBER, str(out), coordinator, str(i)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (0, 1)]
    refused = None
    deadline = time.monotonic() + 240
    while refused is None and time.monotonic() < deadline and all(p.poll() is None for p in procs):
        try:
            if len(json.loads((out / dataset.MANIFEST_NAME).read_text()).get("processes", [])) == 2:
                with pytest.raises(runs.RunLockedError) as refused:
                    runs.RunLock.acquire(out)
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    results = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], results
    assert refused is not None and "in use by process" in str(refused.value)
    assert shard_bytes(out) == shard_bytes(clean_tiny)
    manifest = dataset.read_manifest(out)
    assert manifest["complete"] and dataset.check_manifest(manifest)
    assert [p["process_id"] for p in manifest["processes"]] == [0, 1]
    assert manifest["mesh"]["n_processes"] == 2 and manifest["mesh"]["n_devices"] == 2
    assert {name: t["process"] for name, t in manifest["timing"].items()} == {
        dataset.shard_name(0): 0, dataset.shard_name(1): 1, dataset.shard_name(2): 0}
    assert (out / runs.LOCK_NAME).read_text() == ""  # released cleanly
    collect.collect_primitives(TINY, out, resume=True, progress=False, figures=False)
    assert shard_bytes(out) == shard_bytes(clean_tiny)


def test_cli_names_a_bad_process_flag(tmp_path, capsys):
    base = ["collect", "primitives", "--preset", "quick", "--out", str(tmp_path / "x"), "--backend", "c"]
    for extra, flag in ((["--num-processes", "2"], "--coordinator"),
                        (["--num-processes", "2", "--coordinator", "localhost:1", "--process-id", "2"],
                         "--process-id"),
                        (["--num-processes", "0"], "--num-processes"),
                        (["--shard-trials", "0"], "--shard-trials")):
        assert cli.main([*base, *extra]) == 2
        err = capsys.readouterr().err
        assert flag in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "x").exists()


def test_shard_size_from_device_memory():
    """As few equal shards as the devices hold, at least two (the host plans one while the
    devices run the other) where each device keeps PIPELINE_MIN_TRIALS per shard, one for each
    process at least, a multiple of the device count, never more than memory allows."""
    size = collect.shard_trials_for_memory
    assert size(35_840, 1, 130_000) == 17_920  # memory is no limit: two shards
    assert size(35_840, 1, 10_000) == 8_960  # four shards of what memory holds
    assert size(35_840, 3, 5_000) == 11_949  # three shards, a multiple of three devices
    assert size(2 * collect.PIPELINE_MIN_TRIALS, 1, 10**6) == collect.PIPELINE_MIN_TRIALS
    assert size(5_600, 1, 100_000) == 5_600  # too few trials to keep a GPU filled in two shards
    assert size(35_840, 4, 100_000) == 35_840  # the same over four devices
    assert size(32, 2, 100) == 32
    assert size(5_600, 1, 100_000, 2) == 2_800  # a shard for each of two processes
    assert size(35_840, 1, 130_000, 2) == 8_960  # and two each where the shards stay large
    assert size(1, 1, 5, 2) == 1
    assert size(1, 1, 5) == 1
    assert size(10, 1, 3) == 3  # 4 shards of at most 3
    for n_trials, n_devices, per_device in ((35_840, 2, 4321), (5_600, 3, 700), (33, 4, 5)):
        got = size(n_trials, n_devices, per_device)
        assert got % n_devices == 0 and got <= n_devices * per_device
        if n_trials >= collect.PIPELINE_SHARDS * collect.PIPELINE_MIN_TRIALS * n_devices:
            assert -(-n_trials // got) >= collect.PIPELINE_SHARDS
    for bad in (dict(n_trials=0), dict(n_devices=0), dict(worlds_per_device=0), dict(n_processes=0)):
        args = dict(n_trials=10, n_devices=1, worlds_per_device=5) | bad
        with pytest.raises(collect.SweepConfigError, match=next(iter(bad))):
            size(**args)


def test_shard_size_resolution(monkeypatch, tmp_path):
    """'auto': the preset's size where the devices report no memory (XLA:CPU, MuJoCo C), the
    memory's on devices that do; a resumed folder keeps its size."""
    from foothold import devices

    gpu = collect.resolve_backend(collect.PRESETS["gpu"], "mjx")
    assert collect.resolve_shard_trials(collect.resolve_backend(collect.PRESETS["paper"], "c")).shard_trials == 1400
    assert collect.resolve_shard_trials(gpu) == gpu  # XLA:CPU reports no free memory
    monkeypatch.setattr(devices, "free_bytes", lambda device: 8 * 2**30)
    per_world = sim.mjx_world_bytes(trials.world_model(gpu.trial), 950)
    expected = collect.shard_trials_for_memory(gpu.n_trials, 1, devices.batch_for_memory(8 * 2**30, per_world))
    assert collect.resolve_shard_trials(gpu).shard_trials == expected != gpu.shard_trials
    folder = tmp_path / "sweep"
    folder.mkdir()
    runs.atomic_write_json(folder / "config.json", {"kind": "sweep", "config": runs.to_jsonable(
        dataclasses.replace(gpu, shard_trials=4096))})
    assert collect.resolve_shard_trials(gpu, folder, resume=True).shard_trials == 4096
    assert collect.resolve_shard_trials(gpu, folder, resume=False).shard_trials == expected
    assert collect.resolve_shard_trials(dataclasses.replace(gpu, seed=3), folder, resume=True).shard_trials == expected


def test_cli_set_overrides_the_presets_trials(tmp_path, monkeypatch, capsys):
    """`collect primitives --set` reaches the sweep's TrialConfig (and so its config.json and
    hash); a bad override is a one-line error naming it, before any folder is made."""
    seen = {}

    def record(config, out, **kwargs):
        seen["config"] = config
        return out

    base = ["collect", "primitives", "--preset", "quick", "--out", str(tmp_path / "x"), "--backend", "c"]
    assert cli.main([*base, "--set", "nonsense=1"]) == 2
    err = capsys.readouterr().err
    assert "nonsense" in err and len(err.strip().splitlines()) == 1, err
    assert cli.main([*base, "--set", "mjx_gathers=2"]) == 2
    assert "mjx_gathers" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    monkeypatch.setattr(collect, "collect_primitives", record)
    assert cli.main([*base, "--set", "mjx_gathers=1,iterations=20"]) == 0
    expected = collect.preset("quick").trial.with_overrides(mjx_gathers=True, iterations=20)
    assert seen["config"].trial == expected and seen["config"].trial.sim.mjx_gathers is True
    assert cli.main(base) == 0
    assert seen["config"].trial == collect.preset("quick").trial
