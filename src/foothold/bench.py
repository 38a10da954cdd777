"""``foothold bench``: the stage benchmarks (``foothold.bench_stages``) as records, one JSON list
per kind of device in ``benchmarks/results/<device-kind>.json``, and the tables of the README and
``docs/design/physics.md`` §6, generated from those files.

A record: ``name``, ``device`` (``devices.device_kind``: ``cpu-x86_64-2cores``, or the
accelerator's kind), ``n_devices``, ``batch``, ``compile_s``, ``run_s``, ``throughput`` and its
``unit``, ``config_hash`` (of what was timed), ``overrides`` (of the trial config, against its
defaults of the day), ``git_revision``, ``versions``, ``timestamp``; ``extra`` holds what a stage
adds, the compilation cache and the host's CPU model (``host_cpu``). Peers timed side by side in
one call give a record of their ratio (``unit: "ratio"``, ``peers``: numerator and denominator).
Records folded from older result files carry ``source`` (file, device, date, revision). Files are
appended to (read, extend, atomic write).

The tables show the latest record per (name, device, batch); the README's only records made
with today's defaults (no overrides), physics.md's every setting (the overrides are a column).
``foothold bench --table`` rewrites the blocks between ``<!-- bench:begin NAME -->`` and
``<!-- bench:end NAME -->`` of both files from the record files.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import os
import re
import statistics
from pathlib import Path
from typing import Any, Iterable, Sequence

from foothold import bounds, runs

ROOT = Path(__file__).resolve().parents[2]  # the checkout (README.md, docs/, benchmarks/)
RESULTS = ROOT / "benchmarks" / "results"


class BenchError(ValueError):
    """A benchmark request or a record file is invalid."""


MAX_BATCH = 65_536


@dataclasses.dataclass(frozen=True, kw_only=True)
class BenchOptions:
    """What a ``foothold bench`` call asks of its stages (``foothold.bench_stages``)."""

    quick: bool = False  # minutes on a 2-core CPU: smaller batches, fewer repeats and stages' cases
    batch: int | None = None  # worlds per call of the trial stages (default: per device kind)
    overrides: dict = dataclasses.field(default_factory=dict)  # TrialConfig overrides (--set)
    physics_only: bool = False  # trial stages: the physics alone, no run_trials or sweep pass
    repeats: int | None = None  # timed calls per measure (default: per stage)

    def __post_init__(self) -> None:
        if self.batch is not None:
            bounds.check_int(self.batch, "batch", error=BenchError, low=1, high=MAX_BATCH)
        if self.repeats is not None:
            bounds.check_int(self.repeats, "repeats", error=BenchError, low=1, high=1000)
        try:
            _checked_overrides(self.overrides)
        except ValueError as err:
            raise bounds.field_error(BenchError, "set", str(err)) from None


def _checked_overrides(overrides: dict) -> None:
    from foothold import trials

    trials.TrialConfig().with_overrides(**overrides)


# --- trial-config overrides (--set NAME=VALUE,...) --------------------------------------------

def parse_overrides(text: str) -> dict:
    """'name=value,name=value' -> TrialConfig overrides (numbers as int or float), named by the
    fields of TrialConfig or of its physics SimConfig (``TrialConfig.with_overrides``).

    Raises argparse.ArgumentTypeError, naming the item, for an item that is not NAME=VALUE, a
    name TrialConfig does not have, or a value it rejects, so a command fails before any work."""
    from foothold import trials

    out = {}
    for item in filter(None, text.split(",")):
        name, eq, value = item.partition("=")
        if not (name and eq and value):
            raise argparse.ArgumentTypeError(f"override {item!r} is not NAME=VALUE")
        try:
            out[name] = float(value) if any(ch in value for ch in ".e") else int(value)
        except ValueError:
            out[name] = value  # a word, e.g. mjx_collider=surface
    try:
        trials.TrialConfig().with_overrides(**out)
    except ValueError as err:  # unknown names (TrialError), TrialConfig's and SimConfig's checks
        raise argparse.ArgumentTypeError(f"{text!r}: {err}") from None
    return out


def override_text(text: str) -> str:
    """argparse type of a --set/--variant string: checked by parse_overrides, kept as text."""
    parse_overrides(text)
    return text


# --- records and their files -----------------------------------------------------------------

RECORD_KEYS = ("name", "device", "n_devices", "batch", "compile_s", "run_s", "throughput", "unit",
               "config_hash", "overrides", "git_revision", "versions", "timestamp")


def records_of(rows: Sequence, *, meta: dict[str, Any] | None = None, cache: str | None = None) -> list[dict]:
    """Records of a stage's ``Timing`` and ``Ratio`` rows (``foothold.bench_stages``), with the
    revision, versions and time of ``meta`` (``runs.run_metadata()`` by default)."""
    from foothold.bench_stages import Ratio

    meta = meta or runs.run_metadata()
    common = {"git_revision": meta["git_revision"], "versions": meta["versions"], "timestamp": meta["started"]}
    out: dict[str, dict] = {}
    for row in rows:
        if isinstance(row, Ratio):
            num, den = out[row.numerator], out[row.denominator]
            out[row.name] = {"name": row.name, "device": num["device"], "n_devices": num["n_devices"],
                             "batch": num["batch"], "compile_s": None, "run_s": None,
                             "throughput": num["throughput"] / den["throughput"], "unit": "ratio",
                             "config_hash": runs.config_hash([num["config_hash"], den["config_hash"]]),
                             "overrides": num["overrides"], "peers": [row.numerator, row.denominator], **common}
            paired = _paired_ratios(num, den)
            if paired:  # timed in turn: each pair's ratio, robust to the machine's drift between pairs
                out[row.name]["extra"] = {"pair_ratios": paired, "median_of_pair_ratios": statistics.median(paired)}
            continue
        record = {"name": row.name, "device": row.device, "n_devices": int(row.n_devices), "batch": row.batch,
                  "compile_s": _round(row.compile_s), "run_s": _round(row.run_s),
                  "throughput": float(row.throughput), "unit": row.unit,
                  "config_hash": runs.config_hash(row.config), "overrides": dict(row.overrides or {}), **common}
        # two hosts of one device kind (cpu-x86_64-2cores) may have other CPUs
        record["extra"] = {**(row.extra or {}), "compilation_cache": cache,
                           "host_cpu": (meta.get("device") or {}).get("cpu_model")}
        out[row.name] = record
    return list(out.values())


def _paired_ratios(num: dict, den: dict) -> list[float]:
    """Throughput ratios pair by pair of two peers timed in turn (``extra.times_s`` of each, as
    many of both), or none where they were not. Each side's work is its throughput times its
    run time, so peers of different work compare as their throughputs do."""
    num_times, den_times = num["extra"].get("times_s"), den["extra"].get("times_s")
    if not num_times or not den_times or len(num_times) != len(den_times) or not (num["run_s"] and den["run_s"]):
        return []
    num_work, den_work = num["throughput"] * num["run_s"], den["throughput"] * den["run_s"]
    return [float(f"{(num_work / n) / (den_work / d):.6g}") for n, d in zip(num_times, den_times)]


def _round(value: float | None) -> float | None:
    return None if value is None else float(f"{value:.6g}")


def check_record(record: Any, where: str = "record") -> dict:
    """A record as read from a file: a JSON object with every key of :data:`RECORD_KEYS`."""
    if not isinstance(record, dict) or not set(RECORD_KEYS) <= set(record):
        missing = sorted(set(RECORD_KEYS) - set(record)) if isinstance(record, dict) else list(RECORD_KEYS)
        raise BenchError(f"{where}: not a benchmark record (missing {missing})")
    if not isinstance(record["throughput"], (int, float)) or isinstance(record["throughput"], bool):
        raise BenchError(f"{where}: throughput must be a number, got {record['throughput']!r}")
    return record


def read_records(path: str | os.PathLike) -> list[dict]:
    """The records of one device-kind file ([] when it does not exist)."""
    path = Path(path)
    if not path.is_file():
        return []
    try:
        records = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BenchError(f"{path} is not readable JSON ({exc})") from exc
    if not isinstance(records, list):
        raise BenchError(f"{path} must hold a JSON list of records")
    return [check_record(r, f"{path}[{i}]") for i, r in enumerate(records)]


def append_records(out_dir: str | os.PathLike, records: Iterable[dict]) -> list[Path]:
    """Appends records to ``<out_dir>/<device>.json``, one file per device kind (read, extend,
    atomic replace); returns the files written."""
    by_device: dict[str, list[dict]] = {}
    for record in records:
        check_record(record)
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", record["device"]):
            raise BenchError(f"device {record['device']!r} cannot name a file")
        by_device.setdefault(record["device"], []).append(record)
    paths = []
    for device, new in by_device.items():
        path = Path(out_dir) / f"{device}.json"
        runs.atomic_write_json(path, [*read_records(path), *new])
        paths.append(path)
    return paths


def all_records(out_dir: str | os.PathLike) -> list[dict]:
    return [r for path in sorted(Path(out_dir).glob("*.json")) for r in read_records(path)]


def latest(records: Iterable[dict], *, with_overrides: bool) -> list[dict]:
    """The newest record per (name, device, batch) (and overrides, with ``with_overrides``;
    without, only records of the day's defaults)."""
    keep: dict[tuple, dict] = {}
    for record in records:
        if record["overrides"] and not with_overrides:
            continue
        key = (record["name"], record["device"], record["n_devices"], record["batch"],
               json.dumps(record["overrides"], sort_keys=True) if with_overrides else "")
        if key not in keep or str(record["timestamp"]) >= str(keep[key]["timestamp"]):
            keep[key] = record
    return list(keep.values())


# --- tables --------------------------------------------------------------------------------

# The README's table: one line per name, in this order (a name with no record is left out)
SUMMARY = ("features_jit_vs_numpy", "features_jit_checked_vs_numpy", "trials_c_rollout", "trials_c_run_trials",
           "sweep_c_vs_rollout", "trials_mjx_physics", "trials_mjx_run_trials", "sweep_mjx",
           "sweep_mjx_vs_physics", "sweep_quick_c", "sweep_quick_c_warm_cache", "sweep_paper_c", "sweep_paper_mjx",
           "sweep_paper_mjx_warm_cache", "sweep_gpu_mjx", "sweep_gpu_mjx_warm_cache", "ea_generation_paper",
           "ea_generation_simple_ga", "ea_generation_open_es", "ea_generation_cma_es", "lstsq_population_jit_vs_numpy",
           "scoring_jit", "scoring_select", "walk_c", "walk_mjx")
# physics.md §6: the stance trials' throughput, every setting
PHYSICS = ("trials_c_rollout", "trials_c_physics", "trials_c_run_trials", "sweep_c_vs_rollout", "trials_mjx_physics",
           "trials_mjx_run_trials", "sweep_mjx", "sweep_mjx_vs_physics", "sweep_paper_mjx", "sweep_paper_mjx_warm_cache",
           "sweep_gpu_mjx", "step_parts_step", "step_parts_kinematics_collision", "step_parts_kinematics")


def _number(value: float | None) -> str:
    if value is None:
        return ""
    if abs(value) >= 1000:
        return f"{value:,.0f}"
    return f"{value:.3g}"


def table(records: Iterable[dict], names: Sequence[str], *, overrides_column: bool) -> str:
    """A markdown table of ``records`` whose names are in ``names`` (in that order, then by
    device, device count and batch)."""
    order = {n: i for i, n in enumerate(names)}
    rows = sorted((r for r in records if r["name"] in order),
                  key=lambda r: (order[r["name"]], r["device"], r["n_devices"], r["batch"] or 0,
                                 json.dumps(r["overrides"], sort_keys=True)))
    head = ["name", "device", "devices", "batch", "compile s", "run s", "throughput", "unit"]
    head += ["overrides"] if overrides_column else []
    head += ["revision", "date"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in rows:
        when = str(r["timestamp"] or "")[:10]
        revision = (r["git_revision"] or "")[:7] + ("+" if "dirty" in (r["git_revision"] or "") else "")
        cells = [f"`{r['name']}`", r["device"], str(r["n_devices"]), _number(r["batch"]), _number(r["compile_s"]),
                 _number(r["run_s"]), _number(r["throughput"]), r["unit"]]
        if overrides_column:
            cells.append(", ".join(f"{k}={v}" for k, v in sorted(r["overrides"].items())) or "defaults")
        cells += [revision, when]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


DOC_BLOCKS = {  # block name -> (file under the checkout, record names, overrides column)
    "summary": ("README.md", SUMMARY, False),
    "physics": ("docs/design/physics.md", PHYSICS, True),
}


def block_text(name: str, records: list[dict]) -> str:
    _, names, with_overrides = DOC_BLOCKS[name]
    rows = latest(records, with_overrides=with_overrides)
    note = ("Generated by `foothold bench --table` from `benchmarks/results/*.json` (the newest record per "
            "name, device and batch" + (", every setting" if with_overrides else ", the defaults of the day") +
            "); do not edit by hand. Ratios: numerator over denominator throughput (`peers` in the record).")
    return f"{note}\n\n{table(rows, names, overrides_column=with_overrides)}"


def rewrite_block(text: str, name: str, body: str, where: str = "file") -> str:
    """``text`` with the block between its ``bench:begin NAME`` and ``bench:end NAME`` markers
    replaced by ``body``."""
    pattern = re.compile(rf"(<!-- bench:begin {name} -->\n).*?(<!-- bench:end {name} -->)", re.S)
    if len(pattern.findall(text)) != 1:
        raise BenchError(f"{where} must hold exactly one block <!-- bench:begin {name} --> ... "
                         f"<!-- bench:end {name} -->")
    return pattern.sub(lambda m: m.group(1) + body.rstrip("\n") + "\n" + m.group(2), text)


def write_docs(out_dir: str | os.PathLike = RESULTS, root: str | os.PathLike = ROOT) -> list[Path]:
    """Rewrites every block of :data:`DOC_BLOCKS` from the records in ``out_dir``."""
    records = all_records(out_dir)
    paths = []
    for name, (doc, _, _) in DOC_BLOCKS.items():
        path = Path(root) / doc
        if not path.is_file():
            raise BenchError(f"{path} is missing; --table rewrites the checkout's docs")
        text = path.read_text()
        new = rewrite_block(text, name, block_text(name, records), str(path))
        if new != text:
            runs.atomic_write_bytes(path, new.encode())
        paths.append(path)
    return paths


# --- the runner ----------------------------------------------------------------------------

def run(stages: Sequence[str], options, out_dir: str | os.PathLike = RESULTS, *,
        progress=print) -> list[dict]:
    """Runs ``stages`` (names of ``bench_stages.STAGES``) with ``options``
    (``bench_stages.BenchOptions``), appends their records to ``out_dir`` and returns them."""
    from foothold import bench_stages, devices

    unknown = [s for s in stages if s not in bench_stages.STAGES]
    if unknown:
        raise BenchError(f"unknown stage(s) {unknown}; choose from {sorted(bench_stages.STAGES)}")
    runs.check_out_folder(out_dir)
    cache = devices.compilation_cache_in_use()
    meta = runs.run_metadata()  # once: the record files written below make a checkout dirty
    records = []
    for stage in stages:
        tic = _dt.datetime.now(_dt.timezone.utc)
        rows = bench_stages.STAGES[stage](options)
        made = records_of(rows, meta={**meta, "started": tic.isoformat(timespec="seconds")}, cache=cache)
        append_records(out_dir, made)
        records += made
        progress(f"{stage}: {len(made)} records in {(_dt.datetime.now(_dt.timezone.utc) - tic).total_seconds():.1f} s")
    return records
