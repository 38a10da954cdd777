"""Run folders: one writer at a time, resolved config, versions, device, git revision, atomic writes.

Every stage that writes results does so into ``runs/<name>/``. Before computing, a run takes the
folder's lock and writes ``config.json`` (the resolved, frozen config) and ``meta.json`` (versions,
device, git revision, start time, process id), so that any figure or dataset can be traced back to
the code and settings that made it. Writes go through a temporary file in the same folder and
``os.replace``, so an interrupted run never leaves a half-written file in place of a good one.

The lock (:class:`RunLock`) is an ``fcntl.flock`` on ``<folder>/.lock``, held from
:func:`prepare_run` until the stage that called it returns (stages are wrapped in
:func:`locked_stage`). The kernel drops a flock when its process dies, however it dies, so a lock
can never outlive its holder; the file keeps the holder's record (pid, host, start) while held and
is emptied on a clean release. A second writer is refused at once with :class:`RunLockedError`
naming the holder; a record left by a killed process (the flock free, the file not emptied) is a
stale lock, taken over atomically by the flock itself and noted in ``meta.json``.
"""

from __future__ import annotations

import atexit
import contextlib
import contextvars
import dataclasses
import datetime as _dt
import errno
import fcntl
import functools
import hashlib
import importlib.metadata
import json
import os
import platform
import subprocess
import tempfile
import threading
from pathlib import Path
from typing import Any, Callable, TypeVar

import numpy as np

PACKAGES = ("foothold", "jax", "jaxlib", "mujoco", "mujoco-mjx", "evosax", "optax", "flax", "numpy")


class RunError(RuntimeError):
    """A run folder cannot be used as asked (exists with another config, not writable, ...)."""


class RunLockedError(RunError):
    """Another live process holds the run folder's lock; ``holder`` is its record (pid, host...)."""

    exit_code = 75  # sysexits EX_TEMPFAIL: try again once the other run has finished

    def __init__(self, folder: Path, holder: dict[str, Any] | None):
        self.folder, self.holder = folder, holder
        who = (f"process {holder.get('pid')} on {holder.get('host')} (since {holder.get('since')})"
               if holder else "another process (it has not recorded its pid yet)")
        super().__init__(f"{folder} is in use by {who}; wait for that run to end or stop it, "
                         f"then run again")


def to_jsonable(obj: Any) -> Any:
    """Turns configs (dataclasses, tuples, numpy scalars/arrays, paths) into JSON values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def config_hash(config: Any) -> str:
    """Stable short hash of a config's JSON form (sorted keys)."""
    text = json.dumps(to_jsonable(config), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def check_out_folder(out: str | os.PathLike) -> Path:
    """``out`` as a folder that exists or can be made: refuses a path that names a file, lies
    under a file or under a folder this process cannot write (:class:`RunError`)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunError(f"{out} is a file; --out must name a folder")
    existing = out
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise RunError(f"{out} lies under {existing}, which is a file; no folder can be made there")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise RunError(f"{existing} is not writable; choose another --out")
    return out


def check_out_file(path: str | os.PathLike, suffixes: tuple[str, ...]) -> Path:
    """``path`` as a file to write: one of ``suffixes``, not a folder, its folder makeable."""
    path = Path(path)
    if path.is_dir():
        raise RunError(f"{path} is a folder; --out must name a {'/'.join(suffixes)} file")
    if path.suffix.lower() not in suffixes:
        raise RunError(f"{path}: --out must end in {' or '.join(suffixes)}")
    if path.parent.exists() and not path.parent.is_dir():
        raise RunError(f"{path} lies under {path.parent}, which is a file; no file can be made there")
    check_out_folder(path.parent)
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Writes ``data`` to ``path`` through a temporary file and ``os.replace``."""
    path = Path(path)
    if path.is_dir():  # os.replace would fail only after the temporary file was written
        raise IsADirectoryError(errno.EISDIR, "is a folder, expected a file", str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files; results are meant to be shared
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(to_jsonable(obj), indent=2, sort_keys=True) + "\n").encode())


