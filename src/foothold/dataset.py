"""Datasets of stance-trial samples (paper §4.1): schema, shards, manifest, loader.

A sweep writes fixed-size ``.npz`` shards of per-trial arrays plus a ``manifest.json`` (schema
with units, config hash, seed, versions, backend, per-shard sha256, counts). :func:`load_samples`
checks the manifest (:func:`check_manifest`: shard count, unique indices, counts that add up),
verifies every listed file and its checksum, compares each shard's content with its record, and
returns one flat array per field with one row per foot sample (K1..K4, slippage, status,
primitive, leg...). The manifest is only ever rewritten read-modify-write under the run folder's
lock (:func:`update_manifest`). The samples' reduction to the pf points of learning is
``foothold.cells``.
"""

from __future__ import annotations

import hashlib
import io
import os
import re
import zipfile
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple

import numpy as np

from foothold import runs
from foothold.status import STATUS, describe_codes

# A shard holds a fixed number of trials (``shard_trials``); the last shard of a sweep is padded
# with copies of a real trial marked ``trial = -1`` so every shard (and every simulated batch) has
# the same shape. Padding rows never reach :func:`load_samples`' output.
#
# Shards are encoded deterministically (fixed member order, fixed zip timestamps, no compression)
# so that the same arrays always give the same bytes and the same sha256: a resumed sweep can be
# compared byte for byte with an uninterrupted one.

MANIFEST_NAME = "manifest.json"
DATASET_FORMAT = "foothold.dataset/2"  # /2: slippage is sliding at the contact, features on the foot surface
N_FEET = 6
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)  # earliest zip timestamp, explicit: shards carry no wall-clock time


class DatasetError(ValueError):
    """A dataset is malformed, incomplete or corrupt (bad arrays, missing shard, bad checksum)."""


class FieldSpec(NamedTuple):
    dtype: str
    shape: tuple[int, ...]  # per trial, after the leading trial axis
    unit: str
    doc: str


# Per-trial arrays of a shard (leading axis: trials of the shard). Frames: world, metres.
TRIAL_FIELDS: dict[str, FieldSpec] = {
    "trial": FieldSpec("int64", (), "1", "index of the trial in the sweep plan; -1 = padding row"),
    "kind": FieldSpec("int8", (), "1", "primitive kind, index into foothold.terrain.PRIMITIVES"),
    "height": FieldSpec("float32", (), "m", "primitive height"),
    "rotation": FieldSpec("float32", (), "deg", "primitive rotation about +z"),
    "direction": FieldSpec("float32", (2,), "1", "unit xy vector of the commanded trunk motion"),
    "offset": FieldSpec("float32", (N_FEET, 2), "m", "foot xy offset from its primitive's centre"),
    "foothold": FieldSpec("float32", (N_FEET, 2), "m", "world xy of each foothold"),
    "p_start": FieldSpec("float32", (N_FEET, 3), "m", "foot position at the start of its loaded phase"),
    "p_end": FieldSpec("float32", (N_FEET, 3), "m", "foot position at the end of its loaded phase"),
    "f": FieldSpec("float32", (N_FEET, 3), "m", "desired foot movement f_i during the stance phase"),
    "sliding": FieldSpec("float32", (N_FEET,), "m", "sliding at the contact over the loaded phase (foothold.contact)"),
    "sliding_path": FieldSpec("float32", (N_FEET,), "m", "path length of that sliding"),
    "slippage": FieldSpec("float32", (N_FEET,), "1", "sliding / |f_i| (paper §4, SPEC §4)"),
    "target": FieldSpec("float32", (N_FEET, 3), "m", "where the foot was sent: cell centre, sphere centre resting there"),
    "rest_offset": FieldSpec("float32", (N_FEET,), "m", "|p_start - target|: how far from its target the foot rests"),
    "cell_height": FieldSpec("float32", (N_FEET,), "m", "terrain height of the foothold cell"),
    "features": FieldSpec("float32", (N_FEET, 4), "m,m,rad,m", "K1, K2, K3 of the foothold cell on the foot surface, K4"),
    "terrain_features": FieldSpec("float32", (N_FEET, 3), "m,m,rad", "K1, K2, K3 of the foothold cell on the terrain itself"),
    "status": FieldSpec("int8", (N_FEET,), "1", f"foothold.status.STATUS: {describe_codes()}"),
}

