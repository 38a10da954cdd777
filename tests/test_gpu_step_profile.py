"""benchmarks/gpu_step_profile.py's summary of a profiler trace (device events by kernel and HLO op)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import gpu_step_profile  # noqa: E402


def test_busy_time_is_the_union_of_the_spans():
    assert gpu_step_profile.busy_time([]) == 0
    assert gpu_step_profile.busy_time([(0, 10), (5, 12), (20, 25), (21, 22)]) == 17


def test_summarise_counts_device_kernels_only():
    meta = [{"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/host:CPU"}}]
    gpu = [{"ph": "X", "pid": 1, "name": "cholesky", "ts": 0, "dur": 30, "args": {"hlo_op": "cholesky.88"}},
           {"ph": "X", "pid": 1, "name": "fusion", "ts": 20, "dur": 20, "args": {"hlo_op": "fusion.1"}},
           {"ph": "X", "pid": 1, "name": "cholesky", "ts": 60, "dur": 30, "args": {"hlo_op": "cholesky.88"}},
           {"ph": "X", "pid": 1, "name": "fusion", "ts": 95, "dur": 5, "args": {}}]
    host = [{"ph": "X", "pid": 2, "name": "python", "ts": 0, "dur": 1000}]
    out = gpu_step_profile.summarise({"traceEvents": meta + gpu + host}, steps=2)
    assert out["device_processes"] == ["/device:GPU:0"] and out["kernel_events"] == 4
    assert out["span_us"] == 100 and out["busy_us"] == 75 and out["kernel_us"] == 85
    assert out["idle_share"] == pytest.approx(0.25) and out["launches_per_step"] == 2
    top = out["top_hlo"][0]
    assert (top["name"], top["launches"], top["per_step"], top["us"]) == ("cholesky.88", 2, 1.0, 60)
    assert top["share"] == pytest.approx(60 / 85, abs=1e-4)
    assert {row["name"] for row in out["top_kernels"]} == {"cholesky", "fusion"}


def test_summarise_without_device_events():
    out = gpu_step_profile.summarise({"traceEvents": []}, steps=1)
    assert out == {"device_processes": [], "kernel_events": 0}
