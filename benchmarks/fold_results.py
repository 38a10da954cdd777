"""One-off: the per-run result files that benchmarks/results/ held up to commit f42627b, folded
into benchmark records (foothold.bench) of benchmarks/results/<device-kind>.json.

Every old number keeps its provenance in the record's ``source``: the file name, the device the
file names, its start time (or, where the file has none, the date of the commit that added it)
and its git revision. ``overrides`` is how the run's trial config differed from today's
``TrialConfig()`` (fields the old config lacks had their ``SimConfig()`` value then). Files that
are no benchmark (physics acceptance, parity, slippage tables) are moved to
benchmarks/acceptance/ unchanged, and the raw GPU logs are dropped: their JSON lines are the
files folded here, and their two sweep wall times are folded into ``sweep_paper_mjx``.

    python benchmarks/fold_results.py [--revision f42627b] [--out-dir benchmarks/results]

The old files are read from git (``git show REVISION:benchmarks/results/NAME``), so this runs
after they are gone. A rerun replaces the records it folded before and keeps the others.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from foothold import bench, runs, sim, trials  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
OLD = "benchmarks/results"
# the raw logs' sweep walls (gpu_log2.txt: "PAPER_WALL_S 47.2035...", gpu_log_h100_surface2.txt:
# "sweep rc=0 wall=48.8") of the two paper manifests
PAPER_WALL_S = {"paper_gpu_manifest.json": 47.203571796417236, "paper_gpu_manifest_surface2.json": 48.8}
STEPS_PER_TRIAL = 950


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout


def old_files(revision: str) -> list[str]:
    return [line.split("/")[-1] for line in git("ls-tree", "--name-only", f"{revision}:{OLD}").split()]


def load(revision: str, name: str):
    return json.loads(git("show", f"{revision}:{OLD}/{name}"))


def device_kind(text: str | None, device: dict | None) -> str:
    """Today's device kind of an old file's device: its GPU's name, else the host CPU."""
    if text and text.startswith("gpu-"):
        return bench_device(text[4:])
    if device and device.get("jax_backend") == "gpu":
        return bench_device(device["jax_devices"][0].split(":", 1)[1])
    cores = (device or {}).get("cpu_count", 2)
    return f"cpu-{(device or {}).get('machine', 'x86_64')}-{cores}cores"


def bench_device(name: str) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9_.-]+", "-", name).strip("-")


TODAY = {**{f.name: f.default for f in dataclasses.fields(trials.TrialConfig) if f.name not in ("sim", "backend")},
         **runs.to_jsonable(trials.STANCE_PHYSICS)}
THEN = {**TODAY, **runs.to_jsonable(sim.SimConfig())}  # a field an old config lacks: SimConfig()'s


def overrides_of(config: dict | None, extra: dict | None = None) -> dict:
    """How an old trial config (flat, or with its physics under ``sim``) differed from today's."""
    flat = dict(config or {})
    flat.update(flat.pop("sim", {}) or {})
    flat.update(extra or {})
    out = {}
    for name, today in TODAY.items():
        value = flat.get(name, THEN[name])
        if isinstance(today, (list, tuple)):
            value = list(value) if isinstance(value, (list, tuple)) else value
        if isinstance(today, bool):  # --set joint_limits=1 recorded the number
            value = bool(value)
        if value != today and not (isinstance(value, (int, float)) and isinstance(today, (int, float))
                                   and not isinstance(value, bool) and abs(value - today) <= 1e-12 * abs(today)):
            out[name] = value
    return out


def record(name, device, batch, compile_s, run_s, throughput, unit, source, *, overrides=None, config=None,
           n_devices=1, extra=None, versions=None) -> dict:
    return {"name": name, "device": device, "n_devices": n_devices, "batch": batch,
            "compile_s": None if compile_s is None else float(f"{compile_s:.6g}"),
            "run_s": None if run_s is None else float(f"{run_s:.6g}"), "throughput": float(throughput),
            "unit": unit, "config_hash": runs.config_hash(config if config is not None else source["file"]),
            "overrides": overrides or {}, "git_revision": source["revision"], "versions": versions,
            "timestamp": source["date"], "source": source, "extra": extra or {}}


def provenance(revision: str, name: str, data: dict, device: str) -> dict:
    meta = data.get("metadata", {}) if isinstance(data, dict) else {}
    date = meta.get("started") or data.get("started")
    if not date:
        date = git("log", "-1", "--diff-filter=A", "--format=%cI", revision, "--", f"{OLD}/{name}").strip()
    rev = meta.get("git_revision") or data.get("git_revision")
    return {"file": name, "device": device, "date": date, "revision": rev, "folded_from": revision}