# Per-sample arrays of a walking dataset's shards (leading axis: stances of the shard; paper §4.1,
# first strategy: random footholds while walking on rough terrain). ``trial`` is the walker.
WALK_FIELDS: dict[str, FieldSpec] = {
    "trial": FieldSpec("int64", (), "1", "walker (run) index in the walking plan; -1 = padding row"),
    "step": FieldSpec("int32", (), "1", "gait step of the stance (its foothold was chosen in the step before)"),
    "leg": FieldSpec("int8", (), "1", "index into foothold.robot.LEGS"),
    "foothold": FieldSpec("float32", (2,), "m", "world xy of the chosen cell's centre"),
    "f": FieldSpec("float32", (3,), "m", "desired foot movement during the stance"),
    "sliding": FieldSpec("float32", (), "m", "sliding at the contact over the stance (foothold.contact)"),
    "sliding_path": FieldSpec("float32", (), "m", "path length of that sliding"),
    "slippage": FieldSpec("float32", (), "1", "sliding / |f| (paper §4, SPEC §4)"),
    "features": FieldSpec("float32", (4,), "m,m,rad,m", "K1, K2, K3 of the cell on the foot surface, K4"),
    "status": FieldSpec("int8", (), "1", f"foothold.status.STATUS: {describe_codes()}"),
}
SCHEMAS = {"primitive_sweep": TRIAL_FIELDS, "walk": WALK_FIELDS}
ROWS_PER_SAMPLE = {"primitive_sweep": 1 / N_FEET, "walk": 1}  # a trial row holds six feet

# One row per foot sample in load_samples' output.
SAMPLE_FIELDS: dict[str, tuple[str, str]] = {
    "k1": ("m", "K1 (1): sum of height differences to the 8 neighbours"),
    "k2": ("m", "K2 (2): sum of absolute height differences to the 8 neighbours"),
    "k3": ("rad", "K3 (3)-(4): angle between f and the surface normal ahead"),
    "k4": ("m", "K4 (5): horizontal distance from the nominal foothold"),
    "slippage": ("1", "sliding / |f_i|"),
    "sliding": ("m", "sliding at the contact over the loaded phase"),
    "sliding_path": ("m", "path length of that sliding"),
    "rest_offset": ("m", "distance of the resting foot centre from its target"),
    "cell_height": ("m", "terrain height of the foothold cell"),
    "target": ("m", "(N, 3) where the foot was sent"),
    "terrain_k1": ("m", "K1 of the cell on the terrain itself (k1 is on the foot surface)"),
    "terrain_k2": ("m", "K2 on the terrain itself"),
    "terrain_k3": ("rad", "K3 on the terrain itself"),
    "status": ("1", f"foothold.status.STATUS code, {STATUS['ok']} = ok"),
    "kind": ("1", "index into foothold.terrain.PRIMITIVES"),
    "height": ("m", "primitive height"),
    "rotation": ("deg", "primitive rotation"),
    "leg": ("1", "index into foothold.robot.LEGS"),
    "trial": ("1", "index of the trial in the sweep plan"),
    "direction": ("1", "(N, 2) unit xy of the trunk motion"),
    "offset": ("m", "(N, 2) foot offset on its primitive"),
    "foothold": ("m", "(N, 2) world xy of the foothold"),
    "p_start": ("m", "(N, 3) foot position at the start of its loaded phase"),
    "p_end": ("m", "(N, 3) foot position at the end of its loaded phase"),
    "f": ("m", "(N, 3) desired foot movement"),
}

_FLOAT_RESULT_FIELDS = {
    "primitive_sweep": ("p_start", "p_end", "f", "sliding", "sliding_path", "slippage", "rest_offset", "features"),
    "walk": ("f", "sliding", "sliding_path", "slippage", "features"),
}


class ShardRecord(NamedTuple):
    """What the manifest keeps about one shard."""

    index: int
    name: str
    sha256: str
    n_trials: int  # rows in the shard, padding included
    n_valid: int  # rows that are real trials
    status_counts: dict[str, int]  # per status code (as a string key), valid rows only
    n_nonfinite: int  # valid foot samples holding a NaN/Inf in any float result field


def shard_name(index: int) -> str:
    return f"shard_{index:05d}.npz"


