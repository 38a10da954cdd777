"""foothold bench (foothold.bench, bench_stages): records and their files, ratio records, the
generated tables and the doc blocks they rewrite, the command on a small stage, and the
checked-in record files (every record well formed, the docs' tables up to date)."""

from __future__ import annotations

import json

import pytest

from foothold import bench, bench_stages, cli, devices, runs

META = {"git_revision": "abc1234", "versions": {"jax": "x"}, "started": "2026-12-16T00:00:00+00:00"}


def _rows():
    T = bench_stages.Timing
    return [T("a_fast", "cpu-x86_64-2cores", 8, 1.5, 0.5, 40.0, "env-steps/s", {"k": 1}),
            T("a_slow", "cpu-x86_64-2cores", 8, None, 2.0, 10.0, "env-steps/s", {"k": 2}, {"iterations": 5}),
            bench_stages.Ratio("a_fast_vs_slow", "a_fast", "a_slow")]


def test_records_carry_every_field_and_ratios_are_records_of_their_own():
    records = bench.records_of(_rows(), meta=META, cache=None)
    assert [r["name"] for r in records] == ["a_fast", "a_slow", "a_fast_vs_slow"]
    for r in records:
        assert set(bench.RECORD_KEYS) <= set(r)
        assert r["git_revision"] == "abc1234" and r["timestamp"] == META["started"]
    ratio = records[2]
    assert ratio["unit"] == "ratio" and ratio["throughput"] == pytest.approx(4.0)
    assert ratio["peers"] == ["a_fast", "a_slow"] and ratio["compile_s"] is None
    assert records[1]["overrides"] == {"iterations": 5}
    assert bench.records_of(_rows(), meta=META)[0]["config_hash"] == records[0]["config_hash"]


def test_peers_timed_in_turn_give_the_ratio_of_each_pair_too():
    T = bench_stages.Timing  # 800 steps in 2 s (median of 1, 2, 4 s) against 400 in 1 s
    rows = [T("a", "cpu-x86_64-2cores", 8, None, 2.0, 400.0, "env-steps/s", extra={"times_s": [1.0, 2.0, 4.0]}),
            T("b", "cpu-x86_64-2cores", 8, None, 1.0, 400.0, "env-steps/s", extra={"times_s": [2.0, 1.0, 1.0]}),
            T("c", "cpu-x86_64-2cores", 8, None, 1.0, 400.0, "env-steps/s", extra={"times_s": [1.0, 1.0]}),
            bench_stages.Ratio("a_vs_b", "a", "b"), bench_stages.Ratio("a_vs_c", "a", "c")]
    records = {r["name"]: r for r in bench.records_of(rows, meta=META)}
    assert records["a_vs_b"]["throughput"] == pytest.approx(1.0)  # the quotient of the medians
    assert records["a_vs_b"]["extra"] == {"pair_ratios": [4.0, 1.0, 0.5], "median_of_pair_ratios": 1.0}
    assert "extra" not in records["a_vs_c"]  # not as many times of each: not timed in turn


def test_record_files_are_appended_per_device(tmp_path):
    first = bench.records_of(_rows(), meta=META)
    other = dict(first[0], device="NVIDIA-H100-80GB-HBM3")
    paths = bench.append_records(tmp_path, [*first, other])
    assert sorted(p.name for p in paths) == ["NVIDIA-H100-80GB-HBM3.json", "cpu-x86_64-2cores.json"]
    bench.append_records(tmp_path, first[:1])
    assert len(bench.read_records(tmp_path / "cpu-x86_64-2cores.json")) == 4
    assert len(bench.all_records(tmp_path)) == 5
    with pytest.raises(bench.BenchError, match="cannot name a file"):
        bench.append_records(tmp_path, [dict(first[0], device="../x")])
    (tmp_path / "broken.json").write_text('{"not": "a list"}')
    with pytest.raises(bench.BenchError, match="JSON list"):
        bench.all_records(tmp_path)
    with pytest.raises(bench.BenchError, match="missing"):
        bench.check_record({"name": "x"})


def test_latest_and_tables():
    old = bench.records_of(_rows(), meta=META)
    new = bench.records_of(_rows(), meta={**META, "started": "2026-12-17T00:00:00+00:00", "git_revision": "def5678"})
    defaults = bench.latest([*old, *new], with_overrides=False)
    assert {r["name"] for r in defaults} == {"a_fast", "a_fast_vs_slow"}  # a_slow had overrides
    assert all(r["git_revision"] == "def5678" for r in defaults)
    every = bench.latest([*old, *new], with_overrides=True)
    assert {r["name"] for r in every} == {"a_fast", "a_slow", "a_fast_vs_slow"}
    text = bench.table(every, ["a_slow", "a_fast", "a_fast_vs_slow"], overrides_column=True)
    lines = text.splitlines()
    assert lines[0].startswith("| name | device |") and "overrides" in lines[0]
    assert lines[2].startswith("| `a_slow` |") and "iterations=5" in lines[2]
    assert "| 4 | ratio |" in lines[4] and "def5678" in lines[4]