def ratio(name, num, den, source) -> dict:
    out = record(name, num["device"], num["batch"], None, None, num["throughput"] / den["throughput"], "ratio",
                 source, overrides=num["overrides"], versions=num["versions"])
    out["peers"] = [num["name"], den["name"]]
    return out


def fold_trials(name, d, src) -> list[dict]:
    device = device_kind(d.get("device"), d.get("metadata", {}).get("device"))
    backend, n = d["backend"], d["batch"]
    physics_pass = d.get("physics_pass_mjx_settings")  # the timed pass ran with these MJX settings
    run_over = overrides_of(d.get("config"), physics_pass)
    e2e_over = overrides_of(d.get("config"))
    if backend == "c":  # MuJoCo C keeps its own contacts: the mjx_* settings never reach it
        run_over, e2e_over = ({k: v for k, v in o.items() if not k.startswith("mjx_")} for o in (run_over, e2e_over))
    versions = d.get("metadata", {}).get("versions")
    extra = {k: d[k] for k in ("plan_s", "first_call_s", "status_counts", "note") if d.get(k) is not None}
    steps = n * d["steps_per_trial"]
    out = [record(f"trials_{backend}_physics", device, n, d["compile_s"], d["run_s"], d["env_steps_per_s"],
                  "env-steps/s", src, overrides=run_over, config=d.get("config"), extra=extra, versions=versions)]
    if d.get("trial_s"):
        out.append(record(f"trials_{backend}_run_trials", device, n, None, d["trial_s"], steps / d["trial_s"],
                          "env-steps/s", src, overrides=e2e_over, config=d.get("config"),
                          extra={"status_counts": d.get("status_counts")}, versions=versions))
    return out


def fold_step_parts(name, d, src) -> list[dict]:
    device = device_kind(d.get("device"), d.get("metadata", {}).get("device"))
    extra = {"mjx_contacts": d.get("contacts", 4), "mjx_collider": d.get("collider", "prisms")}
    over = overrides_of({"joint_limits": d.get("joint_limits", True), **extra})
    return [record(f"step_parts_{part}", device, d["batch"], v["compile_s"], v["per_call_s"], v["env_steps_per_s"],
                   "env-steps/s", src, overrides=over,
                   extra={"collision_share_of_step": d["collision_share_of_step"]} if part == "step" else {},
                   versions=d.get("metadata", {}).get("versions"))
            for part, v in d["parts"].items()]


def fold_features(name, d, src) -> list[dict]:
    device = device_kind(None, d["device"])
    problem = {"grid": d["grid"], "cell_m": d["cell_m"], "f": d["f"]}
    v = d["versions"]
    rows = [record("features_numpy", device, 1, None, d["numpy_reference_s"], 1 / d["numpy_reference_s"], "maps/s",
                   src, config=problem, versions=v),
            record("features_jit", device, 1, d["compile_s"], d["jax_core_s"], 1 / d["jax_core_s"], "maps/s", src,
                   config=problem, versions=v),
            record("features_jit_checked", device, 1, None, d["jax_feature_maps_s"], 1 / d["jax_feature_maps_s"],
                   "maps/s", src, config=problem, versions=v)]
    return rows + [ratio("features_jit_vs_numpy", rows[1], rows[0], src),
                   ratio("features_jit_checked_vs_numpy", rows[2], rows[0], src)]


def fold_evolve(name, d, src) -> list[dict]:
    device = device_kind(None, d["device"])
    v, problem = d["versions"], d["problem"]
    rows = []
    for strategy, g in d["generation"].items():
        s = g["ms_per_generation"] / 1e3
        rows.append(record(f"ea_generation_{strategy}", device, 256, None, s, 1 / s, "generations/s", src,
                           config={**problem, "strategy": strategy}, versions=v,
                           extra={"compile_and_first_chunk_s": g["compile_and_first_chunk_s"]}))
    f = d["fitness_one_population"]
    np_row = record("lstsq_population_numpy", device, 256, None, f["numpy_loop_ms"] / 1e3, 1e3 / f["numpy_loop_ms"],
                    "populations/s", src, config=problem, versions=v)
    jit_row = record("lstsq_population_jit", device, 256, f["batched_compile_s"], f["batched_ms"] / 1e3,
                     1e3 / f["batched_ms"], "populations/s", src, config=problem, versions=v,
                     extra={"median_relative_difference_vs_numpy": f["median_relative_difference"]})
    return rows + [np_row, jit_row, ratio("lstsq_population_jit_vs_numpy", jit_row, np_row, src)]