def _fields(kind: str) -> Mapping[str, FieldSpec]:
    if kind not in SCHEMAS:
        raise DatasetError(f"unknown dataset kind {kind!r}; expected one of {sorted(SCHEMAS)}")
    return SCHEMAS[kind]


def schema(kind: str = "primitive_sweep") -> dict[str, dict[str, Any]]:
    """The manifest's description of the shard fields, with units."""
    rows = "trials" if kind == "primitive_sweep" else "stances"
    return {
        name: {"dtype": spec.dtype, "shape": [rows, *spec.shape], "unit": spec.unit, "doc": spec.doc}
        for name, spec in _fields(kind).items()
    }


def validate_shard_arrays(arrays: Mapping[str, np.ndarray], n_trials: int,
                          fields: Mapping[str, FieldSpec] = TRIAL_FIELDS) -> dict[str, np.ndarray]:
    """Checks names, shapes and dtypes against ``fields`` (:data:`TRIAL_FIELDS` or
    :data:`WALK_FIELDS`); returns contiguous copies."""
    missing = sorted(set(fields) - set(arrays))
    extra = sorted(set(arrays) - set(fields))
    if missing or extra:
        raise DatasetError(f"shard fields differ from the schema: missing {missing}, unexpected {extra}")
    checked: dict[str, np.ndarray] = {}
    for name, spec in fields.items():
        value = np.asarray(arrays[name])
        want = (n_trials, *spec.shape)
        if value.shape != want:
            raise DatasetError(f"shard field {name!r} has shape {value.shape}, expected {want}")
        if value.dtype != np.dtype(spec.dtype):
            raise DatasetError(f"shard field {name!r} has dtype {value.dtype}, expected {spec.dtype}")
        checked[name] = np.ascontiguousarray(value)
    valid = checked["trial"] >= 0
    if not valid.any():
        raise DatasetError("a shard must hold at least one real (non-padding) trial")
    return checked


def encode_shard(arrays: Mapping[str, np.ndarray]) -> bytes:
    """Deterministic ``.npz`` bytes (readable by ``np.load``): sorted members, fixed timestamps."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, mode="w", compression=zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_EPOCH)
            info.compress_type = zipfile.ZIP_STORED
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue())
    return buf.getvalue()


def nonfinite_samples(arrays: Mapping[str, np.ndarray], kind: str = "primitive_sweep") -> np.ndarray:
    """Foot samples ((T, 6) of a sweep, (T,) of a walk) with a NaN/Inf in any float result field."""
    bad = np.zeros(np.asarray(arrays["status"]).shape, dtype=bool)
    for name in _FLOAT_RESULT_FIELDS[kind]:
        value = np.asarray(arrays[name])
        bad |= ~np.isfinite(value.reshape(*bad.shape, -1)).all(axis=-1)
    return bad


def shard_record(index: int, data: bytes, checked: Mapping[str, np.ndarray],
                 kind: str = "primitive_sweep") -> ShardRecord:
    """The manifest record of shard ``index``: its encoded bytes and checked arrays."""
    valid = checked["trial"] >= 0
    codes, counts = np.unique(checked["status"][valid], return_counts=True)
    return ShardRecord(
        index=index,
        name=shard_name(index),
        sha256=hashlib.sha256(data).hexdigest(),
        n_trials=int(checked["trial"].shape[0]),
        n_valid=int(valid.sum()),
        status_counts={str(int(c)): int(n) for c, n in zip(codes, counts)},
        n_nonfinite=int(nonfinite_samples(checked, kind)[valid].sum()),
    )


def write_shard(run_dir: str | os.PathLike, index: int, arrays: Mapping[str, np.ndarray],
                kind: str = "primitive_sweep") -> ShardRecord:
    """Validates and atomically writes shard ``index`` of a dataset of ``kind``; returns its
    manifest record."""
    n_trials = int(np.asarray(arrays["trial"]).shape[0]) if "trial" in arrays else -1
    checked = validate_shard_arrays(arrays, n_trials, _fields(kind))
    data = encode_shard(checked)
    runs.atomic_write_bytes(Path(run_dir) / shard_name(index), data)
    return shard_record(index, data, checked, kind)


def file_sha256(path: str | os.PathLike) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def decode_shard(data: bytes, n_trials: int, *, where: Any = "shard",
                 kind: str = "primitive_sweep") -> dict[str, np.ndarray]:
    """The checked arrays of a shard's bytes (:func:`validate_shard_arrays`), or DatasetError."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
    except Exception as exc:  # a damaged member header can make numpy's parser raise anything
        raise DatasetError(f"shard {where} is not a readable .npz ({type(exc).__name__}: {exc})") from exc
    return validate_shard_arrays(arrays, n_trials, _fields(kind))