def test_doc_blocks_are_rewritten_in_place(tmp_path):
    text = "# t\n\n<!-- bench:begin summary -->\nstale\n<!-- bench:end summary -->\nafter\n"
    new = bench.rewrite_block(text, "summary", "fresh table\n")
    assert new == "# t\n\n<!-- bench:begin summary -->\nfresh table\n<!-- bench:end summary -->\nafter\n"
    assert bench.rewrite_block(new, "summary", "fresh table") == new
    for broken in ("no block", text + text):
        with pytest.raises(bench.BenchError, match="exactly one block"):
            bench.rewrite_block(broken, "summary", "x")
    root = tmp_path / "root"
    (root / "docs" / "design").mkdir(parents=True)
    (root / "README.md").write_text(text)
    (root / "docs/design/physics.md").write_text("<!-- bench:begin physics -->\n<!-- bench:end physics -->\n")
    results = tmp_path / "results"
    bench.append_records(results, bench.records_of([bench_stages.Timing(
        "trials_mjx_physics", "cpu-x86_64-2cores", 32, 30.0, 5.0, 6000.0, "env-steps/s", {})], meta=META))
    bench.write_docs(results, root)
    assert "`trials_mjx_physics`" in (root / "README.md").read_text()
    assert "| defaults |" in (root / "docs/design/physics.md").read_text()


def test_cli_stages_are_the_benchmarks():
    assert cli.BENCH_STAGES == tuple(bench_stages.STAGES)
    assert cli.BENCH_DEFAULT_STAGES == bench_stages.DEFAULT_STAGES


def test_bench_command_writes_records_of_a_stage(tmp_path, capsys):
    assert cli.main(["bench", "--quick", "--stage", "features", "--repeats", "2", "--out-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "`features_jit_vs_numpy`" in out
    records = bench.read_records(tmp_path / f"{devices.device_kind(None)}.json")
    names = [r["name"] for r in records]
    assert names == ["features_numpy", "features_jit", "features_jit_checked", "features_jit_vs_numpy",
                     "features_jit_checked_vs_numpy"]
    jit = records[1]
    assert jit["compile_s"] >= 0 and jit["run_s"] > 0
    assert jit["throughput"] == pytest.approx(1 / jit["run_s"], rel=1e-5)  # run_s is kept to 6 digits
    assert records[3]["throughput"] == pytest.approx(records[1]["throughput"] / records[0]["throughput"])
    assert jit["extra"]["max_abs_error_vs_numpy"]["k1_m"] < 1e-5
    assert jit["extra"]["host_cpu"] == runs.cpu_model() and runs.cpu_model()  # hosts of one kind differ


def test_walk_stage_walks_with_the_overrides_physics(monkeypatch):
    """--set's physics fields (mjx_tree=1...) reach the walks' SimConfig on both backends and
    the records; its trial fields, which no walk has, are left out of both."""
    import types

    from foothold import walk, walk_sim

    seen = []

    def run(batch, config, scorers, progress=True):
        seen.append(config)
        return types.SimpleNamespace(env_steps=1000)

    monkeypatch.setattr(walk_sim, "run", run)
    options = bench.BenchOptions(quick=True, overrides={"mjx_tree": True, "iterations": 20, "lift_s": 0.2})
    timings = bench_stages.walk(options)
    assert [t.name for t in timings] == ["walk_c", "walk_mjx"]
    assert {c.backend for c in seen} == {"c", "mjx"}
    default = walk.WalkConfig().sim
    for config in seen:
        assert config.sim.mjx_tree and config.sim.iterations == 20
        assert config.sim.dt == default.dt and config.sim.joint_limits == default.joint_limits
    assert all(t.overrides == {"mjx_tree": True, "iterations": 20} for t in timings)
    bare = bench_stages.walk(bench.BenchOptions(quick=True))
    assert all(t.overrides == {} for t in bare) and seen[-1].sim == default


def test_bench_command_refuses_bad_flags_before_any_work(tmp_path, capsys):
    assert cli.main(["bench", "--batch", "0", "--stage", "trials_c", "--out-dir", str(tmp_path)]) == 2
    assert "--batch" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["bench", "--set", "foo=1", "--out-dir", str(tmp_path)])
    assert not any(tmp_path.iterdir())


def test_checked_in_records_are_well_formed_and_the_docs_tables_current():
    """Every record file is a list of records of its own device kind; README.md and
    docs/design/physics.md hold the tables the records give (run `foothold bench --table`)."""
    files = sorted(bench.RESULTS.glob("*.json"))
    assert files
    for path in files:
        for record in bench.read_records(path):
            assert record["device"] == path.stem
            assert record["git_revision"] or record.get("source")
            if record["unit"] == "ratio":
                assert len(record["peers"]) == 2
    records = bench.all_records(bench.RESULTS)
    for name, (doc, _, _) in bench.DOC_BLOCKS.items():
        text = (bench.ROOT / doc).read_text()
        assert bench.rewrite_block(text, name, bench.block_text(name, records)) == text, \
            f"{doc} is older than benchmarks/results: run `foothold bench --table`"
    json.dumps(records)  # plain JSON values only
