"""Fuzz suite (issue 14): malformed terrains, scorers, manifests and flags thrown at the public
entry points (load_terrain, Scorer.from_dict / select, load_samples, a sweep's resume, the
`foothold` command). Each example must end in a named error or a correct result: never another
exception (a traceback), never a hang (each call runs under a time limit), and a refused call
never changes a file on disk.

Examples per property: a few dozen by default (the whole module runs in well under a minute on
2 cores); the ``slow`` twins of each property run many more.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import math
import shutil
import signal
import tempfile
import types
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from foothold import cli, collect, dataset, runs, terrain, trials
from foothold.basis import POWER, SIN, DecisionSurface, FeatureBounds, Genes
from foothold.scorer import EXCLUSION, LOCAL_MAP, Scorer, ScorerFormatError

TIME_LIMIT = 60.0  # s per entry-point call: far beyond any correct answer here, short of a hang


class Hang(BaseException):
    """An entry point gave no answer within TIME_LIMIT (BaseException: nothing swallows it)."""


@contextlib.contextmanager
def time_limit(seconds: float = TIME_LIMIT):
    def on_alarm(signum, frame):
        raise Hang(f"no answer within {seconds} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def fuzz(strategy, *, fast: int, slow: int):
    """Two tests of one property: ``fast`` examples in the default run, ``slow`` behind the mark."""
    def wrap(check):
        def make(n):
            return settings(max_examples=n, deadline=None, derandomize=n == fast,
                            suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])(
                given(strategy)(check))

        return make(fast), pytest.mark.slow(make(slow))

    return wrap


# JSON values a hostile file may hold: NaN/Infinity (Python's json reads them), huge integers,
# wrong types, nesting.
json_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-10**6, 10**6), st.integers(10**300, 10**310),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -1.0, 1e-300, 1e308, 5.0]),
    st.text(max_size=8))
json_values = st.recursive(json_scalars, lambda inner: st.lists(inner, max_size=4)
                           | st.dictionaries(st.text(max_size=6), inner, max_size=3), max_leaves=6)


# --- terrain files ------------------------------------------------------------------------

SIDECAR_KEYS = ("format", "units", "dtype", "cell", "origin", "shape", "sha256", "params", "z_min", "layout")

terrain_mutation = st.one_of(
    st.tuples(st.just("set"), st.sampled_from(SIDECAR_KEYS), json_values),
    st.tuples(st.just("delete"), st.sampled_from(SIDECAR_KEYS)),
    st.tuples(st.just("sidecar_bytes"), st.binary(max_size=40)),
    st.tuples(st.just("sidecar_json"), json_values),
    st.tuples(st.just("heights_dtype"), st.sampled_from(["float64", "int64", "int8", "bool", "complex64", ">f4",
                                                         "float16", "uint16"])),
    st.tuples(st.just("heights_shape"), st.sampled_from(["flat", "3d", "transposed", "tiny", "empty"])),
    st.tuples(st.just("height_value"), st.sampled_from([np.nan, np.inf, -np.inf, 1e6, -2.0, 1.0001, 0.5])),
    st.tuples(st.just("npy_bytes"), st.binary(max_size=64)),
    st.tuples(st.just("npy_flip"), st.integers(0, 10**6)),
    st.tuples(st.just("npz"), st.none()),
)


def _mutate_terrain(npy: Path, sidecar: Path, z: np.ndarray, mutation) -> None:
    """Applies one mutation; heights-based ones start from the saved heights ``z``."""
    kind, *arg = mutation
    try:
        meta = json.loads(sidecar.read_text())
    except (ValueError, UnicodeDecodeError):
        meta = None
    meta = meta if isinstance(meta, dict) else {}
    if kind == "set":
        meta[arg[0]] = arg[1]
        sidecar.write_text(json.dumps(meta))
    elif kind == "delete":
        meta.pop(arg[0], None)
        sidecar.write_text(json.dumps(meta))
    elif kind == "sidecar_bytes":
        sidecar.write_bytes(arg[0])
    elif kind == "sidecar_json":
        sidecar.write_text(json.dumps(arg[0]))
    elif kind == "heights_dtype":
        with np.errstate(invalid="ignore"):
            np.save(npy, z.astype(np.dtype(arg[0])))
    elif kind == "heights_shape":
        shaped = {"flat": z.ravel(), "3d": z[None], "transposed": z.T, "tiny": z[:2, :2],
                  "empty": z[:0]}[arg[0]]
        np.save(npy, np.ascontiguousarray(shaped))
    elif kind == "height_value":
        z = z.copy()
        z.flat[len(z.flat) // 2] = arg[0]
        np.save(npy, z)
    elif kind == "npy_bytes":
        npy.write_bytes(arg[0])
    elif kind == "npy_flip":
        data = bytearray(npy.read_bytes())
        if data:
            data[arg[0] % len(data)] ^= 0x5A
            npy.write_bytes(bytes(data))
    else:
        buf = io.BytesIO()
        np.savez(buf, z=z)
        npy.write_bytes(buf.getvalue())


@st.composite
def terrain_cases(draw):
    rows, cols = draw(st.integers(3, 9)), draw(st.integers(3, 9))
    seed = draw(st.integers(0, 2**16))
    z = np.random.default_rng(seed).uniform(-0.05, 0.05, (rows, cols)).astype(np.float32)
    cell = draw(st.sampled_from([0.005, 0.004, 0.01]))
    origin = (draw(st.floats(-2, 2)), draw(st.floats(-2, 2)))
    return Terrain(z=z, cell=cell, origin=origin), draw(st.lists(terrain_mutation, max_size=3))


Terrain = terrain.Terrain


def check_terrain_file(case):
    original, mutations = case
    with tempfile.TemporaryDirectory() as tmp:
        npy = terrain.save_terrain(Path(tmp) / "t.npy", original)
        sidecar = npy.with_suffix(".json")
        clean = snapshot(Path(tmp))
        for mutation in mutations:
            _mutate_terrain(npy, sidecar, original.z, mutation)
        before = snapshot(Path(tmp))
        try:
            with time_limit():
                loaded = terrain.load_terrain(npy)
        except terrain.TerrainError:
            loaded = None
        assert snapshot(Path(tmp)) == before  # loading never writes
        if loaded is not None:  # accepted: then it is the terrain that was saved, exactly
            np.testing.assert_array_equal(loaded.z, original.z)
            assert loaded.cell == original.cell and loaded.origin == original.origin
        elif before == clean:
            raise AssertionError("an untouched terrain pair was refused")


test_terrain_files, test_terrain_files_many = fuzz(terrain_cases(), fast=200, slow=3000)(check_terrain_file)


# --- scorer files -------------------------------------------------------------------------

def _scorer_dict() -> dict:
    genes = Genes(np.array([[POWER, POWER, POWER], [POWER, SIN, POWER]]), np.zeros((2, 3)),
                  np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]))
    bounds = FeatureBounds(np.array([-0.1, 0.0, 0.0]), np.array([0.1, 0.2, np.pi]))
    return Scorer(DecisionSurface(genes, np.array([0.1, 2.0, 0.5]), bounds)).to_dict()


SCORER_KEYS = ("format", "format_version", "features", "k", "q_threshold", "bounds_tolerance", "surface")
SURFACE_KEYS = ("types", "a", "b", "coef", "bounds_low", "bounds_high", "metadata")

scorer_mutation = st.one_of(
    st.tuples(st.just("top"), st.sampled_from(SCORER_KEYS), json_values),
    st.tuples(st.just("surface"), st.sampled_from(SURFACE_KEYS), json_values),
    st.tuples(st.just("element"), st.sampled_from(["coef", "bounds_low", "bounds_high"]), st.integers(0, 3),
              json_scalars),
    st.tuples(st.just("gene"), st.sampled_from(["a", "b", "types"]), st.integers(0, 2), json_scalars),
    st.tuples(st.just("delete"), st.sampled_from(SCORER_KEYS + SURFACE_KEYS)),
)


def _mutate_scorer(obj: dict, mutation) -> dict:
    kind, *arg = mutation
    surface = obj.get("surface") if isinstance(obj.get("surface"), dict) else {}
    if kind == "top":
        obj[arg[0]] = arg[1]
    elif kind == "surface":
        surface[arg[0]] = arg[1]
    elif kind == "element" and isinstance(surface.get(arg[0]), list) and surface[arg[0]]:
        surface[arg[0]][arg[1] % len(surface[arg[0]])] = arg[2]
    elif kind == "gene" and isinstance(surface.get(arg[0]), list) and surface[arg[0]]:
        row = surface[arg[0]][0]
        if isinstance(row, list) and row:
            row[arg[1] % len(row)] = arg[2]
    elif kind == "delete":
        obj.pop(arg[0], None)
        surface.pop(arg[0], None)
    return obj


_MAPS_RNG = np.random.default_rng(3)
LOCAL_K = np.stack([_MAPS_RNG.uniform(-0.09, 0.09, (LOCAL_MAP, LOCAL_MAP)),
                    _MAPS_RNG.uniform(0.01, 0.19, (LOCAL_MAP, LOCAL_MAP)),
                    _MAPS_RNG.uniform(0.5, 3.0, (LOCAL_MAP, LOCAL_MAP))], axis=-1)[None]


def _assert_consistent(out) -> None:
    """found <=> some cell is ok; the chosen cell is ok and has the least Q of the ok cells."""
    ok = out.verdict[0] == EXCLUSION["ok"]
    assert bool(out.found[0]) == bool(ok.any())
    if out.found[0]:
        r, c = out.best_rc[0]
        assert ok[r, c] and math.isfinite(out.best_q[0]) and out.best_q[0] == out.q[0][ok].min()
    else:
        assert out.best_q[0] == np.inf


def check_scorer_dict(mutations):
    obj = _scorer_dict()
    for mutation in mutations:
        obj = _mutate_scorer(obj, mutation)
    obj = json.loads(json.dumps(obj))  # what a file would hold
    try:
        with time_limit():
            scorer = Scorer.from_dict(obj)
    except ScorerFormatError:
        return
    cfg = scorer.config
    assert cfg.k >= 0 and math.isfinite(cfg.k) and not math.isnan(cfg.q_threshold)
    assert 0 <= cfg.bounds_tolerance <= 1
    with time_limit():
        out = scorer.select(LOCAL_K[..., :3], np.zeros((LOCAL_MAP, LOCAL_MAP)))
    _assert_consistent(out)


test_scorer_files, test_scorer_files_many = fuzz(st.lists(scorer_mutation, max_size=3), fast=200, slow=3000)(
    check_scorer_dict)


def check_score_command(mutations):
    """The same malformed scorers through `foothold score`: exit 0 or 3 with a consistent
    summary, or 2 with one line and no run folder."""
    obj = _scorer_dict()
    for mutation in mutations:
        obj = _mutate_scorer(obj, mutation)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        z = (np.random.default_rng(1).normal(size=(30, 30)) * 0.002).astype(np.float32)
        terrain.save_terrain(tmp / "t.npy", Terrain(z=z))
        (tmp / "scorer.json").write_text(json.dumps(obj))
        before = snapshot(tmp)
        err = io.StringIO()
        with time_limit(), contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = cli.main(["score", "--terrain", str(tmp / "t.npy"), "--scorer", str(tmp / "scorer.json"),
                             "--out", str(tmp / "score")])
        if code == 2:
            assert len(err.getvalue().strip().splitlines()) == 1 and snapshot(tmp) == before
        else:
            assert code in (0, 3), err.getvalue()
            summary = json.loads((tmp / "score" / "summary.json").read_text())
            local = json.loads((tmp / "score" / "local_map.json").read_text())
            assert summary["found"] == (code == 0) == local["found"] == (local["verdict_counts"]["ok"] > 0)
            assert (local["best_rc"] is None) == (not local["found"])


test_score_command, test_score_command_many = fuzz(st.lists(scorer_mutation, min_size=1, max_size=2),
                                                   fast=12, slow=200)(check_score_command)


# --- manifests: load_samples and a sweep's resume -----------------------------------------

TINY = collect.SweepConfig(n_variants=3, directions_deg=(30.0,), repeats=3, shard_trials=4,
                           trial=dataclasses.replace(trials.TrialConfig(), backend="c"))
_CLEAN: dict[str, Path] = {}


def _clean_sweep() -> Path:
    """One TINY sweep with the bookkeeping-only fake trials, made once per session."""
    if "sweep" not in _CLEAN:
        from conftest import _fake_run_trials

        folder = Path(tempfile.mkdtemp(prefix="foothold_fuzz_")) / "sweep"
        collect.collect_primitives(TINY, folder, progress=False, figures=False, run_batch=_fake_run_trials)
        _CLEAN["sweep"] = folder
    return _CLEAN["sweep"]


MANIFEST_KEYS = ("format", "n_shards", "shards", "complete", "counts", "n_trials", "shard_trials",
                 "config_hash", "engine", "timing", "schema")
RECORD_KEYS = ("index", "name", "sha256", "n_trials", "n_valid", "status_counts", "n_nonfinite")

manifest_mutation = st.one_of(
    st.tuples(st.just("top"), st.sampled_from(MANIFEST_KEYS), json_values),
    st.tuples(st.just("delete"), st.sampled_from(MANIFEST_KEYS)),
    st.tuples(st.just("record"), st.integers(0, 2), st.sampled_from(RECORD_KEYS), json_values),
    st.tuples(st.just("record_int"), st.integers(0, 2), st.sampled_from(RECORD_KEYS), st.integers(-3, 12)),
    st.tuples(st.just("drop_record"), st.integers(0, 2)),
    st.tuples(st.just("double_record"), st.integers(0, 2)),
    st.tuples(st.just("swap_records"), st.integers(0, 2)),
    st.tuples(st.just("shard_bytes"), st.integers(0, 2), st.binary(max_size=30)),
    st.tuples(st.just("shard_delete"), st.integers(0, 2)),
    st.tuples(st.just("manifest_bytes"), st.binary(max_size=30)),
)


def _mutate_sweep(folder: Path, mutation) -> None:
    kind, *arg = mutation
    path = folder / dataset.MANIFEST_NAME
    try:
        manifest = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError):
        return  # already replaced by bytes
    records = manifest.get("shards") if isinstance(manifest, dict) else None
    records = records if isinstance(records, list) else []
    if kind == "top" and isinstance(manifest, dict):
        manifest[arg[0]] = arg[1]
    elif kind == "delete" and isinstance(manifest, dict):
        manifest.pop(arg[0], None)
    elif kind in ("record", "record_int") and records and isinstance(records[arg[0] % len(records)], dict):
        records[arg[0] % len(records)][arg[1]] = arg[2]
    elif kind == "drop_record" and records:
        del records[arg[0] % len(records)]
    elif kind == "double_record" and records:
        records.append(records[arg[0] % len(records)])
    elif kind == "swap_records" and len(records) > 1:
        i = arg[0] % len(records)
        records[i], records[i - 1] = records[i - 1], records[i]
    elif kind == "shard_bytes":
        (folder / dataset.shard_name(arg[0])).write_bytes(arg[1])
    elif kind == "shard_delete":
        (folder / dataset.shard_name(arg[0])).unlink(missing_ok=True)
    elif kind == "manifest_bytes":
        path.write_bytes(arg[0])
        return
    path.write_text(json.dumps(manifest))


def _same_samples(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


@contextlib.contextmanager
def damaged_sweep(mutations):
    """A copy of the clean sweep with ``mutations`` applied: (folder, its files' bytes)."""
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "sweep"
        shutil.copytree(_clean_sweep(), folder)
        for mutation in mutations:
            _mutate_sweep(folder, mutation)
        yield folder, snapshot(folder)


def check_manifest_load(mutations):
    clean = dataset.load_samples(_clean_sweep())
    with damaged_sweep(mutations) as (folder, before):
        try:
            with time_limit():
                samples = dataset.load_samples(folder)
        except dataset.DatasetError:
            samples = None
        assert snapshot(folder) == before
        if samples is not None:  # accepted: exactly the samples of the clean sweep
            assert _same_samples(samples, clean)


test_manifests, test_manifests_many = fuzz(st.lists(manifest_mutation, min_size=1, max_size=3),
                                           fast=150, slow=3000)(check_manifest_load)


def check_resume(mutations):
    """A resume over a damaged sweep folder is refused (nothing changed) or repairs it to the
    clean sweep's bytes with a manifest that passes check_manifest."""
    from conftest import _fake_run_trials

    clean_folder = _clean_sweep()
    with damaged_sweep(mutations) as (folder, before):
        try:
            with time_limit():
                collect.collect_primitives(TINY, folder, resume=True, progress=False, figures=False,
                                           run_batch=_fake_run_trials)
        except (dataset.DatasetError, runs.RunError):
            assert snapshot(folder) == before
            return
        assert dataset.check_manifest(dataset.read_manifest(folder))
        shards = {k: v for k, v in snapshot(folder).items() if k.startswith("shard_")}
        assert shards == {k: v for k, v in snapshot(clean_folder).items() if k.startswith("shard_")}
        assert _same_samples(dataset.load_samples(folder), dataset.load_samples(clean_folder))


test_resume, test_resume_many = fuzz(st.lists(manifest_mutation, min_size=1, max_size=3), fast=50, slow=800)(
    check_resume)


# --- flags ----------------------------------------------------------------------------------

def _finite(*values) -> bool:
    return all(math.isfinite(v) for v in values)


def _integer(text: str, low: int, high: int | None = None) -> bool:
    try:
        value = int(text)
    except ValueError:
        return False
    return value >= low and (high is None or value <= high)


def _floats(text: str, sep: str = ",") -> list[float] | None:
    try:
        return [float(v) for v in text.split(sep)]
    except ValueError:
        return None


def _f_ok(values) -> bool:
    if values is None or len(values) != 3 or not _finite(*values):
        return False
    norm = math.sqrt(sum(v * v for v in values))
    return 1e-6 <= norm <= 10.0


def _quantile_ok(text):
    v = _floats(text)
    return v is not None and len(v) == 1 and _finite(v[0]) and 0 < v[0] <= 1


def _genes_ok(text):
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        return False
    return 1 <= len(values) <= 64 and all(1 <= v <= 256 for v in values)


def _population_ok(text):
    return _integer(text, 4, 65536) and int(text) % 2 == 0


def _center_ok(text):
    v = _floats(text)
    return v is not None and len(v) == 2 and _finite(*v) and all(abs(x) <= 1000 for x in v)


def _primitive_cell_ok(text):
    """terrain make --kind primitive: a cell in 0.1 mm..10 cm that leaves >= 3 cells in the patch"""
    v = _floats(text)
    if v is None or len(v) != 1 or not _finite(v[0]) or not 1e-4 <= v[0] <= 0.1:
        return False
    n = int(round(0.105 / v[0]))
    return n + 1 - n % 2 >= 3


def _height_ok(text):
    v = _floats(text)
    return v is not None and len(v) == 1 and _finite(v[0]) and 0 <= v[0] <= 0.04 + 1e-9


def _rotation_ok(text):
    v = _floats(text)
    return (v is not None and len(v) == 1 and _finite(v[0]) and abs(v[0]) <= 3600
            and abs(v[0] / 45 - round(v[0] / 45)) <= 1e-9)


# (command, flag, how many values it takes, the documented bounds: text -> accepted?)
FLAGS = [
    ("fit", "--population", 1, _population_ok),
    ("fit", "--generations", 1, lambda t: _integer(t, 1, 1_000_000)),
    ("fit", "--genes", 1, _genes_ok),
    ("fit", "--bins", 1, lambda t: _integer(t, 1, 1024)),
    ("fit", "--min-count", 1, lambda t: _integer(t, 1, 1_000_000_000)),
    ("fit", "--refine-steps", 1, lambda t: _integer(t, 0, 1_000_000)),
    ("fit", "--seed", 1, lambda t: _integer(t, 0, 2**32 - 1)),
    ("fit", "--threshold-quantile", 1, _quantile_ok),
    ("score", "--f", 1, lambda t: _f_ok(_floats(t))),
    ("score", "--center", 1, _center_ok),
    ("terrain show", "--f", 3, lambda t: _f_ok(_floats(t, " "))),
    ("terrain make", "--seed", 1, lambda t: _integer(t, 0, 2**32 - 1)),
    ("terrain make", "--cell", 1, _primitive_cell_ok),
    ("terrain make", "--height", 1, _height_ok),
    ("terrain make", "--rotation", 1, _rotation_ok),
    ("collect primitives", "--seed", 1, lambda t: _integer(t, 0, 2**32 - 1)),
    ("collect primitives", "--max-shards", 1, lambda t: _integer(t, 0)),
]

number_text = st.one_of(
    st.integers(-10**12, 10**12).map(str), st.integers(-3, 70).map(str), st.sampled_from(
        ["nan", "inf", "-inf", "1e308", "1e-300", "-0", "0", "1", "2", "45", "0.04", "0.005", "1e300", "4294967296",
         "100000", "", "x", "1,2", "0.1", "0.04000000001", "1e-7", "99999999999999999999999"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr))


@st.composite
def flag_cases(draw):
    command, flag, n_values, accepted = draw(st.sampled_from(FLAGS))
    if n_values == 1 and flag in ("--f", "--center", "--genes"):
        text = ",".join(draw(st.lists(number_text, min_size=1, max_size=4)))
    else:
        text = " ".join(draw(st.lists(number_text, min_size=n_values, max_size=n_values)))
    return command, flag, text, accepted


def _argv(command: str, flag: str, text: str, tmp: Path) -> list[str]:
    values = text.split(" ") if command == "terrain show" else [text]
    base = {"fit": ["fit", "--data", str(tmp / "data"), "--no-progress"],
            "score": ["score", "--terrain", str(tmp / "t.npy"), "--scorer", str(tmp / "scorer.json")],
            "terrain show": ["terrain", "show", "--terrain", str(tmp / "t.npy")],
            "terrain make": ["terrain", "make", "--kind", "primitive"],
            "collect primitives": ["collect", "primitives", "--backend", "c", "--no-progress"]}[command]
    out = str(tmp / ("t2.npy" if command == "terrain make" else "out"))
    return [*base, "--out", out, f"{flag}={values[0]}" if len(values) == 1 else flag, *values[len(values) == 1:]]


# What the stubbed fit stage returns: the CLI prints its record.
_FITTED = types.SimpleNamespace(surface=types.SimpleNamespace(metadata={"n_genes": 4, "train_mae": 0.0,
                                                                        "heldout_mae": 0.0}))


def check_flag(case):
    """Each numeric flag is accepted exactly when its value lies within its documented bounds;
    a refusal is exit 2 with one line naming the flag, before anything is written."""
    from conftest import _fake_run_trials

    from foothold import fit, score, terrain_report

    command, flag, text, accepted = case
    event(f"{command} {flag}: {'in' if accepted(text) else 'out of'} bounds")
    called = []
    with tempfile.TemporaryDirectory() as tmp, pytest.MonkeyPatch.context() as patch:
        tmp = Path(tmp)
        patch.setattr(fit, "fit_run", lambda config, out, **kw: called.append(config) or _FITTED)
        patch.setattr(score, "score_run", lambda config, out: called.append(config))
        patch.setattr(terrain_report, "terrain_show", lambda config: called.append(config) or [])
        patch.setattr(terrain, "save_terrain", lambda path, t: called.append(t) or path)
        patch.setattr(trials, "run_trials", _fake_run_trials)
        patch.setattr(collect, "write_figures", lambda out: called.append(out) or [])
        if command == "score":  # the handler reads the stage's summary
            (tmp / "out").mkdir()
            (tmp / "out" / "summary.json").write_text(json.dumps({"message": "stub", "exit_code": 0}))
        before = snapshot(tmp)
        err = io.StringIO()
        try:
            with time_limit(), contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                code = cli.main(_argv(command, flag, text, tmp))
        except SystemExit as exc:  # argparse: not a number of the flag's type (usage + one line)
            code = exc.code
            assert code == 2 and f"argument {flag}" in err.getvalue()
            assert snapshot(tmp) == before
            return
        if accepted(text):
            assert code == 0, (command, flag, text, err.getvalue())
            if command == "collect primitives":
                dataset.check_manifest(dataset.read_manifest(tmp / "out"))  # raises if it does not add up
            else:
                assert called
        else:
            line = err.getvalue().strip()
            assert code == 2 and "\n" not in line and f"{flag}: " in line, (command, flag, text, line)
            assert not called and snapshot(tmp) == before


test_flags, test_flags_many = fuzz(flag_cases(), fast=250, slow=4000)(check_flag)