def read_shard(run_dir: str | os.PathLike, record: Mapping[str, Any],
               kind: str = "primitive_sweep") -> dict[str, np.ndarray]:
    """Reads one shard after checking its sha256 against the manifest record, then checks that
    its content agrees with the record (rows, real trials, status counts, non-finite samples)."""
    path = Path(run_dir) / record["name"]
    if not path.is_file():
        raise DatasetError(f"shard {path} listed in the manifest is missing")
    data = path.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    if digest != record["sha256"]:
        raise DatasetError(f"shard {path} is corrupt: sha256 {digest} != manifest {record['sha256']}")
    checked = decode_shard(data, int(record["n_trials"]), where=path, kind=kind)
    actual = shard_record(int(record["index"]), data, checked, kind)._asdict()
    differ = [k for k in ("n_valid", "status_counts", "n_nonfinite") if actual[k] != record[k]]
    if differ:
        raise DatasetError(f"shard {path}: the manifest's {', '.join(differ)} do not match its content")
    return checked


def summarise_counts(records: list[Mapping[str, Any]], kind: str = "primitive_sweep") -> dict[str, Any]:
    """Totals over shard records: trials (sweep rows, or stances of a walk), samples, padding
    rows, status counts, non-finite samples."""
    status: dict[str, int] = {}
    for rec in records:
        for code, n in rec["status_counts"].items():
            status[code] = status.get(code, 0) + int(n)
    valid = sum(int(r["n_valid"]) for r in records)
    return {
        "trials": valid,
        "samples": int(round(valid / ROWS_PER_SAMPLE[kind])),
        "padding_trials": sum(int(r["n_trials"]) - int(r["n_valid"]) for r in records),
        "status": dict(sorted(status.items())),
        "nonfinite_samples": sum(int(r["n_nonfinite"]) for r in records),
    }


def feature_surface(run_dir: str | os.PathLike) -> dict[str, Any]:
    """Where a dataset's K1..K3 were computed: ``{"surface": "foot", "foot_radius": r}`` (the
    foot surface, foothold.foot_surface) or ``{"surface": "terrain"}`` (the grid itself)."""
    where = read_manifest(run_dir).get("feature_surface", {"surface": "terrain"})
    if not isinstance(where, dict) or where.get("surface") not in ("foot", "terrain"):
        raise DatasetError(f"{run_dir}: feature_surface must name 'foot' or 'terrain', got {where!r}")
    return where


# How long a reader waits for a manifest as new as the last write (runs.update_lock) to show:
# a network file system may serve a cached copy for a few seconds after another host's rename
STALE_MANIFEST_WAIT_S = 30.0


def write_manifest(run_dir: str | os.PathLike, manifest: Mapping[str, Any]) -> None:
    """Writes ``manifest.json`` atomically as the folder's next revision (``revision``), inside
    ``runs.update_lock``."""
    with runs.update_lock(run_dir) as revision:
        _write_revision(run_dir, dict(manifest), revision)


def _write_revision(run_dir, manifest: dict[str, Any], revision: runs.Revision) -> dict[str, Any]:
    manifest["revision"] = revision.current + 1
    runs.atomic_write_json(Path(run_dir) / MANIFEST_NAME, manifest)
    revision.commit(manifest["revision"])
    return manifest


def resume_check(config_hash: str, engine: str, *,
                 old_engine: Callable[[Mapping[str, Any]], Any] = lambda old: old.get("engine")
                 ) -> Callable[[Path], None]:
    """``runs.prepare_run``'s check of a dataset folder to resume, run under its lock before
    anything is written: its manifest (if any) is readable and comes from this config hash and
    engine (``old_engine(manifest)``: the engine an older manifest says it ran on)."""
    def check(out: Path) -> None:
        if not (Path(out) / MANIFEST_NAME).exists():
            return
        old = read_manifest(out)
        if old.get("config_hash") != config_hash:
            raise runs.RunError(f"{out}: manifest config hash {old.get('config_hash')} != {config_hash}")
        if old_engine(old) != engine:
            raise runs.RunError(f"{out}: its shards came from engine {old_engine(old)!r}, this run uses "
                                f"{engine!r}; start a new folder")

    return check


