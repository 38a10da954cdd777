"""Where the stance trials' MJX physics spends a GPU's time, kernel by kernel: the sweep's
rollout program over a short trial (``--steps``) run under JAX's profiler, its device events
summed by kernel and by the HLO instruction that launched them, and the device's busy time
against the wall (physics.md §6, "Where a step's time goes").

    PYTHONPATH=src python benchmarks/gpu_step_profile.py --batch 16384 --steps 40 --out DIR
    ... --set mjx_gathers=0          # TrialConfig overrides, as foothold bench takes them
    ... --no-deterministic           # without --xla_gpu_deterministic_ops (the sweeps set it)

Writes DIR/profile.json: the timed run's wall, the device's busy time (the union of its
kernels' spans) and idle share, kernels launched per step, and the top kernels and HLO
instructions by device time. With ``--hlo`` it also keeps XLA's optimised HLO of the rollout
(DIR/*after_optimizations.txt.gz), which names each fusion's source operations. The first ``--steps`` of the
benchmark batch's trials from their initial pose: the per-kernel cost is that of any step; the
solver's iteration count can differ later in a trial.
"""
from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from _common import override_text  # noqa: E402


def busy_time(spans) -> float:
    """Length of the union of ``(start, end)`` spans."""
    total, end = 0.0, -float("inf")
    for a, b in sorted(spans):
        if b <= end:
            continue
        total += b - max(a, end)
        end = b
    return total


def summarise(trace: dict, steps: int, top: int = 40) -> dict:
    """Device events of a perfetto trace (``jax.profiler``'s JSON) summed by kernel and by
    HLO instruction, per device process."""
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    names = {e["pid"]: e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    device_pids = {pid for pid, name in names.items() if "/device:" in name and "CPU" not in name}
    kernels = [e for e in events if e.get("ph") == "X" and e.get("pid") in device_pids and "dur" in e]
    out = {"device_processes": sorted(names[p] for p in device_pids), "kernel_events": len(kernels)}
    if not kernels:
        return out
    spans = [(e["ts"], e["ts"] + e["dur"]) for e in kernels]
    first, last = min(a for a, _ in spans), max(b for _, b in spans)
    by_kernel, by_hlo = collections.defaultdict(lambda: [0, 0.0]), collections.defaultdict(lambda: [0, 0.0])
    for e in kernels:
        args = e.get("args", {})
        by_kernel[e["name"]][0] += 1
        by_kernel[e["name"]][1] += e["dur"]
        hlo = args.get("hlo_op") or args.get("long_name") or e["name"]
        by_hlo[hlo][0] += 1
        by_hlo[hlo][1] += e["dur"]
    busy = busy_time(spans)
    total = sum(e["dur"] for e in kernels)

    def table(d):
        rows = sorted(d.items(), key=lambda kv: -kv[1][1])[:top]
        return [{"name": k, "launches": n, "per_step": round(n / steps, 2), "us": round(t, 1),
                 "share": round(t / total, 4)} for k, (n, t) in rows]

    out.update(span_us=round(last - first, 1), busy_us=round(busy, 1), kernel_us=round(total, 1),
               idle_share=round(1 - busy / (last - first), 4), launches_per_step=round(len(kernels) / steps, 1),
               distinct_kernels=len(by_kernel), top_kernels=table(by_kernel), top_hlo=table(by_hlo))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=None, help="worlds (default 16384 on a GPU, 16 on the CPU)")
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--set", default="", metavar="NAME=VALUE,...", type=override_text)
    parser.add_argument("--no-deterministic", action="store_true")
    parser.add_argument("--hlo", action="store_true", help="keep XLA's optimised HLO of the rollout")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    flags = [] if args.no_deterministic else ["--xla_gpu_deterministic_ops=true"]
    if args.hlo:
        flags += [f"--xla_dump_to={out / 'hlo'}", "--xla_dump_hlo_as_text", "--xla_dump_hlo_module_re=^jit_run$"]
    os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", "")] + flags).strip()

    import jax
    import numpy as np

    from foothold import bench, bench_stages, sim, trials

    on_gpu = jax.default_backend() == "gpu"
    n = args.batch or (16384 if on_gpu else 16)
    overrides = bench.parse_overrides(args.set) if args.set else {}
    config = trials.TrialConfig(backend="mjx").with_overrides(**overrides)
    physics = config.sim
    batch = trials.validate_batch(bench_stages.trial_batch(n))
    model = trials.world_model(config)
    plan = trials.plan_trials(batch, config)
    steps = int(args.steps)
    inputs = [jax.device_put(np.asarray(x, np.float32)) for x in
              (sim.hfield_batch(batch.heights), plan.qpos0, np.zeros((n, model.nv)), plan.ctrl[:, :steps])]
    t = time.perf_counter()
    runner = sim._mjx_runner(model, steps, (steps - 1,), n, "jax", physics.mjx_contacts, physics.mjx_collider,
                             swaps=sim.MjxSwaps.of(physics, "jax"))
    build = time.perf_counter() - t

    def run():
        return jax.block_until_ready(runner(*inputs))

    run()
    t = time.perf_counter()
    run()
    wall = time.perf_counter() - t
    trace_dir = out / "trace"
    jax.profiler.start_trace(str(trace_dir), create_perfetto_trace=True)
    t = time.perf_counter()
    run()
    traced_wall = time.perf_counter() - t
    jax.profiler.stop_trace()
    files = sorted(glob.glob(str(trace_dir / "**" / "perfetto_trace.json.gz"), recursive=True))
    with gzip.open(files[-1], "rt") as f:
        trace = json.load(f)
    report = {"device": jax.devices()[0].device_kind, "jax": jax.__version__, "batch": n, "steps": steps,
              "overrides": overrides, "xla_flags": os.environ["XLA_FLAGS"], "build_s": round(build, 2),
              "run_s": round(wall, 4), "run_s_profiled": round(traced_wall, 4),
              "env_steps_per_s": round(n * steps / wall), **summarise(trace, steps)}
    if args.hlo:  # XLA also dumps every kernel's IR and object code: keep the optimised HLO only
        kept = sorted((out / "hlo").glob("*jit_run*after_optimizations.txt"))
        for path in kept:
            with open(path, "rb") as src, gzip.open(out / f"{path.name}.gz", "wb") as dst:
                dst.write(src.read())
        shutil.rmtree(out / "hlo")
        report["hlo"] = [f"{path.name}.gz" for path in kept]
    (out / "profile.json").write_text(json.dumps(report, indent=1))
    print(json.dumps({k: v for k, v in report.items() if not k.startswith("top_")}))
    for row in report.get("top_hlo", [])[:25]:
        print(f"{row['share']:7.2%} {row['us']:12.0f} us {row['per_step']:8.1f}/step  {row['name'][:110]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
