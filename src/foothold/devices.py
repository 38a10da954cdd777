"""What a run computes on: the batch mesh over the local devices, the host CPU that plans,
device memory, the persistent compilation cache and the processes of a multi-host run (SPEC §8).

- **Batch mesh.** Batched MJX work (trial worlds, walkers) is split over every local device
  along one mesh axis (``BATCH_AXIS``): a 1-D ``jax.sharding.Mesh`` over ``jax.local_devices()``
  and a ``NamedSharding`` that shards the leading (batch) axis. Batches are padded to a
  multiple of the device count with copies of a real item, as the sweeps already pad their
  chunks. Per-item randomness is keyed by the item's index, never by its place on a device.
- **The host plans.** Host-side jitted work (trial plans, foot surfaces, features) runs on the
  host's CPU device (:func:`on_host`) whatever the accelerator, so it overlaps the
  accelerator's physics and gives the same plan on every machine.
- **Memory.** :func:`free_bytes` reads what the device allocator still has;
  :func:`batch_for_memory` turns it and a per-item footprint into a batch size.
- **Compilation cache.** JAX's persistent cache under the user's cache folder
  (``$XDG_CACHE_HOME/foothold/jax``, else ``~/.cache/foothold/jax``); ``FOOTHOLD_JAX_CACHE``
  names another folder, or ``off`` to disable it (:func:`use_compilation_cache`).
- **Process groups.** ``jax.distributed`` over several processes or hosts
  (:class:`ProcessGroup`): barriers and broadcasts go through JAX's own collectives; each
  process works on its local devices only.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import platform
import re
import sys
from pathlib import Path
from typing import Any, Sequence

from foothold import bounds

BATCH_AXIS = "batch"
CACHE_ENV = "FOOTHOLD_JAX_CACHE"
CACHE_OFF = ("off", "0", "none", "false", "no")
# JAX caches every compiled program, however fast it compiled: a sweep's small programs (trial
# plans, features) add up on every start, and the warm-cache measure used 0 too
CACHE_MIN_COMPILE_S = 0.0
MAX_PROCESSES = 4096
# Share of a device's free memory one batch may plan to use; the rest stays for XLA's own
# buffers, the next batch's inputs (dispatched while the last runs) and fragmentation
DEVICE_MEMORY_SHARE = 0.5


class DeviceError(ValueError):
    """A device, mesh or process-group request is invalid (bad coordinator, process id...)."""


# --- compilation cache --------------------------------------------------------------------

def cache_dir() -> Path | None:
    """The persistent compilation cache folder, or None when ``FOOTHOLD_JAX_CACHE`` is off."""
    value = os.environ.get(CACHE_ENV)
    if value is not None and value.strip().lower() in CACHE_OFF:
        return None
    if value:
        return Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "foothold" / "jax"


def use_compilation_cache(min_compile_s: float = CACHE_MIN_COMPILE_S) -> Path | None:
    """Turns JAX's persistent compilation cache on in :func:`cache_dir` (returns it) unless
    ``FOOTHOLD_JAX_CACHE`` is off or JAX's cache folder is set already (``JAX_COMPILATION_CACHE_DIR``
    or JAX's config: that one is kept). Before JAX is imported this sets JAX's environment variables,
    so importing jax stays lazy; afterwards it updates JAX's config."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    folder = cache_dir()
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:  # a read-only home: run without the cache rather than fail
        return None
    if "jax" in sys.modules:
        import jax

        if jax.config.jax_compilation_cache_dir:  # set by the caller already: theirs is kept
            return Path(jax.config.jax_compilation_cache_dir)
        jax.config.update("jax_compilation_cache_dir", str(folder))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_s))
    else:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = str(folder)
        os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(float(min_compile_s))
    return folder


def no_compilation_cache() -> None:
    """Turns JAX's persistent compilation cache off for this process (before its first
    compile), wherever it was turned on: what a benchmark of compile times needs."""
    os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)
    os.environ.pop("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", None)
    os.environ["JAX_ENABLE_COMPILATION_CACHE"] = "false"
    if "jax" in sys.modules:
        import jax

        jax.config.update("jax_enable_compilation_cache", False)


def compilation_cache_in_use() -> str | None:
    """The folder JAX's persistent cache writes to now, or None."""
    import jax

    if not jax.config.jax_enable_compilation_cache:
        return None
    return jax.config.jax_compilation_cache_dir or None


# --- the batch mesh -----------------------------------------------------------------------

def batch_mesh(devices: Sequence[Any] | None = None):
    """A 1-D mesh with axis :data:`BATCH_AXIS` over ``devices`` (default: every local device of
    JAX's default backend; in a multi-process run only this process's own)."""
    import jax
    import numpy as np
    from jax.sharding import Mesh

    devices = list(jax.local_devices() if devices is None else devices)
    if not devices:
        raise DeviceError("a batch mesh needs at least one device")
    return Mesh(np.array(devices), (BATCH_AXIS,))