def with_counts(manifest: dict[str, Any], n_shards: int, kind: str = "primitive_sweep") -> dict[str, Any]:
    """``manifest`` with its counts and completeness recomputed from its shard records."""
    manifest["counts"] = summarise_counts(manifest["shards"], kind)
    manifest["complete"] = len(manifest["shards"]) == n_shards
    return manifest


def with_shard(record: ShardRecord, timing: Mapping[str, Any], n_shards: int, kind: str = "primitive_sweep"):
    """The manifest change (:func:`update_manifest`) that lists one new shard and its timing."""
    def change(manifest: dict[str, Any]) -> dict[str, Any]:
        others = [r for r in manifest["shards"] if r["index"] != record.index]
        manifest["shards"] = sorted([*others, record._asdict()], key=lambda r: r["index"])
        manifest["timing"] = {**manifest.get("timing", {}), record.name: dict(timing)}
        return with_counts(manifest, n_shards, kind)

    return change


def update_manifest(run_dir: str | os.PathLike,
                    change: Callable[[dict[str, Any]], dict[str, Any]]) -> dict[str, Any]:
    """Read-modify-write of ``manifest.json``: reads it from disk, applies ``change`` and writes
    the result atomically as the next revision, all inside ``runs.update_lock`` and under the
    run folder's lock, which this process must hold (alone, or shared by the processes of one
    multi-process run): a manifest is never rewritten from a stale copy of another writer. A
    manifest older than the last recorded revision (a file system's cached copy) is read again
    until the new one shows, for at most :data:`STALE_MANIFEST_WAIT_S`."""
    import time

    if not runs.RunLock.holds(run_dir):
        raise runs.RunError(f"{run_dir}: the manifest may only change under the run folder's lock")
    with runs.update_lock(run_dir) as revision:
        deadline = time.monotonic() + STALE_MANIFEST_WAIT_S
        manifest = read_manifest(run_dir)
        while _revision_of(manifest) < revision.current:
            if time.monotonic() > deadline:
                raise DatasetError(f"{run_dir}: {MANIFEST_NAME} still reads revision {_revision_of(manifest)} "
                                   f"{STALE_MANIFEST_WAIT_S:.0f} s after revision {revision.current} was written; "
                                   f"is the folder on a file system that caches files across hosts?")
            time.sleep(0.1)
            manifest = read_manifest(run_dir)
        return _write_revision(run_dir, change(manifest), revision)


def _revision_of(manifest: Mapping[str, Any]) -> int:
    value = manifest.get("revision", 0)
    return value if isinstance(value, int) and not isinstance(value, bool) else 0


def read_manifest(run_dir: str | os.PathLike) -> dict[str, Any]:
    path = Path(run_dir) / MANIFEST_NAME
    if not path.is_file():
        raise DatasetError(f"{run_dir} holds no {MANIFEST_NAME}: not a dataset run folder")
    manifest = runs.read_json_object(path, DatasetError)
    if manifest.get("format") != DATASET_FORMAT:
        raise DatasetError(f"{path} has format {manifest.get('format')!r}, expected {DATASET_FORMAT!r}")
    return manifest


_SHA256 = re.compile(r"[0-9a-f]{64}")


def _is_count(value: Any, low: int = 0) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


def kept_records(out: Path, manifest: Mapping[str, Any], n_shards: int, kind: str,
                 n_trials: Callable[[dict[str, Any]], int],
                 planned: Callable[[int, Mapping[str, np.ndarray]], bool]) -> list[dict[str, Any]]:
    """Shard records of an earlier run worth keeping, for a resume: a well-formed record
    (``record_problem``), the first of its index, whose file still matches its checksum, decodes
    with ``n_trials(record)`` trials and holds what the plan gives that shard
    (``planned(index, arrays)``). The kept record is recomputed from the file, so counts edited
    in the manifest are repaired, as are lost or doubled records: anything else is recomputed."""
    kept: dict[int, dict[str, Any]] = {}
    records = manifest.get("shards", [])
    for rec in records if isinstance(records, list) else []:
        if record_problem(rec, n_shards, kind) or rec["index"] in kept:
            continue
        path = Path(out) / rec["name"]
        data = path.read_bytes() if path.is_file() else b""
        if hashlib.sha256(data).hexdigest() != rec["sha256"]:
            continue
        try:
            checked = decode_shard(data, n_trials(rec), where=path, kind=kind)
        except DatasetError:
            continue
        if planned(rec["index"], checked):
            kept[rec["index"]] = shard_record(rec["index"], data, checked, kind)._asdict()
    return [kept[i] for i in sorted(kept)]


