"""MJX physics of the stance trials with MJX's Newton solver loop or a fixed-count one, with or
without MJX's tree sums and hinge quaternions as gathers, with or without XLA's deterministic
GPU ops: times and a hash of the recording (physics.md §6).

    PYTHONPATH=src python benchmarks/mjx_solver_loop.py {while,fixed,gathers}[_cb][_tg0][_nodet] N

``fixed`` runs ``mujoco.mjx._src.solver.solve`` with its ``while_loop`` replaced by a
``fori_loop`` of ``opt.iterations`` steps in which worlds that are done keep their state (what
a vmapped while loop does to them), so the bits are MJX's, and XLA sees a loop of known trip
count, whose condition need not be read back to the host every iteration. ``gathers`` (MJX's
while loop) runs the trials with ``SimConfig.mjx_gathers`` (``foothold.mjx_gathers``: 13 of
``mjx.step``'s 65 scatters left; other round-off, so other bits). ``*_nodet`` leaves out
``--xla_gpu_deterministic_ops`` (which the sweeps set, ``collect.request_deterministic_xla``).
``*_cb*`` adds ``while`` and ``conditional`` to the commands XLA records into CUDA graphs
(``--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL``): the same kernels, so the same bits,
with the loops' conditions evaluated on the device instead of read back to the host. ``*_tg0*``
turns off XLA's Triton GEMM fusions (``--xla_gpu_enable_triton_gemm=false``): with deterministic
ops XLA takes the first of its tiling configs instead of autotuning them, and the dots go to
cuBLAS instead.
Prints one JSON line and appends it to ``$OUT/solver.jsonl``; the recording goes to
``$OUT/rec_<variant>_<N>.npz`` for comparing variants.
"""
import sys, time, os, json  # noqa: E401
variant, n = sys.argv[1], int(sys.argv[2])
import jax, jax.numpy as jnp
from mujoco.mjx._src import solver as S

def solve_fixed(m, d):
    """MJX's solve with its while loop run as a fixed count of m.opt.iterations, lanes that are done masked"""
    from mujoco.mjx._src import math
    def cond(ctx):
        improvement = S._rescale(m, d, ctx.prev_cost - ctx.cost)
        gradient = S._rescale(m, d, math.norm(ctx.grad))
        done = ctx.solver_niter >= m.opt.iterations
        done |= improvement < m.opt.tolerance
        done |= gradient < m.opt.tolerance
        return ~done
    def body(ctx):
        ctx = S._linesearch(m, d, ctx)
        ctx = S._update_constraint(m, d, ctx)
        ctx = S._update_gradient(m, d, ctx)
        assert m.opt.solver == S.SolverType.NEWTON
        return ctx.replace(search=-ctx.Mgrad, solver_niter=ctx.solver_niter + 1)
    qacc = d.qacc_smooth
    if not m.opt.disableflags & S.DisableBit.WARMSTART:
        warm = S.Context.create(m, d.replace(qacc=d.qacc_warmstart), grad=False)
        smth = S.Context.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
        qacc = jnp.where(warm.cost < smth.cost, d.qacc_warmstart, d.qacc_smooth)
    d = d.replace(qacc=qacc)
    ctx = S.Context.create(m, d)
    def step(_, ctx):
        go = cond(ctx)
        new = body(ctx)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(go, a, b), new, ctx)
    ctx = jax.lax.fori_loop(0, m.opt.iterations, step, ctx)
    return d.tree_replace({'qfrc_constraint': ctx.qfrc_constraint, 'qacc': ctx.qacc, '_impl.efc_force': ctx.efc_force})

if variant.startswith("fixed"):
    S.solve = solve_fixed
flags = [] if variant.endswith("nodet") else ["--xla_gpu_deterministic_ops=true"]
if "_cb" in variant:
    flags.append("--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL")
if "_tg0" in variant:
    flags.append("--xla_gpu_enable_triton_gemm=false")
os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", "")] + flags).strip()
import numpy as np
from foothold import trials, sim, bench_stages
from _common import array_digest  # after XLA_FLAGS: nothing here starts a backend
config = trials.TrialConfig(backend="mjx").with_overrides(mjx_gathers=variant.startswith("gathers"))
batch = trials.validate_batch(bench_stages.trial_batch(n))
model = trials.world_model(config)
plan = trials.plan_trials(batch, config)
hfield, qvel0 = sim.hfield_batch(batch.heights), np.zeros((n, model.nv))
t = time.perf_counter(); rec = trials.rollout(model, hfield, plan, config, qvel0); first = time.perf_counter() - t
t = time.perf_counter(); rec = trials.rollout(model, hfield, plan, config, qvel0); run = time.perf_counter() - t
h = array_digest(*rec)
out = dict(variant=variant, n=n, first_s=round(first, 2), run_s=round(run, 3), env_steps_per_s=round(n * 950 / run),
           hash=h, finite=int(np.sum(rec.finite)), slide_path_sum=float(np.nansum(rec.slide_path)),
           device=str(jax.devices()[0].device_kind), xla_flags=os.environ["XLA_FLAGS"])
print(json.dumps(out))
folder = os.environ.get("OUT", "/tmp")
with open(os.path.join(folder, "solver.jsonl"), "a") as f:
    f.write(json.dumps(out) + "\n")
np.savez_compressed(os.path.join(folder, f"rec_{variant}_{n}.npz"), **rec._asdict())