def batch_sharding(mesh):
    """Leading axis split over the mesh's devices, every other axis whole."""
    from jax.sharding import NamedSharding, PartitionSpec

    return NamedSharding(mesh, PartitionSpec(BATCH_AXIS))


def batch_map(fn, mesh):
    """``fn`` (a function of batched arrays, leading axis = items) jitted over ``mesh``: every
    argument and result split along its leading axis, and each device running ``fn`` on its
    own slice (``jax.shard_map``), so that a device runs the program a single device would run
    on a batch of that size. Trial rollouts split this way over two XLA:CPU host devices give
    the bytes of one device where XLA keeps each contraction on one thread
    (``--xla_cpu_multi_thread_eigen=false``); with its default threads, the host devices share
    one Eigen pool and one device of a 2-core CPU splits some sums that two do not, so 60 steps
    ended up to 2.2e-7 apart on an AVX2 CPU (tests/test_devices.py); walks still differ in some
    lanes by about 1e-5 m after three steps there (XLA:CPU compiles the two-device program with
    other loop splits), which tests/test_devices.py states as a tolerance."""
    import jax
    from jax.sharding import PartitionSpec

    spec = PartitionSpec(BATCH_AXIS)
    sharding = batch_sharding(mesh)
    mapped = jax.shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    return jax.jit(mapped, in_shardings=sharding, out_shardings=sharding)


def mesh_key(mesh) -> tuple:
    """What identifies a mesh for a compiled program (its devices, in order)."""
    return tuple((d.platform, d.id) for d in mesh.devices.flat)


def mesh_record(mesh) -> dict[str, Any]:
    """What a manifest or benchmark record says about the mesh it ran on."""
    devices = list(mesh.devices.flat)
    return {"n_devices": len(devices), "device_kinds": [device_kind(d) for d in devices],
            "platform": devices[0].platform, "axis": BATCH_AXIS}


def device_batch(n: int, n_devices: int, platform: str, cpu_cap: int | None = None) -> int:
    """Items per device in one call for a batch of ``n`` over ``n_devices`` devices of
    ``platform``. On an accelerator the batch is split evenly. On XLA:CPU it is
    ``min(n, cpu_cap)`` whatever the device count: a world's last bits there depend on its lane
    in the vectorised loop (one world rolled out in MJX-JAX in a batch of 4 and of 2 ended up to
    6e-6 m apart), so each device runs the program one device would run, and each item keeps
    its lane, and results do not depend on how many devices there are."""
    if platform == "cpu":
        return min(int(n), int(cpu_cap or n))
    return -(-int(n) // int(n_devices))


def padded(n: int, multiple: int) -> int:
    """``n`` rounded up to a multiple of ``multiple`` (>= 1)."""
    return -(-int(n) // int(multiple)) * int(multiple)


def pad_index(start: int, size: int, n: int):
    """Indices ``start .. start + size - 1`` into ``n`` items, past the end repeating the last
    one (the padding rows of a batch: simulated like the others, then dropped)."""
    import numpy as np

    return np.arange(start, start + size).clip(max=n - 1)


# --- the host device ----------------------------------------------------------------------

def host_device():
    """This process's first CPU device (JAX always has a CPU backend beside an accelerator)."""
    import jax

    return jax.local_devices(backend="cpu")[0]


@contextlib.contextmanager
def on_host():
    """Jitted calls with uncommitted (numpy) inputs run on :func:`host_device` inside."""
    import jax

    with jax.default_device(host_device()):
        yield


# worlds per call of host_map: small enough that the host's threads share a batch (16 threads a
# gpu-preset shard, 2 threads a C batch of 256), large enough that each call's dispatch is negligible
HOST_CHUNK = 128


def host_map(fn, batched: Sequence[Any], *, chunk: int = HOST_CHUNK, workers: int | None = None):
    """``fn(*batched)`` on the host's CPU, computed chunk by chunk of the leading axis in
    parallel threads (XLA computes without the GIL), as numpy arrays of the same tree.

    For jitted functions that compute item by item (``lax.map``), so the result has the bits of
    one call on the whole batch; every chunk has the same shape (the last is padded by
    repeating its last item), so ``fn`` compiles once for any batch. One XLA:CPU call of a
    ``lax.map`` runs on one core, so a 16-core host plans a shard about 16x faster this way."""
    import jax
    import numpy as np
    from concurrent.futures import ThreadPoolExecutor

    batched = [np.asarray(a) for a in batched]
    n = batched[0].shape[0]

    def one(start: int):
        part = [a[start:start + chunk] for a in batched]
        short = min(chunk, n) - part[0].shape[0]
        if short:
            part = [np.concatenate([p, np.repeat(p[-1:], short, axis=0)]) for p in part]
        with on_host():  # jax.default_device is per thread
            return jax.tree.map(np.asarray, fn(*part))

    starts = range(0, n, chunk)
    if len(starts) == 1:
        return one(0)
    with ThreadPoolExecutor(min(len(starts), workers or os.cpu_count() or 1)) as pool:
        outs = list(pool.map(one, starts))
    return jax.tree.map(lambda *xs: np.concatenate(xs)[:n], *outs)


# --- device kinds and memory --------------------------------------------------------------

def device_kind(device: Any = None) -> str:
    """A short, file-name-safe name of a kind of device: ``cpu-x86_64-2cores`` for the host CPU
    (the machine's architecture and cores), else the accelerator's kind (``NVIDIA-H100-80GB-HBM3``)."""
    if device is None or device.platform == "cpu":
        return f"cpu-{platform.machine()}-{os.cpu_count()}cores"
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", str(getattr(device, "device_kind", device.platform))).strip("-")


def free_bytes(device: Any) -> int | None:
    """Bytes the device's allocator can still hand out (limit - in use), or None where the
    device does not say (XLA:CPU)."""
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if not stats or "bytes_limit" not in stats:
        return None
    return max(0, int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0)))