def record_problem(record: Any, n_shards: int, kind: str = "primitive_sweep") -> str | None:
    """Why a manifest's shard record cannot be trusted, or None when it is well formed: known
    keys and types, index inside the sweep, the file name of that index (never a path), a
    sha256, counts that add up to the record's real trials."""
    if not isinstance(record, dict) or set(record) != set(ShardRecord._fields):
        return f"a shard record must have exactly the keys {list(ShardRecord._fields)}"
    index, n_trials, n_valid = record["index"], record["n_trials"], record["n_valid"]
    if not (_is_count(index) and index < n_shards):
        return f"shard index {index!r} is not in 0..{n_shards - 1}"
    if record["name"] != shard_name(index):
        return f"shard {index} is named {record['name']!r}, expected {shard_name(index)!r}"
    if not (isinstance(record["sha256"], str) and _SHA256.fullmatch(record["sha256"])):
        return f"shard {index} has no sha256 checksum"
    if not (_is_count(n_trials, 1) and _is_count(n_valid, 1) and n_valid <= n_trials):
        return f"shard {index}: n_trials {n_trials!r} / n_valid {n_valid!r} are not 1 <= n_valid <= n_trials"
    status = record["status_counts"]
    per_row = int(round(1 / ROWS_PER_SAMPLE[kind]))  # samples per row: six feet of a trial, one stance
    if not (isinstance(status, dict) and all(isinstance(k, str) and _is_count(v) for k, v in status.items())
            and sum(status.values()) == n_valid * per_row):
        return f"shard {index}: status counts do not add up to {n_valid} rows x {per_row} samples"
    if not (_is_count(record["n_nonfinite"]) and record["n_nonfinite"] <= n_valid * per_row):
        return f"shard {index}: n_nonfinite {record['n_nonfinite']!r} exceeds its samples"
    return None


def check_manifest(manifest: Mapping[str, Any], where: str | os.PathLike = "manifest") -> list[dict[str, Any]]:
    """Checks a manifest read by :func:`read_manifest` and returns its shard records in index
    order, or raises :class:`DatasetError`: a positive shard count, well-formed records with
    unique indices, ``complete`` true only when every shard is listed, ``counts`` equal to the
    records' totals, and the trial total of a complete sweep."""
    n_shards = manifest.get("n_shards")
    kind = manifest.get("kind", "primitive_sweep")
    if kind not in SCHEMAS:
        raise DatasetError(f"{where}: unknown dataset kind {kind!r}")
    if not _is_count(n_shards, 1):
        raise DatasetError(f"{where}: n_shards must be a positive integer, got {n_shards!r}")
    records = manifest.get("shards")
    if not isinstance(records, list):
        raise DatasetError(f"{where}: shards must be a list of records")
    for record in records:
        problem = record_problem(record, n_shards, kind)
        if problem:
            raise DatasetError(f"{where}: {problem}")
    indices = [r["index"] for r in records]
    if len(set(indices)) != len(indices):
        twice = sorted({i for i in indices if indices.count(i) > 1})
        raise DatasetError(f"{where}: shard(s) {twice} are listed more than once")
    complete = manifest.get("complete")
    if not isinstance(complete, bool):
        raise DatasetError(f"{where}: complete must be true or false, got {complete!r}")
    if complete and len(records) != n_shards:
        raise DatasetError(f"{where} says complete but lists {len(records)} of {n_shards} shards; "
                           f"resume the sweep with --resume to recompute the missing ones")
    if manifest.get("counts") != summarise_counts(records, kind):
        raise DatasetError(f"{where}: its counts do not add up to its shard records")
    if kind != "primitive_sweep":
        # a walk's records count stance rows, its manifest runs: load_samples checks the runs
        return sorted(records, key=lambda r: r["index"])
    expected = manifest.get("n_trials")
    if complete and expected is not None and expected != sum(r["n_valid"] for r in records):
        raise DatasetError(f"{where}: {expected} trials planned, its shards hold "
                           f"{sum(r['n_valid'] for r in records)}")
    per_shard = manifest.get("shard_trials")
    if per_shard is not None and any(r["n_trials"] != per_shard for r in records):
        raise DatasetError(f"{where}: a shard's row count differs from shard_trials = {per_shard!r}")
    return sorted(records, key=lambda r: r["index"])


