"""A timeline of one ``foothold`` command: when each phase of a sweep starts and ends, and in
which thread (docs/design/physics.md §6, "The sweeps on a GPU").

Runs the command in this process with the sweep's phases wrapped (sweep plan, each shard's
batch, trial plan and height fields, the MJX program's build, the wait for the devices, the
features, the shard files, the figures) and prints one line per phase end to stderr:
``[prof <seconds since start> <thread>] < <phase> <seconds>``. With ``LOG_COMPILES=1`` JAX's own
log adds the tracing, lowering and XLA compile (or persistent-cache hit) of every program.

    LOG_COMPILES=1 FOOTHOLD_JAX_CACHE=/tmp/jax-cache PYTHONPATH=src \\
        python benchmarks/sweep_timeline.py collect primitives --preset paper --backend mjx \\
        --out /tmp/paper --no-progress 2> paper_cold.log

Run it twice with the same cache folder for a warm-cache timeline. The logs of the runs quoted
in the design notes are in ``benchmarks/acceptance/sweep_timelines/``.
"""
import time, sys, os, threading, functools, logging  # noqa: E401

T0 = time.perf_counter()


def log(msg):
    print(f"[prof {time.perf_counter() - T0:8.3f} {threading.current_thread().name[:12]:>12}] {msg}",
          file=sys.stderr, flush=True)


import jax  # noqa: E402

log("import jax")
from foothold import cli, collect, contact, dataset, sim, sweep_folder, trials  # noqa: E402

log("import foothold")
if os.environ.get("LOG_COMPILES"):
    jax.config.update("jax_log_compiles", True)
    logging.basicConfig(format="[jaxlog %(relativeCreated)8.0f ms] %(message)s", level=logging.WARNING)


def wrap(mod, name):
    fn = getattr(mod, name)

    @functools.wraps(fn)
    def inner(*a, **k):
        tic = time.perf_counter()
        log(f"> {mod.__name__.split('.')[-1]}.{name}")
        try:
            return fn(*a, **k)
        finally:
            log(f"< {mod.__name__.split('.')[-1]}.{name} {time.perf_counter() - tic:.3f}s")
    setattr(mod, name, inner)


for mod, name in [(collect, "resolve_shard_trials"), (collect, "plan_sweep"), (collect, "write_figures"),
                  (trials, "validate_batch"), (trials, "plan_trials"), (sim, "hfield_batch"), (trials, "primitive_batch"),
                  (sim, "_mjx_runner"), (contact, "mjx_contact_slots"), (trials, "finish_trials"),
                  (trials, "foothold_features"), (dataset, "write_shard"), (dataset, "update_manifest"),
                  (sweep_folder, "open_folder"), (sim, "_simulate_mjx")]:
    wrap(mod, name)
_result = sim.PendingRecording.result


def result(self):
    tic = time.perf_counter()
    log("> wait recording")
    r = _result(self)
    log(f"< wait recording {time.perf_counter() - tic:.3f}s")
    return r


sim.PendingRecording.result = result
rc = cli.main(sys.argv[1:])
log(f"done rc={rc}")
sys.exit(rc)