def fold_scorer(name, d, src) -> list[dict]:
    device = device_kind(None, d["device"])
    parts = (("scoring_select", "scorer_select_float64"), ("scoring_jit", "assess_local_maps_float32_jit"),
             ("scoring_local_maps", "local_maps_from_terrain"))
    return [record(new, device, 6, None, d[old]["median_ms"] / 1e3, 1e3 / d[old]["median_ms"], "selections/s", src,
                   config=d["problem"], versions=d["versions"], extra={"first_call_s": d[old]["first_call_s"]})
            for new, old in parts]


def fold_quick_run(name, d, src) -> list[dict]:
    device = device_kind(None, d["metadata"]["device"])
    return [record("run_quick_c", device, d["trials"], None, d["wall_s"], 1 / d["wall_s"], "runs/s", src,
                   config=d["command"], versions=d["metadata"]["versions"],
                   extra={"stage_seconds": d["stage_seconds"], "note": d["note"], "command": d["command"]})]


def fold_paper_manifest(name, d, src) -> list[dict]:
    device = device_kind(None, d["device"])
    seconds = [t["seconds"] for _, t in sorted(d["timing"].items())]
    wall = PAPER_WALL_S[name]
    steps = sum(t["env_steps"] for t in d["timing"].values())
    compile_s = seconds[0] - sum(seconds[1:]) / len(seconds[1:])
    return [record("sweep_paper_mjx", device, d["shard_trials"], compile_s, wall, steps / wall, "env-steps/s", src,
                   overrides=overrides_of(d["config"]["trial"]), config=d["config"], versions=d["versions"],
                   extra={"shard_s": seconds, "counts": d["counts"]["status"],
                          "xla_gpu_deterministic_ops": d.get("xla_gpu_deterministic_ops"),
                          "note": "wall of the command from the raw log; compile_s: first shard minus the mean "
                                  "of the others"})]


ACCEPTANCE = ("trial_acceptance", "mjx_parity_steep", "slippage_by_class")


def fold(revision: str) -> tuple[list[dict], list[str], list[str]]:
    records, moved, dropped = [], [], []
    for name in old_files(revision):
        if name.endswith(".txt"):
            dropped.append(name)
            continue
        if name.startswith(ACCEPTANCE):
            moved.append(name)
            continue
        d = load(revision, name)
        device = device_kind(d.get("device") if isinstance(d.get("device"), str) else None,
                             d.get("metadata", {}).get("device") or (d["device"] if isinstance(d.get("device"), dict)
                                                                     else None))
        src = provenance(revision, name, d, device)
        if name.startswith("trials_"):
            records += fold_trials(name, d, src)
        elif name.startswith("step_parts_"):
            records += fold_step_parts(name, d, src)
        elif name == "features_cpu.json":
            records += fold_features(name, d, src)
        elif name == "evolve_cpu.json":
            records += fold_evolve(name, d, src)
            moved.append(name)  # its fit-quality tables are no benchmark: kept whole beside the others
        elif name == "scorer_cpu.json":
            records += fold_scorer(name, d, src)
        elif name == "quick_run_cpu.json":
            records += fold_quick_run(name, d, src)
        elif name.startswith("paper_gpu_manifest"):
            records += fold_paper_manifest(name, d, src)
        else:
            raise SystemExit(f"no rule for {name}")
    return records, moved, dropped


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--revision", default="f42627b")
    parser.add_argument("--out-dir", default=str(ROOT / OLD))
    parser.add_argument("--acceptance-dir", default=str(ROOT / "benchmarks" / "acceptance"))
    args = parser.parse_args(argv)
    records, moved, dropped = fold(args.revision)
    by_device: dict[str, list] = {}
    for r in records:
        by_device.setdefault(r["device"], []).append(bench.check_record(r))
    for device, rows in by_device.items():  # a rerun replaces the records it folded before
        path = Path(args.out_dir) / f"{device}.json"
        others = [r for r in bench.read_records(path) if (r.get("source") or {}).get("folded_from") != args.revision]
        runs.atomic_write_json(path, [*rows, *others])
        print(f"{device}.json: {len(rows)} folded records, {len(others)} others")
    for name in moved:
        runs.atomic_write_bytes(Path(args.acceptance_dir) / name,
                                git("show", f"{args.revision}:{OLD}/{name}").encode())
    print(f"moved to {args.acceptance_dir}: {len(moved)} files; dropped: {', '.join(dropped)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
