"""benchmarks/_common.py: the helpers the benchmark scripts share (loaded by the bench_common
fixture from its file), and the scripts' refusal of a bad --set before any work."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import types

import numpy as np
import pytest

from foothold import trials

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def test_benchmark_overrides_are_checked_before_any_work(bench_common, tmp_path):
    """--set / --variant of the trial benchmarks: TrialConfig fields (or its SimConfig's) as
    numbers or words; a malformed item, an unknown field or a value TrialConfig rejects stops
    argument parsing, in the scripts too, before any model is built or any file written."""
    parse_overrides = bench_common.parse_overrides
    assert parse_overrides("joint_limits=0,tolerance=1e-6,mjx_collider=surface,") == dict(
        joint_limits=0, tolerance=1e-6, mjx_collider="surface")
    assert parse_overrides("") == {}
    for text, message in [("joint_limits", "not NAME=VALUE"), ("iterations=", "not NAME=VALUE"),
                          ("foo=1", "no field"), ("mjx_contacts=3", "must be 2 or 4"),
                          ("step_length=0.5", "step_length must be in")]:
        with pytest.raises(argparse.ArgumentTypeError, match=message):
            parse_overrides(text)
    parser = argparse.ArgumentParser()
    parser.add_argument("--set", type=bench_common.override_text)
    assert parser.parse_args(["--set", "mjx_contacts=4"]).set == "mjx_contacts=4"
    with pytest.raises(SystemExit):  # argparse's usage error
        parser.parse_args(["--set", "foo=1"])
    for script, args in (("bench_trials.py", ["--backend", "c"]), ("bench_step_parts.py", [])):
        run = subprocess.run([sys.executable, str(BENCHMARKS / script), *args, "--set", "foo=1",
                              "--out-dir", str(tmp_path)], capture_output=True, text=True, timeout=300)
        assert run.returncode == 2 and "no field" in run.stderr, (script, run.stderr[-500:])
    assert not any(tmp_path.iterdir())


def test_batches_are_seeded_primitive_trials(bench_common):
    """make_batch and sweep_sample: valid trial batches, the same for the same seed."""
    a, b = bench_common.make_batch(9, seed=3), bench_common.make_batch(9, seed=3)
    for batch in (a, bench_common.sweep_sample(9, seed=3)[1]):
        checked = trials.validate_batch(batch)
        assert checked.heights.shape == (9, *trials.WORLD_SHAPE)
    np.testing.assert_array_equal(a.footholds, b.footholds)
    variants, _ = bench_common.sweep_sample(280)
    assert len(set(variants)) == 280  # every primitive variant once


def test_classify_by_features(bench_common):
    """Terrain classes from K1..K3: flat, hole, deep depression, peak/edge, slopes."""
    K = np.array([[0.0, 0.0, 1.57], [-0.01, 0.02, 1.6], [-0.04, 0.05, 1.6], [0.01, 0.02, 1.6],
                  [0.0, 0.01, 1.2], [0.0, 0.01, 2.0]])
    result = types.SimpleNamespace(features=K[None])  # classify reads only the features
    assert bench_common.classify(None, result).tolist() == [[
        "flat", "hole", "deep depression", "peak/edge", "slope away", "slope into"]]
    assert bench_common.classify(None, result, split_deep=False)[0, 2] == "hole"
    assert bench_common.device_name("c").startswith("cpu-")


def test_acceptance_reports_are_written_and_printed_without_their_metadata(bench_common, tmp_path, capsys):
    out = bench_common.write_acceptance({"rho": 0.98, "meta": {"host": "x"}}, "ignored", tmp_path / "r.json",
                                        meta_key="meta")
    assert out == tmp_path / "r.json"
    assert json.loads(out.read_text()) == {"rho": 0.98, "meta": {"host": "x"}}
    printed = capsys.readouterr().out
    assert '"rho": 0.98' in printed and "host" not in printed and f"wrote {out}" in printed


def test_array_digest_is_the_bytes_in_order(bench_common):
    """array_digest: the sha256 of the arrays' C-order bytes one after the other, so a
    transposed view, another order or one changed bit gives another digest."""
    import hashlib

    a, b = np.arange(6, dtype=np.float32).reshape(2, 3), np.ones(2, np.int32)
    want = hashlib.sha256(a.tobytes() + b.tobytes()).hexdigest()[:16]
    assert bench_common.array_digest(a, b) == want
    assert bench_common.array_digest(a.T) == hashlib.sha256(np.ascontiguousarray(a.T).tobytes()).hexdigest()[:16]
    assert bench_common.array_digest(b, a) != want
    flipped = a.copy()
    flipped.view(np.uint32)[0, 0] ^= 1
    assert bench_common.array_digest(flipped, b) != want


def test_time_program_times_the_compiled_call_apart_from_compiling(bench_common):
    """time_program: lowering and compiling timed apart, the first call's output returned, and
    the fastest of the later calls divided by the rounds one call runs."""
    import jax
    import jax.numpy as jnp

    calls = []

    def fn(x):
        jax.debug.callback(lambda: calls.append(1))
        return jax.lax.scan(lambda c, _: (c * 2.0, None), x, None, 3)[0]

    timing, out = bench_common.time_program(jax.jit(fn), (jnp.ones(4),), rounds=3, calls=4)
    np.testing.assert_array_equal(np.asarray(out), 8.0 * np.ones(4))
    assert len(calls) == 5  # the first call and four timed ones, each run once
    assert set(timing) == {"lower_s", "compile_s", "per_round_us"}
    assert timing["lower_s"] >= 0 and timing["compile_s"] >= 0 and timing["per_round_us"] > 0


def test_swap_agreement_bootstraps_over_trials_and_refuses_a_bad_variant(tmp_path):
    """benchmarks/swap_agreement.py: Spearman over the feet ok in every run, with a bootstrap
    that resamples whole trials (identical slippage: 1 in every resample; noise: an interval
    below 1; feet not ok are left out), its figure is drawn, and a bad --variant stops it
    before any work."""
    sys.path.insert(0, str(BENCHMARKS))
    import swap_agreement

    rng = np.random.default_rng(0)
    a = rng.random((40, 6))
    ok = np.ones(a.shape, bool)
    ok[3], ok[5, 2] = False, False
    same = swap_agreement.agreement(a, a, ok)
    assert same == pytest.approx({"spearman": 1.0, "p5": 1.0, "p95": 1.0, "max_abs_diff": 0.0})
    noisy = swap_agreement.agreement(a, a + rng.normal(0, 0.2, a.shape), ok)
    assert 0.5 < noisy["p5"] < noisy["p95"] < 1 and noisy["spearman"] < 1
    far = a.copy()
    far[3], far[5, 2] = 100.0, -100.0
    assert swap_agreement.agreement(a, far, ok) == pytest.approx(same)
    from matplotlib import image

    from foothold import plots

    picture = tmp_path / "agreement.png"  # the script's figure: one log-log panel per run
    plots.slippage_agreement(a[ok], {"MuJoCo C": far[ok], "mjx_newton=1": a[ok] * 1.01, "x": a[ok]}, picture)
    pixels = image.imread(picture)
    assert pixels.shape[1] > 2.5 * pixels.shape[0] and pixels[..., :3].std() > 0.05  # three panels side by side
    out = tmp_path / "agreement.json"
    run = subprocess.run([sys.executable, str(BENCHMARKS / "swap_agreement.py"), "--variant", "foo=1",
                          "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 2 and "no field" in run.stderr and not out.exists()


def test_triton_compile_parts_reads_kernels_ttir_and_pass_timings():
    """benchmarks/triton_compile_parts.py (no GPU, no triton package needed for this part): each
    Pallas kernel lowered for CUDA is one Triton custom call whose IR prints as TTIR text, and
    MLIR's pass-timing report is read into its longest passes (the totals left out)."""
    sys.path.insert(0, str(BENCHMARKS))
    import triton_compile_parts as parts

    fn, args = parts.kernel_cases(batch=8)["tree_solve"]
    (text, warps), = parts.triton_ir(fn, args)
    assert "tt.func" in text and text.count("tt.load") > 20 and "tt.store" in text and warps == 1
    report = ("  ----Wall Time----  ----Name----\n    9.5000 (100.0%)  Total\n    8.0290 ( 84.5%)  TritonGPUCoalesce\n"
              "    0.4157 (  4.4%)  Rest\n    0.2000 (  2.1%)  TritonGPURemoveLayoutConversions\n"
              "    0.0300 (  0.3%)  Canonicalizer\n")
    assert parts.passes(report, top=2) == [{"pass": "TritonGPUCoalesce", "s": 8.029},
                                           {"pass": "TritonGPURemoveLayoutConversions", "s": 0.2}]
