"""Run folders: resolved config, package versions, device and git revision, atomic writes.

Every stage that writes results does so into ``runs/<name>/``. Before computing, a run writes
``config.json`` (the resolved, frozen config) and ``meta.json`` (versions, device, git revision,
start time), so that any figure or dataset can be traced back to the code and settings that made it.
Writes go through a temporary file in the same folder and ``os.replace``, so an interrupted run
never leaves a half-written file in place of a good one.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import importlib.metadata
import json
import os
import platform
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

PACKAGES = ("foothold", "jax", "jaxlib", "mujoco", "mujoco-mjx", "evosax", "optax", "flax", "numpy")


class RunError(RuntimeError):
    """A run folder cannot be used as asked (exists with another config, not writable, ...)."""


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


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Writes ``data`` to ``path`` through a temporary file and ``os.replace``."""
    path = Path(path)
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


def device_description() -> dict[str, Any]:
    """What JAX computes on, plus the host CPU; never initialises a backend that is not there."""
    info: dict[str, Any] = {
        "host": platform.node(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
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


def prepare_run(out: str | os.PathLike, config: Any, *, kind: str, resume: bool = False,
                refuse_rerun: bool = False) -> Path:
    """Creates (or, with ``resume``, reopens) a run folder and records config and metadata.

    A folder that already holds a run of another config is refused, so a rerun never mixes
    results of different settings. ``kind`` names the stage ("terrain", "sweep", "fit", ...).
    """
    out = Path(out)
    cfg = {"kind": kind, "config": to_jsonable(config), "config_hash": config_hash(config)}
    cfg_path = out / "config.json"
    if cfg_path.exists():
        old = json.loads(cfg_path.read_text())
        if old.get("config_hash") != cfg["config_hash"] or old.get("kind") != kind:
            raise RunError(
                f"{out} already holds a {old.get('kind')!r} run with another config "
                f"(hash {old.get('config_hash')} != {cfg['config_hash']}); choose a new --out"
            )
        if not resume and refuse_rerun:
            raise RunError(f"{out} already holds this sweep; pass --resume to continue it")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(cfg_path, cfg)
    meta_path = out / "meta.json"
    meta = run_metadata()
    if meta_path.exists():
        old_meta = json.loads(meta_path.read_text())
        meta["earlier_starts"] = [*old_meta.get("earlier_starts", []),
                                  {k: old_meta.get(k) for k in ("started", "git_revision")}]
    atomic_write_json(meta_path, meta)
    return out