def atomic_write_npz(path: str | os.PathLike, *, compressed: bool = False, **arrays: Any) -> None:
    """Writes an ``.npz`` of ``arrays`` atomically (assembled in memory, then one replace)."""
    import io

    import numpy as np

    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def atomic_savefig(fig: Any, path: str | os.PathLike, **kwargs: Any) -> None:
    """Saves a matplotlib figure atomically (format from the suffix)."""
    import io

    path = Path(path)
    buf = io.BytesIO()
    fig.savefig(buf, format=path.suffix.lstrip(".") or "png", **kwargs)
    atomic_write_bytes(path, buf.getvalue())


def package_versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def git_revision() -> str | None:
    """The git revision of the foothold checkout ("+dirty" if modified), or None outside git."""
    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
        )
        if rev.returncode != 0:
            return None
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here, capture_output=True, text=True, timeout=5,
        )
        return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def cpu_model() -> str:
    """The host CPU's model name (Linux: /proc/cpuinfo), else what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def device_description() -> dict[str, Any]:
    """What JAX computes on, plus the host CPU; never initialises a backend that is not there."""
    info: dict[str, Any] = {
        "host": platform.node(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "cpu_model": cpu_model(),
        "python": platform.python_version(),
    }
    try:
        import jax

        devices = jax.devices()
        info["jax_backend"] = jax.default_backend()
        info["jax_devices"] = [f"{d.platform}:{getattr(d, 'device_kind', '')}" for d in devices]
    except Exception as exc:  # a broken accelerator plugin must not stop a run from recording it
        info["jax_error"] = repr(exc)
    return info


def run_metadata() -> dict[str, Any]:
    return {
        "started": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "versions": package_versions(),
        "device": device_description(),
        "git_revision": git_revision(),
    }


# --- the run folder's lock ------------------------------------------------------------------

LOCK_NAME = ".lock"
_Stage = TypeVar("_Stage", bound=Callable[..., Any])


class RunLock:
    """An ``fcntl.flock`` on ``<folder>/.lock`` (see the module docstring).

    Exclusive for a run of one process. The processes of one multi-process run (a group,
    named by a ``group`` token their process 0 draws) share it instead: process 0 takes it
    exclusively, prepares the folder, writes its record with the token and turns its lock
    shared (:meth:`share`); every other process of the group then takes it shared
    (``member=True``) and checks the token in the record. Any other writer (exclusive) is
    refused while one member lives; a process of another group finds another token.

    Re-entrant within a process: a folder locked already by this process is counted, not locked
    again (a flock conflicts even with its own process through a second descriptor). ``stale``
    is the record a dead holder left behind when this lock took the folder over, else None.
    """

    _held: dict[str, "RunLock"] = {}
    _guard = threading.Lock()

    def __init__(self, folder: Path, fd: int, stale: dict[str, Any] | None, member: bool = False):
        self.folder, self._fd, self.stale, self._count, self.member = folder, fd, stale, 1, member

    @classmethod
    def acquire(cls, folder: str | os.PathLike, *, group: str | None = None, member: bool = False) -> "RunLock":
        """Locks ``folder`` (which must exist) or raises :class:`RunLockedError` at once:
        exclusively, recording ``group`` if given; or, with ``member``, shared with the other
        processes of ``group``, whose process 0 holds it already."""
        folder = Path(folder)
        key = os.path.realpath(folder)
        with cls._guard:
            held = cls._held.get(key)
            if held is not None:
                held._count += 1
                return held
            try:
                fd = os.open(folder / LOCK_NAME, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except OSError as exc:
                raise RunError(f"cannot lock {folder}: {exc.strerror}") from exc
            try:
                fcntl.flock(fd, (fcntl.LOCK_SH if member else fcntl.LOCK_EX) | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _holder_record(fd)
                os.close(fd)
                raise RunLockedError(folder, holder) from None
            except OSError as exc:  # a file system without locks: refuse rather than race
                os.close(fd)
                raise RunError(f"cannot lock {folder} ({exc.strerror}); use a local folder") from exc
            if member:
                holder = _read_record(fd)
                if group is None or holder.get("group") != group:  # not our process 0's folder
                    os.close(fd)
                    raise RunLockedError(folder, holder or None)
                lock = cls._held[key] = cls(folder, fd, None, member=True)
                return lock
            stale = _read_record(fd) or None  # a record left by a holder that never released
            record = {"pid": os.getpid(), "host": platform.node(),
                      "since": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
            if group is not None:
                record["group"] = group
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
            lock = cls._held[key] = cls(folder, fd, stale)
            return lock

    def share(self) -> None:
        """Turns this exclusive lock shared, for the other processes of its group to join.
        Linux converts a flock by dropping it and taking the new one; a writer that took the
        folder in between makes this raise :class:`RunLockedError` instead of sharing with it."""
        try:
            fcntl.flock(self._fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunLockedError(self.folder, _read_record(self._fd)) from None

    def release(self) -> None:
        """Drops one hold; the last one unlocks (and, unless a group member, empties the record)."""
        with self._guard:
            self._count -= 1
            if self._count > 0 or self._fd < 0:
                return
            del self._held[os.path.realpath(self.folder)]
            fd, self._fd = self._fd, -1
            try:
                if not self.member:
                    os.ftruncate(fd, 0)  # empty: released cleanly, not stale
            finally:
                os.close(fd)  # closing drops the flock

    @classmethod
    def of(cls, folder: str | os.PathLike) -> "RunLock":
        """The lock this process holds on ``folder`` (:class:`RunError` if none)."""
        try:
            return cls._held[os.path.realpath(folder)]
        except KeyError:
            raise RunError(f"{folder}: this process holds no lock on it") from None

    @classmethod
    def holds(cls, folder: str | os.PathLike) -> bool:
        """Whether this process holds ``folder``'s lock."""
        return os.path.realpath(folder) in cls._held


