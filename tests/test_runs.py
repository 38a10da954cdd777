"""Run folders (foothold.runs): the per-folder lock, stale locks, refusals that change nothing,
--out paths, atomic writes."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys

import pytest

from foothold import runs

# Holds a run folder's lock in another process until its stdin closes (or it is killed).
_HOLDER = """
import sys
from foothold import runs
runs.lock_run_folder(sys.argv[1])
print("locked", flush=True)
sys.stdin.read()
"""


@pytest.fixture
def holder():
    """Starts a process that holds the lock of a folder; yields a function folder -> Popen."""
    started = []

    def start(folder):
        folder.mkdir(parents=True, exist_ok=True)
        proc = subprocess.Popen([sys.executable, "-c", _HOLDER, str(folder)], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        started.append(proc)
        assert proc.stdout.readline().strip() == "locked"
        return proc

    yield start
    for proc in started:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=30)


def folder_bytes(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def test_a_second_writer_is_refused_naming_the_holder(tmp_path, holder):
    out = tmp_path / "run"
    proc = holder(out)
    record = json.loads((out / runs.LOCK_NAME).read_text())
    assert record["pid"] == proc.pid
    with pytest.raises(runs.RunLockedError, match=f"process {proc.pid} ") as info:
        runs.prepare_run(out, {"a": 1}, kind="test")
    assert info.value.holder["pid"] == proc.pid and info.value.exit_code == 75
    assert not (out / "config.json").exists()  # refused before anything was written
    proc.stdin.close()  # the holder releases cleanly: its record is emptied
    proc.wait(timeout=30)
    assert (out / runs.LOCK_NAME).read_text() == ""
    runs.locked_stage(runs.prepare_run)(out, {"a": 1}, kind="test")
    assert "took_over_stale_lock" not in json.loads((out / "meta.json").read_text())


def test_a_stale_lock_of_a_killed_process_is_taken_over(tmp_path, holder):
    out = tmp_path / "run"
    proc = holder(out)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert json.loads((out / runs.LOCK_NAME).read_text())["pid"] == proc.pid  # left behind

    @runs.locked_stage
    def stage():
        runs.prepare_run(out, {"a": 1}, kind="test")
        assert runs.RunLock.holds(out)
        return json.loads((out / runs.LOCK_NAME).read_text())

    assert stage()["pid"] == os.getpid()  # the record now names this process
    assert not runs.RunLock.holds(out) and (out / runs.LOCK_NAME).read_text() == ""
    meta = json.loads((out / "meta.json").read_text())
    assert meta["took_over_stale_lock"]["pid"] == proc.pid and meta["pid"] == os.getpid()


def test_lock_is_held_for_the_whole_stage_and_released_on_errors(tmp_path):
    out = tmp_path / "run"

    @runs.locked_stage
    def inner():
        runs.prepare_run(out, {"a": 1}, kind="test", resume=True)  # re-entrant: counted
        assert runs.RunLock.holds(out)

    @runs.locked_stage
    def outer(fail):
        runs.prepare_run(out, {"a": 1}, kind="test", resume=True)
        inner()
        assert runs.RunLock.holds(out)  # the inner stage released only its own hold
        if fail:
            raise KeyboardInterrupt

    outer(False)
    assert not runs.RunLock.holds(out)
    with pytest.raises(KeyboardInterrupt):
        outer(True)
    assert not runs.RunLock.holds(out) and (out / runs.LOCK_NAME).read_text() == ""


def test_config_differences_name_each_changed_absent_or_new_field():
    old = {"trial": {"sim": {"mjx_gathers": False, "dt": 0.002}, "seed": 1}, "gone": [1, 2]}
    new = {"trial": {"sim": {"mjx_gathers": True, "dt": 0.002}, "seed": 1}, "added": "x"}
    assert runs.config_differences(old, new) == [
        "added: absent in the folder, 'x' now", "gone: [1, 2] in the folder, absent now",
        "trial.sim.mjx_gathers: False in the folder, True now"]
    assert runs.config_differences(old, old) == []
    many_old, many_new = {str(i): i for i in range(9)}, {str(i): -i - 1 for i in range(9)}
    listed = runs.config_differences(many_old, many_new, limit=3)
    assert listed[:3] == ["0: 0 in the folder, -1 now", "1: 1 in the folder, -2 now", "2: 2 in the folder, -3 now"]
    assert listed[3] == "6 more"
    (line,) = runs.config_differences({"xs": list(range(1000))}, {"xs": list(range(999))})
    assert line.startswith("xs: [0, 1, 2") and len(line) < 160  # a long value is cut


def test_a_sweep_folder_of_another_trial_physics_names_the_setting(tmp_path):
    from foothold import collect

    stage = runs.locked_stage(runs.prepare_run)
    config = collect.preset("quick")
    out = stage(tmp_path / "run", config, kind="sweep")
    changed = dataclasses.replace(config, trial=config.trial.with_overrides(mjx_gathers=False))
    with pytest.raises(runs.RunError, match=r"differs in trial\.sim\.mjx_gathers: True in the folder, False now"):
        stage(out, changed, kind="sweep", resume=True)


def test_a_group_member_of_another_config_names_the_difference(tmp_path):
    out = tmp_path / "run"

    def body():
        runs.prepare_run(out, {"a": 1, "b": 2}, kind="sweep", group="token")
        with pytest.raises(runs.RunError, match=r"differs in a: 1 in the folder, 3 now\).*same command"):
            runs.join_run(out, {"a": 3, "b": 2}, kind="sweep", group="token")

    runs.locked_stage(body)()
    assert not runs.RunLock.holds(out)


def test_a_refused_rerun_leaves_every_file_byte_identical(tmp_path):
    out = tmp_path / "run"
    stage = runs.locked_stage(runs.prepare_run)
    stage(out, {"a": 1}, kind="sweep")
    before = folder_bytes(out)
    with pytest.raises(runs.RunError, match=r"another config .*differs in a: 1 in the folder, 2 now"):
        stage(out, {"a": 2}, kind="sweep")
    with pytest.raises(runs.RunError, match="--resume"):
        stage(out, {"a": 1}, kind="sweep", refuse_rerun=True)

    def check(folder):
        raise runs.RunError("the stage's own check refuses")

    with pytest.raises(runs.RunError, match="own check"):
        stage(out, {"a": 1}, kind="sweep", resume=True, check=check)
    (out / "meta.json").write_text("{not json")
    before["meta.json"] = (out / "meta.json").read_bytes()
    with pytest.raises(runs.RunError, match="not readable JSON"):
        stage(out, {"a": 1}, kind="sweep", resume=True)
    assert folder_bytes(out) == before
    assert not runs.RunLock.holds(out)


def test_out_paths_that_cannot_be_run_folders(tmp_path, monkeypatch):
    (tmp_path / "file").write_text("x")
    with pytest.raises(runs.RunError, match="is a file"):
        runs.check_out_folder(tmp_path / "file")
    with pytest.raises(runs.RunError, match="lies under"):
        runs.check_out_folder(tmp_path / "file" / "deeper" / "run")
    with pytest.raises(runs.RunError, match="is a folder"):
        runs.check_out_file(tmp_path, (".png",))
    with pytest.raises(runs.RunError, match=".png"):
        runs.check_out_file(tmp_path / "picture.jpg", (".png",))
    assert runs.check_out_folder(tmp_path / "new" / "run") == tmp_path / "new" / "run"
    # a read-only folder (simulated: these tests may run as root, who may write anywhere)
    monkeypatch.setattr(os, "access", lambda path, mode: False)
    with pytest.raises(runs.RunError, match="not writable"):
        runs.prepare_run(tmp_path / "ro", {"a": 1}, kind="test")
    assert not (tmp_path / "ro").exists()


def test_atomic_write_refuses_a_folder_and_leaves_no_temporary(tmp_path, monkeypatch):
    with pytest.raises(IsADirectoryError):
        runs.atomic_write_bytes(tmp_path, b"x")
    (tmp_path / "a.json").write_text("old")

    def disk_full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", disk_full)
    with pytest.raises(OSError, match="No space"):
        runs.atomic_write_json(tmp_path / "a.json", {"new": 1})
    assert (tmp_path / "a.json").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_describe_kept(tmp_path):
    assert "nothing was written" in runs.describe_kept(tmp_path / "none")
    (tmp_path / "manifest.json").write_text(json.dumps({"shards": [{}], "n_shards": 2}))
    assert "keeps 1 of 2 shards" in runs.describe_kept(tmp_path)
