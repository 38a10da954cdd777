"""Devices (foothold.devices): the compilation cache folder, batch sizes by device count and
memory, process groups; MJX rollouts split over two (XLA:CPU host) devices give the bytes of one
device, walks agree within a stated tolerance (slow)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from foothold import devices

# Walks on two XLA:CPU host devices against one (slow test, run with ONE_EIGEN_THREAD below):
# XLA:CPU compiles the two-device program with other loop splits than the one-device one, and a
# walker's last bits depend on its lane there (devices.device_batch), so walkers end apart after
# three steps: 2.0e-7 m of trunk position with one Eigen thread, 3.6e-5 m with the default
# threads, where the K3 of the chosen cells also differ by up to 1.2e-5 rad (AVX2 CPU, 2 cores;
# 1.3e-5 m on an earlier machine); the footholds chosen are the same
WALK_DEVICE_TOLERANCE = 1e-4  # m
# XLA:CPU runs a contraction over the threads of a device's Eigen pool, which N host devices
# share, so one device of a 2-core CPU splits some of MJX's sums where each of two does not: on
# an AVX2 CPU (AMD EPYC, 2 cores) 60 steps of four stance worlds ended up to 2.2e-7 apart (m, rad).
# With Eigen on one thread the split is none on either side, and the bytes are the same.
ROLLOUT_DEVICE_TOLERANCE = 1e-6
ONE_EIGEN_THREAD = "--xla_cpu_multi_thread_eigen=false"


def test_cache_folder_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv(devices.CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert devices.cache_dir() == tmp_path / "xdg" / "foothold" / "jax"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert devices.cache_dir() == Path(os.path.expanduser("~")) / ".cache" / "foothold" / "jax"
    monkeypatch.setenv(devices.CACHE_ENV, str(tmp_path / "mine"))
    assert devices.cache_dir() == tmp_path / "mine"
    for off in ("off", "0", "OFF", "none"):
        monkeypatch.setenv(devices.CACHE_ENV, off)
        assert devices.cache_dir() is None


def test_cache_is_set_before_jax_starts(tmp_path):
    """In a fresh process the commands set JAX's cache through its environment (jax not imported
    yet); the folder is made and JAX uses it."""
    code = ("import sys; from foothold import devices; folder = devices.use_compilation_cache(); "
            "assert 'jax' not in sys.modules; import jax; print(folder, jax.config.jax_compilation_cache_dir, "
            "jax.config.jax_persistent_cache_min_compile_time_secs)")
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env[devices.CACHE_ENV] = str(tmp_path / "cache")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    folder, used, min_s = run.stdout.split()
    assert folder == used == str(tmp_path / "cache") and float(min_s) == devices.CACHE_MIN_COMPILE_S
    assert (tmp_path / "cache").is_dir()
    env[devices.CACHE_ENV] = "off"
    run = subprocess.run([sys.executable, "-c", code.replace("assert 'jax' not in sys.modules; ", "")],
                         capture_output=True, text=True, env=env, timeout=120)
    assert run.returncode == 0 and run.stdout.split()[0] == "None", run.stderr[-2000:]


def test_device_batches_keep_lanes_on_the_cpu_and_split_on_accelerators():
    # XLA:CPU: the per-device program of one device, whatever the count
    assert devices.device_batch(100, 1, "cpu", 32) == devices.device_batch(100, 4, "cpu", 32) == 32
    assert devices.device_batch(5, 2, "cpu", 32) == 5
    assert devices.device_batch(5, 2, "cpu") == 5
    # an accelerator splits the batch evenly
    assert devices.device_batch(8960, 1, "gpu") == 8960
    assert devices.device_batch(8960, 3, "gpu") == 2987
    assert devices.padded(8960, 3) == 8961 and devices.padded(4, 4) == 4
    np.testing.assert_array_equal(devices.pad_index(4, 4, 6), [4, 5, 5, 5])


def test_batch_for_memory():
    assert devices.batch_for_memory(80 * 2**30, 232_000) == int(0.5 * 80 * 2**30 // 232_000)
    assert devices.batch_for_memory(10, 1e6) == 1  # at least one item
    assert devices.batch_for_memory(10_000, 100, share=1.0) == 100
    for bad in (0, -1, float("nan"), float("inf")):
        with pytest.raises(devices.DeviceError, match="footprint"):
            devices.batch_for_memory(10_000, bad)
    with pytest.raises(devices.DeviceError, match="share"):
        devices.batch_for_memory(10_000, 100, share=1.5)


def test_process_groups_are_bounded_and_split_shards():
    one = devices.ProcessGroup()
    assert not one.distributed and one.owns(0) and one.owns(7) and one.broadcast(5) == 5
    one.barrier("nothing to wait for")
    group = devices.ProcessGroup(coordinator="node-1.example:8476", num_processes=3, process_id=1)
    assert [i for i in range(8) if group.owns(i)] == [1, 4, 7]
    assert devices.ProcessGroup(coordinator="[::1]:1", num_processes=2).distributed
    for bad, field in ((dict(num_processes=0), "num_processes"), (dict(num_processes=2), "coordinator"),
                       (dict(num_processes=2, coordinator="host"), "coordinator"),
                       (dict(num_processes=2, coordinator="host:70000"), "coordinator"),
                       (dict(num_processes=2, coordinator="host:1", process_id=2), "process_id"),
                       (dict(num_processes=devices.MAX_PROCESSES + 1, coordinator="h:1"), "num_processes"),
                       (dict(process_id=-1), "process_id")):
        with pytest.raises(devices.DeviceError) as err:
            devices.ProcessGroup(**bad)
        assert err.value.field == field


def test_device_kinds_name_files():
    import jax

    kind = devices.device_kind(jax.local_devices()[0])
    assert kind.startswith("cpu-") and kind.endswith("cores") and "/" not in kind
    record = devices.mesh_record(devices.batch_mesh())
    assert record["n_devices"] == len(jax.local_devices()) and record["device_kinds"][0] == kind


# One MJX-JAX rollout of four trial worlds over 60 steps, two worlds per device (the CPU chunk
# patched down from 32), on however many host devices XLA_FLAGS gives; the recording as .npz.
_ROLLOUT = """
import sys
import numpy as np
from foothold import devices, sim, trials
from foothold.terrain import primitive_grid
devices.use_compilation_cache(min_compile_s=1.0)
sim.MJX_CPU_CHUNK["surface"] = 2
config = trials.TrialConfig(backend="mjx")
grid = primitive_grid()
rng = np.random.default_rng(3)
variants = [grid[i] for i in (37, 95, 150, 270)]
batch = trials.validate_batch(trials.primitive_batch(variants, rng.uniform(-0.02, 0.02, (4, 6, 2)),
                                                     np.tile([[1.0, 0.0]], (4, 1))))