def _holder_record(fd: int, wait_s: float = 1.0) -> dict[str, Any]:
    """The record of the live process that holds the lock on ``fd``: a holder writes it just
    after its flock succeeds, so an empty record is read again for up to ``wait_s`` (two runs
    started together otherwise saw the winner's lock before its pid)."""
    import time

    deadline = time.monotonic() + wait_s
    record = _read_record(fd)
    while not record and time.monotonic() < deadline:
        time.sleep(0.01)
        record = _read_record(fd)
    return record


def _read_record(fd: int) -> dict[str, Any]:
    try:
        text = os.pread(fd, 4096, 0).decode("utf-8", "replace").strip()
        record = json.loads(text) if text else {}
    except (OSError, ValueError):
        return {"unreadable": True}
    return record if isinstance(record, dict) else {"unreadable": True}


# Locks taken by prepare_run inside the current locked_stage call, released when it returns.
_stage_locks: contextvars.ContextVar[list[RunLock] | None] = contextvars.ContextVar(
    "foothold_stage_locks", default=None)


def locked_stage(fn: _Stage) -> _Stage:
    """Wraps a stage function: run-folder locks its :func:`prepare_run` calls take are held
    until it returns or raises (nested stages release theirs when they return)."""
    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        taken: list[RunLock] = []
        token = _stage_locks.set(taken)
        try:
            return fn(*args, **kwargs)
        finally:
            _stage_locks.reset(token)
            for lock in reversed(taken):
                lock.release()

    return wrapper  # type: ignore[return-value]


def lock_run_folder(out: str | os.PathLike, *, group: str | None = None, member: bool = False) -> RunLock:
    """Takes ``out``'s lock for the current stage (outside any stage: until the process exits);
    ``group`` and ``member`` as in :meth:`RunLock.acquire`."""
    lock = RunLock.acquire(out, group=group, member=member)
    taken = _stage_locks.get()
    if taken is None:
        atexit.register(lock.release)
    else:
        taken.append(lock)
    return lock


