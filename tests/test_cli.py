"""The one place the `foothold` command ends (foothold.cli.main): exit codes, one-line messages
that name the flag, say what was kept and how to continue."""

from __future__ import annotations

import errno
import os
import signal

import pytest

from foothold import cli, runs


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _fail_with(monkeypatch, exc):
    from foothold import terrain_report

    def fails(config):
        runs.prepare_run(config.out, config, kind="terrain-show")  # a run folder was started
        raise exc

    monkeypatch.setattr(terrain_report, "terrain_show", runs.locked_stage(fails))


SHOW = ["terrain", "show", "--terrain", "terrains/rough_default.npy"]


@pytest.mark.parametrize("exc, code, words", [
    (OSError(errno.ENOSPC, "No space left on device", "runs/x/.q_map.npy.tmp"), cli.EXIT_OS,
     "OSError: No space left on device: runs/x/.q_map.npy.tmp"),
    (PermissionError(errno.EACCES, "Permission denied", "runs/x"), cli.EXIT_OS, "PermissionError: Permission denied"),
    (NotADirectoryError(errno.ENOTDIR, "Not a directory", "runs/x/a"), cli.EXIT_OS, "Not a directory"),
    (MemoryError(), cli.EXIT_MEMORY, "out of memory"),
    (KeyboardInterrupt(), cli.EXIT_INTERRUPT, "interrupted (Ctrl-C)"),
    (cli.Terminated(), cli.EXIT_TERMINATED, "terminated (SIGTERM)"),
])
def test_os_errors_memory_and_interrupts_end_in_one_line(tmp_path, monkeypatch, capsys, exc, code, words):
    _fail_with(monkeypatch, exc)
    out = tmp_path / "show"
    assert cli.main([*SHOW, "--out", str(out)]) == code
    line = one_line(capsys.readouterr().err)
    assert words in line
    assert f"{out} keeps 2 finished file(s)" in line  # config.json and meta.json
    assert line.endswith(f"to continue, run: foothold terrain show --terrain terrains/rough_default.npy --out {out}")
    assert (out / runs.LOCK_NAME).read_text() == ""  # the lock was released on the way out


def test_a_real_sigterm_stops_the_command_the_way_ctrl_c_does(tmp_path, monkeypatch, capsys):
    from foothold import terrain_report

    def signalled(config):
        runs.prepare_run(config.out, config, kind="terrain-show")
        os.kill(os.getpid(), signal.SIGTERM)
        raise AssertionError("SIGTERM did not stop the command")

    monkeypatch.setattr(terrain_report, "terrain_show", runs.locked_stage(signalled))
    before = signal.getsignal(signal.SIGTERM)
    assert cli.main([*SHOW, "--out", str(tmp_path / "show")]) == cli.EXIT_TERMINATED
    assert "terminated (SIGTERM)" in one_line(capsys.readouterr().err)
    assert signal.getsignal(signal.SIGTERM) is before  # the command's handler is gone again


def test_a_resumable_command_is_told_to_resume(tmp_path, monkeypatch, capsys):
    from foothold import collect

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(collect, "collect_primitives", interrupted)
    argv = ["collect", "primitives", "--out", str(tmp_path / "none"), "--backend", "c"]
    assert cli.main(argv) == cli.EXIT_INTERRUPT
    line = one_line(capsys.readouterr().err)
    assert "nothing was written" in line and line.endswith("--backend c --resume")


def test_named_errors_name_the_flag_that_set_the_field(tmp_path, capsys):
    out = str(tmp_path / "x")
    cases = [
        (["collect", "primitives", "--out", out, "--seed", "-1"], "--seed: seed must be in [0, 4294967295], got -1"),
        (["collect", "primitives", "--out", out, "--max-shards", "-2", "--backend", "c"], "--max-shards: max_shards"),
        (["terrain", "gallery", "--out", out + ".png", "--rotation", "30"], "--rotation: rotation must be a multiple"),
        (["terrain", "gallery", "--out", out + ".png", "--height", "inf"], "--height: height must be finite"),
        (["fit", "--data", out, "--out", out, "--population", "2"], "--population: population must be in [4, "),
        (["fit", "--data", out, "--out", out, "--genes", "0,4"], "--genes: n_genes must be in [1, "),
    ]
    for argv, message in cases:
        assert cli.main(argv) == 2, argv
        assert message in one_line(capsys.readouterr().err)
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.png").exists()


def test_a_field_without_a_flag_is_not_given_one():
    import argparse

    args = argparse.Namespace(leaf_parser=cli.build_parser()._subparsers._group_actions[0].choices["fit"])
    assert cli._flag_of(args, "n_genes") == "--genes" and cli._flag_of(args, "refine_steps") == "--refine-steps"
    assert cli._flag_of(args, "q_threshold") is None and cli._flag_of(args, None) is None
