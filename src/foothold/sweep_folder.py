"""The run folder of a primitive sweep (``foothold.collect``): its manifest's bookkeeping,
what a resume keeps, and how the processes of a multi-process run share one folder.

One process: it holds the folder's lock (``runs.prepare_run``) for the whole run and rewrites
the manifest read-modify-write (``dataset.update_manifest``) after each shard.

Several processes (``devices.ProcessGroup``, ``jax.distributed``), on one host or several
sharing the folder through one file system: process 0 draws a token and broadcasts it; it takes
the folder's lock exclusively (refused, as always, if any other writer holds it), writes
config, metadata and a manifest of the shards kept, records the token in the lock file and
turns its lock shared; it then broadcasts whether all that worked. The others take the lock
shared only if the lock file names their token (``runs.join_run``), so no outside writer, and
no process of another group, can take the folder while one of them lives. Shard i belongs to
process i mod N. Every manifest change of every process goes through
``dataset.update_manifest``, which holds ``runs.update_lock`` (an exclusive flock beside the
manifest, taken for one read-modify-write) and reads the manifest from disk inside it, so no
process builds on another's stale copy; the lock file's revision counter makes a reader wait
for a manifest as new as the last write where a network file system serves cached copies.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from foothold import dataset, devices, robot, runs, sim, terrain
from foothold.status import STATUS

if TYPE_CHECKING:
    from foothold.collect import SweepConfig


def new_manifest(config: SweepConfig, meta: dict[str, Any]) -> dict[str, Any]:
    """Manifest of a sweep; ``meta`` is the run folder's meta.json (versions, device, git)."""
    return {
        "format": dataset.DATASET_FORMAT,
        "kind": "primitive_sweep",
        "paper_section": "4.1 (second strategy: ground primitives)",
        "schema": dataset.schema(),
        "sample_fields": {k: {"unit": u, "doc": d} for k, (u, d) in dataset.SAMPLE_FIELDS.items()},
        "primitives": list(terrain.PRIMITIVES),
        # K1..K3 of the samples are computed on the foot surface (foothold.foot_surface)
        "feature_surface": {"surface": "foot", "foot_radius": robot.FOOT_RADIUS},
        "status_codes": dict(STATUS),
        "config": runs.to_jsonable(config),
        "config_hash": runs.config_hash(config),
        "seed": config.seed,
        "backend": config.trial.backend,
        "engine": sim.engine(config.trial.backend),
        "dt": config.trial.dt,
        "versions": meta["versions"],
        "device": meta["device"],
        "git_revision": meta["git_revision"],
        "shard_trials": config.shard_trials,
        "n_trials": config.n_trials,
        "n_shards": config.n_shards,
        "shards": [],
        # Wall time and env-steps (one world advanced one time step) of run_trials per shard,
        # compile included where the backend compiled during that shard.
        "timing": {},
        "counts": dataset.summarise_counts([]),
        "complete": False,
    }


def kept_records(out: Path, manifest: dict[str, Any], config: SweepConfig) -> list[dict[str, Any]]:
    """Shard records of an earlier sweep worth keeping (``dataset.kept_records``): each file
    holds exactly the trials the plan gives its shard."""
    from foothold.collect import shard_rows  # the plan's layout into shards is collect's

    def planned(index: int, checked) -> bool:
        rows, valid = shard_rows(config.n_trials, config.shard_trials, index)
        return np.array_equal(checked["trial"], np.where(valid, rows, -1))

    return dataset.kept_records(out, manifest, config.n_shards, "primitive_sweep",
                                lambda rec: config.shard_trials, planned)


def resumable(config: SweepConfig) -> Callable[[Path], None]:
    """prepare_run's check of a sweep folder to resume (``dataset.resume_check``); manifests
    older than the engine field: MuJoCo C data are unchanged, MJX-JAX data are not."""
    def old_engine(old) -> str:
        return old.get("engine", sim.engine("c") if old.get("backend") == "c" else "mjx-jax (stock collider)")

    return dataset.resume_check(runs.config_hash(config), sim.engine(config.trial.backend), old_engine=old_engine)


def physics_mesh(config: SweepConfig) -> dict[str, Any]:
    """What this process runs the sweep's physics on (the manifest's ``mesh``)."""
    if config.trial.backend == "c":
        host = devices.host_device()
        return {"n_devices": 1, "device_kinds": [devices.device_kind(host)], "platform": "cpu",
                "engine": "mujoco-c", "threads": os.cpu_count()}
    return devices.mesh_record(devices.batch_mesh())


def with_process(group: devices.ProcessGroup, mesh: dict[str, Any]):
    """The manifest change that records this process of the run and the mesh the run's
    processes make up together (``mesh``: devices summed, kinds in process order)."""
    import platform

    def change(manifest: dict[str, Any]) -> dict[str, Any]:
        me = {**group.record(), "host": platform.node(), "pid": os.getpid(), "mesh": mesh}
        procs = [p for p in manifest.get("processes", []) if p.get("process_id") != group.process_id]
        procs = sorted([*procs, me], key=lambda p: p["process_id"])
        manifest["processes"] = procs
        manifest["mesh"] = {"n_devices": sum(p["mesh"]["n_devices"] for p in procs),
                            "device_kinds": [k for p in procs for k in p["mesh"]["device_kinds"]],
                            "n_processes": group.num_processes,
                            "platform": mesh.get("platform")}
        return manifest

    return change


def open_folder(out, config: SweepConfig, group: devices.ProcessGroup, *, resume: bool,
                deterministic_xla: bool) -> Path:
    """Prepares the run folder (process 0: lock, config, metadata, a manifest of the shards
    kept) or, in the other processes of a group, joins it once process 0 has (module docstring)."""
    token = f"{group.broadcast(int.from_bytes(os.urandom(4), 'little') >> 1):08x}" if group.distributed else None
    failed = None
    if group.process_id == 0:
        try:
            out = runs.prepare_run(out, config, kind="sweep", resume=resume, refuse_rerun=True,
                                   check=resumable(config), group=token)
            manifest = new_manifest(config, json.loads((out / "meta.json").read_text()))
            manifest["xla_gpu_deterministic_ops"] = deterministic_xla
            if resume and (out / dataset.MANIFEST_NAME).exists():
                old = dataset.read_manifest(out)
                manifest["shards"] = kept_records(out, old, config)
                kept = {r["name"] for r in manifest["shards"]}
                old_timing = old.get("timing") if isinstance(old.get("timing"), dict) else {}
                manifest["timing"] = {k: v for k, v in old_timing.items() if k in kept}
            dataset.write_manifest(out, dataset.with_counts(manifest, config.n_shards))
            if group.distributed:
                runs.RunLock.of(out).share()
        except BaseException as exc:
            failed = exc
    if group.broadcast(int(failed is not None)):  # process 0's answer, on every process
        if failed is not None:
            raise failed
        raise runs.RunError(f"process 0 of this run could not prepare {out}; its own error says why")
    if group.process_id != 0:
        out = runs.join_run(out, config, kind="sweep", group=token)
    return Path(out)