plan = trials.plan_trials(batch, config)
model = trials.world_model(config)
rec = sim.simulate(model, sim.hfield_batch(batch.heights), plan.qpos0, np.zeros((4, model.nv)),
                   plan.ctrl[:, :60], (10, 30, 45, 59), config=config.sim, backend="mjx")
import jax
assert len(jax.local_devices()) == int(sys.argv[2]), jax.local_devices()
np.savez(sys.argv[1], **rec._asdict())
"""


def _host_devices_env(n: int, *flags: str) -> dict:
    env = dict(os.environ)
    kept = [f for f in env.get("XLA_FLAGS", "").split() if "force_host_platform_device_count" not in f]
    env["XLA_FLAGS"] = " ".join([*kept, f"--xla_force_host_platform_device_count={n}", *flags])
    return env


def _rollouts(tmp_path, *flags: str) -> tuple:
    """The recordings of :data:`_ROLLOUT` on one and on two host devices, under XLA ``flags``."""
    out = {}
    for n in (1, 2):
        out[n] = tmp_path / f"rollout_{n}{'_'.join(flags)}.npz"
        run = subprocess.run([sys.executable, "-c", _ROLLOUT, str(out[n]), str(n)], capture_output=True,
                             text=True, env=_host_devices_env(n, *flags), timeout=600)
        assert run.returncode == 0, run.stderr[-3000:]
    one, two = np.load(out[1]), np.load(out[2])
    assert one.files == two.files and np.isfinite(one["feet"]).all()
    return one, two


def test_mjx_rollout_on_two_host_devices_matches_one_byte_for_byte(tmp_path):
    """The batch split over two devices (devices.batch_map: one device's program per device,
    every world in its own lane) gives exactly the recording of one device, padding included,
    where XLA:CPU keeps each contraction on one thread (ONE_EIGEN_THREAD); with its default
    threads, within ROLLOUT_DEVICE_TOLERANCE."""
    one, two = _rollouts(tmp_path, ONE_EIGEN_THREAD)
    for name in one.files:
        assert one[name].tobytes() == two[name].tobytes(), name
    one, two = _rollouts(tmp_path)
    for name in one.files:
        np.testing.assert_allclose(one[name], two[name], atol=ROLLOUT_DEVICE_TOLERANCE, rtol=0, err_msg=name)


# A 9-trial MJX-JAX sweep in shards of 4 (TINY of test_collect), two worlds per device, on however
# many host devices XLA_FLAGS gives; prints each shard's sha256 and how often each jitted program
# of the sweep compiled.
_SWEEP = """
import dataclasses, hashlib, json, sys
import jax
from foothold import collect, devices, sim, trials
devices.use_compilation_cache(min_compile_s=1.0)
sim.MJX_CPU_CHUNK["surface"] = 2
TINY = collect.SweepConfig(n_variants=3, directions_deg=(30.0,), repeats=3, shard_trials=4,
                           trial=dataclasses.replace(trials.TrialConfig(), backend="mjx"))
out = collect.collect_primitives(TINY, sys.argv[1], progress=False, figures=False)
compiles = {"rollout": len(sim._RUNNERS),  # each built (traced and compiled) once, ahead of its first call
            "plan": trials._joint_targets._cache_size()}