def batch_for_memory(free: int, per_item_bytes: float, *, share: float = DEVICE_MEMORY_SHARE) -> int:
    """Items (worlds, walkers) of ``per_item_bytes`` each that fit in ``share`` of ``free``
    bytes of one device; at least 1. Raises :class:`DeviceError` for a non-positive footprint."""
    if not (per_item_bytes > 0 and math.isfinite(per_item_bytes)):
        raise DeviceError(f"per-item footprint must be a positive number of bytes, got {per_item_bytes!r}")
    bounds.check_float(share, "share", error=DeviceError, low=0.0, high=1.0, low_open=True)
    return max(1, int(share * max(0, int(free)) // per_item_bytes))


# --- process groups -----------------------------------------------------------------------

_COORDINATOR = re.compile(r"^(?P<host>[A-Za-z0-9._-]+|\[[0-9A-Fa-f:]+\]):(?P<port>[0-9]{1,5})$")


@dataclasses.dataclass(frozen=True, kw_only=True)
class ProcessGroup:
    """The processes of one multi-process run (``jax.distributed``): ``num_processes`` of them,
    this one ``process_id``, the coordination service at ``coordinator`` (HOST:PORT, served by
    process 0). A group of one is a plain single-process run."""

    coordinator: str | None = None
    num_processes: int = 1
    process_id: int = 0

    def __post_init__(self) -> None:
        bounds.check_int(self.num_processes, "num_processes", error=DeviceError, low=1, high=MAX_PROCESSES)
        bounds.check_int(self.process_id, "process_id", error=DeviceError, low=0, high=self.num_processes - 1)
        if self.num_processes > 1:
            match = _COORDINATOR.match(self.coordinator or "")
            if not match or not 1 <= int(match["port"]) <= 65535:
                raise bounds.field_error(DeviceError, "coordinator",
                                         f"must be HOST:PORT with a port in [1, 65535], got {self.coordinator!r}")

    @property
    def distributed(self) -> bool:
        return self.num_processes > 1

    def owns(self, index: int) -> bool:
        """Whether work item ``index`` (a shard) is this process's: item i goes to process
        i mod N, so the split depends only on N and every item has exactly one owner."""
        return int(index) % self.num_processes == self.process_id

    def initialize(self, timeout_s: int = 300) -> "ProcessGroup":
        """Starts ``jax.distributed`` (before any JAX computation in this process; process 0
        serves the coordinator). A group of one does nothing."""
        if self.distributed:
            import jax

            jax.distributed.initialize(coordinator_address=self.coordinator, num_processes=self.num_processes,
                                       process_id=self.process_id, initialization_timeout=int(timeout_s))
        return self

    def barrier(self, name: str) -> None:
        """Returns once every process of the group has reached the barrier ``name``."""
        if self.distributed:
            from jax.experimental import multihost_utils

            multihost_utils.sync_global_devices(name)

    def broadcast(self, value: int) -> int:
        """Process 0's ``value`` (an int32: JAX computes in 32 bits) on every process."""
        if not self.distributed:
            return int(value)
        import numpy as np
        from jax.experimental import multihost_utils

        return int(multihost_utils.broadcast_one_to_all(np.int32(value)))

    def record(self) -> dict[str, Any]:
        return {"num_processes": self.num_processes, "process_id": self.process_id,
                "coordinator": self.coordinator}