def trials_to_samples(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Flattens per-trial shard arrays to one row per foot sample, padding rows dropped."""
    valid = np.asarray(arrays["trial"]) >= 0
    n_valid = int(valid.sum())

    def per_trial(name: str) -> np.ndarray:
        return np.repeat(np.asarray(arrays[name])[valid], N_FEET, axis=0)

    def per_foot(name: str) -> np.ndarray:
        value = np.asarray(arrays[name])[valid]
        return value.reshape(n_valid * N_FEET, *value.shape[2:])

    features = per_foot("features")
    terrain_features = per_foot("terrain_features")
    return {
        "k1": features[:, 0].copy(),
        "k2": features[:, 1].copy(),
        "k3": features[:, 2].copy(),
        "k4": features[:, 3].copy(),
        "slippage": per_foot("slippage"),
        "sliding": per_foot("sliding"),
        "sliding_path": per_foot("sliding_path"),
        "rest_offset": per_foot("rest_offset"),
        "cell_height": per_foot("cell_height"),
        "target": per_foot("target"),
        "terrain_k1": terrain_features[:, 0].copy(),
        "terrain_k2": terrain_features[:, 1].copy(),
        "terrain_k3": terrain_features[:, 2].copy(),
        "status": per_foot("status"),
        "kind": per_trial("kind"),
        "height": per_trial("height"),
        "rotation": per_trial("rotation"),
        "leg": np.tile(np.arange(N_FEET, dtype=np.int8), n_valid),
        "trial": per_trial("trial"),
        "direction": per_trial("direction"),
        "offset": per_foot("offset"),
        "foothold": per_foot("foothold"),
        "p_start": per_foot("p_start"),
        "p_end": per_foot("p_end"),
        "f": per_foot("f"),
    }


def load_samples(run_dir: str | os.PathLike, *, allow_incomplete: bool = False) -> dict[str, np.ndarray]:
    """All foot samples of a dataset run folder, manifest and checksums verified (contract, see
    contracts.md).

    Returns a dict of flat arrays with one row per foot sample (see :data:`SAMPLE_FIELDS` for
    names and units). Non-finite and failed samples are kept and flagged by ``status``; callers
    filter with ``status == 0``. An unfinished sweep is refused unless ``allow_incomplete``.
    """
    manifest = read_manifest(run_dir)
    where = Path(run_dir) / MANIFEST_NAME
    records = check_manifest(manifest, where)
    if not manifest["complete"] and not allow_incomplete:
        raise DatasetError(
            f"{run_dir} is an unfinished sweep ({len(records)} of {manifest['n_shards']} shards); "
            f"resume it with --resume"
        )
    if not records:
        raise DatasetError(f"{run_dir} holds no shards yet")
    kind = manifest.get("kind", "primitive_sweep")
    flatten = trials_to_samples if kind == "primitive_sweep" else walk_samples
    shards = [read_shard(run_dir, rec, kind) for rec in records]
    seen: set[int] = set()
    for shard in shards:  # a trial (a sweep's world, a walk's run) lives in one shard
        ids = set(np.unique(shard["trial"][shard["trial"] >= 0]).tolist())
        if ids & seen:
            raise DatasetError(f"{where}: a trial appears in more than one shard")
        seen |= ids
    if kind == "walk" and manifest["complete"] and len(seen) != manifest.get("n_trials"):
        raise DatasetError(f"{where}: {manifest.get('n_trials')} runs planned, its shards hold {len(seen)}")
    parts = [flatten(shard) for shard in shards]
    return {name: np.concatenate([p[name] for p in parts], axis=0) for name in parts[0]}


def walk_samples(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The samples of a walking shard (already one row per stance), padding rows dropped, with
    the features split into k1..k4 as for a sweep."""
    valid = np.asarray(arrays["trial"]) >= 0
    out = {name: np.asarray(value)[valid] for name, value in arrays.items() if name != "features"}
    features = np.asarray(arrays["features"])[valid]
    out.update({f"k{j + 1}": features[:, j].copy() for j in range(4)})
    return out