def prepare_run(out: str | os.PathLike, config: Any, *, kind: str, resume: bool = False,
                refuse_rerun: bool = False, check: Callable[[Path], None] | None = None,
                group: str | None = None) -> Path:
    """Locks (see :func:`locked_stage`), creates or, with ``resume``, reopens a run folder and
    records config and metadata.

    A folder that already holds a run of another config is refused, so a rerun never mixes
    results of different settings. ``check(out)`` runs under the lock before anything is
    written (a stage's own checks of what the folder holds); a refused call leaves the folder's
    files as they were. ``kind`` names the stage ("terrain", "sweep", "fit", ...); ``group`` is
    the token of a multi-process run whose process 0 this is (:meth:`RunLock.acquire`,
    :func:`join_run`).
    """
    out = check_out_folder(out)
    cfg = {"kind": kind, "config": to_jsonable(config), "config_hash": config_hash(config)}
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunError(f"cannot make run folder {out}: {exc.strerror}") from exc
    lock = lock_run_folder(out, group=group)
    meta_path = out / "meta.json"
    try:  # every check before the first write
        _check_rerun(out, cfg, kind=kind, resume=resume, refuse_rerun=refuse_rerun)
        old_meta = _read_json(meta_path) if meta_path.exists() else None
        if check is not None:
            check(out)
    except BaseException:
        _release_now(lock)
        raise
    meta = {**run_metadata(), "pid": os.getpid()}
    if lock.stale:
        meta["took_over_stale_lock"] = lock.stale
    if old_meta is not None:
        earlier = old_meta.get("earlier_starts", [])
        meta["earlier_starts"] = [*(earlier if isinstance(earlier, list) else []),
                                  {k: old_meta.get(k) for k in ("started", "git_revision")}]
    atomic_write_json(out / "config.json", cfg)
    atomic_write_json(meta_path, meta)
    return out


def join_run(out: str | os.PathLike, config: Any, *, kind: str, group: str) -> Path:
    """Joins the run folder that process 0 of multi-process run ``group`` prepared
    (:func:`prepare_run` with ``group``, then :meth:`RunLock.share`): takes the folder's lock
    shared, as a member of the group, for the current stage, and checks that the folder holds
    this ``config`` of this ``kind``. Writes nothing."""
    out = Path(out)
    lock = lock_run_folder(out, group=group, member=True)
    try:
        cfg = _read_json(out / "config.json")
        if cfg.get("config_hash") != config_hash(config) or cfg.get("kind") != kind:
            differs = config_differences(cfg.get("config"), to_jsonable(config)) if cfg.get("kind") == kind else []
            raise RunError(f"{out} holds a {cfg.get('kind')!r} run of config {cfg.get('config_hash')}, this "
                           f"process has a {kind!r} run of {config_hash(config)}"
                           + (f" (differs in {'; '.join(differs)})" if differs else "")
                           + "; start every process of a group with the same command")
    except BaseException:
        _release_now(lock)
        raise
    return out


# Serialises the read-modify-write of a folder's shared files (a sweep's manifest) among the
# processes that hold the folder; its content is the revision of the last write.
UPDATE_LOCK_NAME = ".update.lock"


class Revision:
    """The revision counter of :func:`update_lock`: ``current`` is the last one written."""

    def __init__(self, fd: int):
        self._fd = fd
        text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
        self.current = int(text) if text.isdigit() else 0

    def commit(self, revision: int) -> None:
        """Records ``revision`` as the last one written (after the file itself was replaced)."""
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"{int(revision)}\n".encode(), 0)
        os.fsync(self._fd)
        self.current = int(revision)


@contextlib.contextmanager
def update_lock(folder: str | os.PathLike):
    """Holds ``<folder>/.update.lock`` exclusively (waiting for it: others hold it for one
    read-modify-write only) and yields its :class:`Revision`. Every process of a run folder,
    alone or in a group, changes the folder's manifest only inside it, so no update is lost; the
    revision lets a reader see that it read a manifest older than the last write (a network
    file system's cached copy) instead of building on it."""
    path = Path(folder) / UPDATE_LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    except OSError as exc:
        raise RunError(f"cannot lock {path}: {exc.strerror}") from exc
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError as exc:
            raise RunError(f"cannot lock {path} ({exc.strerror}); use a local folder") from exc
        yield Revision(fd)
    finally:
        os.close(fd)