print(json.dumps({"devices": len(jax.local_devices()), "compiles": compiles,
                  "mesh": json.load(open(out / "manifest.json"))["mesh"],
                  "shards": {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.glob("shard_*"))}}))
"""


@pytest.mark.slow
def test_mjx_sweep_on_two_host_devices_gives_the_shards_of_one_and_compiles_once(tmp_path):
    """Byte for byte where XLA:CPU keeps each contraction on one thread (ONE_EIGEN_THREAD)."""
    import json

    runs = {}
    for n in (1, 2):
        run = subprocess.run([sys.executable, "-c", _SWEEP, str(tmp_path / f"sweep_{n}")], capture_output=True,
                             text=True, env=_host_devices_env(n, ONE_EIGEN_THREAD), timeout=1200)
        assert run.returncode == 0, run.stderr[-3000:]
        runs[n] = json.loads(run.stdout.strip().splitlines()[-1])
    assert runs[1]["devices"] == 1 and runs[2]["devices"] == 2
    assert runs[2]["mesh"]["n_devices"] == 2 and runs[2]["mesh"]["device_kinds"] == [devices.device_kind(None)] * 2
    assert len(runs[1]["shards"]) == 3 and runs[1]["shards"] == runs[2]["shards"]
    for n in (1, 2):  # one compile per shape: the rollout once for all three shards, the plan once
        assert runs[n]["compiles"] == {"rollout": 1, "plan": 1}, runs[n]


_WALK = """
import sys
import numpy as np
from foothold import devices, gait, walk, walk_sim
from foothold.terrain import Terrain
devices.use_compilation_cache(min_compile_s=1.0)
n = int(round(1.0 / 0.005)) + 1
z = (0.004 * np.random.default_rng(0).random((n, n))).astype(np.float32)
terrain = walk.prepare_terrain(Terrain(z=z, cell=0.005, origin=(-0.5, -0.5)))
config = walk.WalkConfig(steps=3, path="straight", backend="mjx")
cmds = gait.commands(config.path, config.steps, config.gait)
starts = np.array([[-0.2, 0.0, 0.0], [-0.2, 0.01, 0.0], [-0.2, -0.01, 0.0]])
batch = walk_sim.Batch(terrains=(terrain,) * 3, choices=np.array([0, 1, 1]), starts=starts,
                       commands=np.repeat(cmds[None], 3, axis=0))
w = walk_sim.run(batch, config, (), progress=False)
first, = walk_sim._PROGRAMS.values()
again = walk_sim.run(batch, config, (), progress=False)  # the kept program: no second trace or compile
program, = walk_sim._PROGRAMS.values()
assert program is first and program._cache_size() == 1, "the second walk traced its program again"
assert np.array_equal(again.qpos, w.qpos)
np.savez(sys.argv[1], **{k: v for k, v in w._asdict().items() if k != "env_steps"})
"""


@pytest.mark.slow
def test_mjx_walks_on_two_host_devices_agree_with_one(tmp_path):
    """Three walkers (nominal and random footholds) split over two host devices: the same
    footholds, trunk poses within WALK_DEVICE_TOLERANCE of one device's; a second walk of the
    same batch reuses the compiled program (walk_sim._mjx_program) and gives the same walk."""
    out = {}
    for n in (1, 2):
        out[n] = tmp_path / f"walk_{n}.npz"
        run = subprocess.run([sys.executable, "-c", _WALK, str(out[n])], capture_output=True, text=True,
                             env=_host_devices_env(n, ONE_EIGEN_THREAD), timeout=1200)
        assert run.returncode == 0, run.stderr[-3000:]
    one, two = np.load(out[1]), np.load(out[2])
    for name in ("cell", "found", "features", "finite"):
        np.testing.assert_array_equal(one[name], two[name], err_msg=name)
    np.testing.assert_allclose(one["qpos"][..., :3], two["qpos"][..., :3], atol=WALK_DEVICE_TOLERANCE, rtol=0)


def test_host_map_gives_the_bits_of_one_call_for_any_chunking():
    """Chunks of the leading axis in threads (the last one padded) give exactly what one call of
    a world-by-world function gives on the whole batch, trees of outputs included."""
    import jax
    import jax.numpy as jnp

    @jax.jit
    def per_world(x, k):
        return jax.lax.map(lambda a: (jnp.sin(a[0]) * jnp.exp(a[1]), a[1] * 2), (x, k))

    rng = np.random.default_rng(3)
    x, k = rng.normal(size=(37, 5)).astype(np.float32), rng.normal(size=(37,)).astype(np.float32)
    with devices.on_host():
        whole = [np.asarray(a) for a in per_world(x, k)]
    for chunk, workers in ((1, 4), (8, 2), (10, 3), (37, None), (64, None)):
        got = devices.host_map(per_world, [x, k], chunk=chunk, workers=workers)
        assert len(got) == 2 and got[0].shape == (37, 5) and got[1].shape == (37,)
        np.testing.assert_array_equal(got[0], whole[0])
        np.testing.assert_array_equal(got[1], whole[1])