def _check_rerun(out: Path, cfg: dict[str, Any], *, kind: str, resume: bool, refuse_rerun: bool) -> None:
    cfg_path = out / "config.json"
    if not cfg_path.exists():
        return
    old = _read_json(cfg_path)
    if old.get("config_hash") != cfg["config_hash"] or old.get("kind") != kind:
        differs = config_differences(old.get("config"), cfg["config"]) if old.get("kind") == kind else []
        raise RunError(
            f"{out} already holds a {old.get('kind')!r} run with another config "
            f"(hash {old.get('config_hash')} != {cfg['config_hash']}"
            + (f"; differs in {'; '.join(differs)}" if differs else "")
            + "); choose a new --out or the folder's settings"
        )
    if not resume and refuse_rerun:
        raise RunError(f"{out} already holds this sweep; pass --resume to continue it")


def config_differences(old: Any, new: Any, *, limit: int = 6) -> list[str]:
    """Where two JSON configs differ, as ``"trial.sim.mjx_gathers: False in the folder, True
    now"`` lines (at most ``limit``, then a count of the rest): what a refused rerun names."""
    found: list[str] = []

    def short(value: Any) -> str:  # a long list or string is cut, not spelled out
        text = repr(value)
        return text if len(text) <= 60 else text[:57] + "..."

    def walk(a: Any, b: Any, path: str) -> None:
        if isinstance(a, dict) and isinstance(b, dict):
            for key in sorted(set(a) | set(b), key=str):
                sub = f"{path}.{key}" if path else str(key)
                if key not in a:
                    found.append(f"{sub}: absent in the folder, {short(b[key])} now")
                elif key not in b:
                    found.append(f"{sub}: {short(a[key])} in the folder, absent now")
                else:
                    walk(a[key], b[key], sub)
        elif a != b:
            found.append(f"{path or 'config'}: {short(a)} in the folder, {short(b)} now")

    walk(old, new, "")
    return found[:limit] + ([f"{len(found) - limit} more"] if len(found) > limit else [])


def _release_now(lock: RunLock) -> None:
    """Gives back the hold :func:`lock_run_folder` just took (a refused prepare_run)."""
    taken = _stage_locks.get()
    if taken is not None and taken and taken[-1] is lock:
        taken.pop()
    lock.release()


def read_json_object(path: str | os.PathLike, error: type[Exception], hint: str = "") -> dict[str, Any]:
    """The JSON object in ``path``, or ``error`` (with ``hint`` appended) when the file is not
    UTF-8 JSON or holds another JSON value."""
    try:
        obj = json.loads(Path(path).read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(f"{path} is not readable JSON ({exc}){hint}") from exc
    if not isinstance(obj, dict):
        raise error(f"{path} does not hold a JSON object{hint}")
    return obj


def _read_json(path: Path) -> dict[str, Any]:
    return read_json_object(path, RunError, "; move the folder aside or choose a new --out")


def describe_kept(out: str | os.PathLike) -> str:
    """One line on what a run folder holds after a stop: shards of a sweep, EA checkpoints of a
    fit, or its count of finished files."""
    out = Path(out)
    if not out.is_dir():
        return f"nothing was written to {out}"
    manifest = out / "manifest.json"
    if manifest.is_file():
        try:
            obj = json.loads(manifest.read_text())
            return (f"{out} keeps {len(obj.get('shards', []))} of {obj.get('n_shards')} shards, "
                    f"checksummed in manifest.json")
        except (OSError, ValueError, AttributeError, TypeError):
            pass
    checkpoints = sorted((out / "checkpoints").glob("*.npz")) if (out / "checkpoints").is_dir() else []
    if checkpoints:
        return f"{out} keeps {len(checkpoints)} EA checkpoint(s) in checkpoints/"
    files = [p for p in out.rglob("*") if p.is_file() and not p.name.startswith(".")]
    return f"{out} keeps {len(files)} finished file(s) (each written whole or not at all)"
