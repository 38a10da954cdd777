"""Where an MJX step of the trial scene spends its time: full step vs its collision part.

Times, for one batch of stance-trial worlds at their initial pose (feet on the primitives), the
vmapped jitted ``mjx.step`` and the vmapped kinematics + collision of the same worlds (the
sphere-hfield pairs of the six feet, foothold.mjx_collision), each after a warm-up call, over
--repeats calls. compile_s apart. The gap between the two is dynamics + constraint solver.

    PYTHONPATH=src python benchmarks/bench_step_parts.py --batch 8192        # on a GPU
    ... --set joint_limits=1 --contacts 4 --collider prisms                  # the settings before 6f2227d

Writes benchmarks/results/step_parts_<device>_b<batch>[_<collider><contacts>][_<--set items>].json.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from _common import device_name, make_batch, override_text, parse_overrides  # noqa: E402

from foothold import mjx_collision, sim, trials  # noqa: E402
from foothold.runs import atomic_write_json, run_metadata  # noqa: E402


def timed(fn, args, repeats: int) -> tuple[float, float]:
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = fn(*args)
    jax.block_until_ready(out)
    per_call = (time.perf_counter() - t0) / repeats
    return first - per_call, per_call


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--contacts", type=int, choices=(2, 4),
                        help="contacts per foot (default: TrialConfig().sim.mjx_contacts)")
    parser.add_argument("--collider", choices=("prisms", "surface"),
                        help="prisms (MJX's, fixed) or surface (default: TrialConfig().sim.mjx_collider)")
    parser.add_argument("--set", default="", metavar="NAME=VALUE,...", type=override_text,
                        help="other TrialConfig overrides, e.g. joint_limits=1 (as bench_trials.py)")
    parser.add_argument("--out-dir", default=str(Path(__file__).resolve().parent / "results"))
    args = parser.parse_args(argv)

    import jax
    import jax.numpy as jnp
    from mujoco import mjx
    from mujoco.mjx._src import collision_driver, smooth

    extra = parse_overrides(args.set)  # named in the file name; --contacts/--collider have their tag
    overrides = dict(extra)
    if args.contacts:
        overrides["mjx_contacts"] = args.contacts
    if args.collider:
        overrides["mjx_collider"] = args.collider
    config = trials.TrialConfig(backend="mjx").with_overrides(**overrides)
    physics = config.sim
    batch = trials.validate_batch(make_batch(args.batch))
    model = trials.world_model(config)
    plan = trials.plan_trials(batch, config)
    mx = mjx.put_model(model)
    in_axes = jax.tree_util.tree_map(lambda _: None, mx).replace(hfield_data=0)
    hfield = jnp.asarray(sim.hfield_batch(batch.heights))
    qpos = jnp.asarray(plan.qpos0, jnp.float32)
    ctrl = jnp.asarray(plan.ctrl[:, 0])

    def data(m, q, u):
        return mjx.make_data(m).replace(qpos=q, ctrl=u)

    @jax.jit
    def step(h, q, u):
        return jax.vmap(lambda m, q, u: mjx.step(m, data(m, q, u)).qpos, in_axes=(in_axes, 0, 0))(
            mx.replace(hfield_data=h), q, u)

    @jax.jit
    def collide(h, q, u):
        def one(m, q, u):
            d = smooth.kinematics(m, data(m, q, u))
            return collision_driver.collision(m, d)._impl.contact.dist
        return jax.vmap(one, in_axes=(in_axes, 0, 0))(mx.replace(hfield_data=h), q, u)

    @jax.jit
    def kinematics(h, q, u):
        return jax.vmap(lambda m, q, u: smooth.kinematics(m, data(m, q, u)).xpos, in_axes=(in_axes, 0, 0))(
            mx.replace(hfield_data=h), q, u)

    parts = {}
    with mjx_collision.use(physics.mjx_contacts, physics.mjx_collider):  # each function traces here
        for name, fn in (("step", step), ("kinematics_collision", collide), ("kinematics", kinematics)):
            compile_s, per_call = timed(fn, (hfield, qpos, ctrl), args.repeats)
            parts[name] = {"compile_s": compile_s, "per_call_s": per_call,
                           "env_steps_per_s": args.batch / per_call}
    # make_data inside each call is part of every row; the step row is the throughput ceiling of
    # one step from a fresh Data (no warm start), the collision share is its fraction
    report = {"benchmark": "step_parts", "device": device_name("mjx"), "batch": args.batch,
              "contacts": physics.mjx_contacts, "collider": physics.mjx_collider,
              "joint_limits": physics.joint_limits, "overrides": overrides,
              "repeats": args.repeats, "parts": parts,
              "collision_share_of_step": (parts["kinematics_collision"]["per_call_s"]
                                          - parts["kinematics"]["per_call_s"]) / parts["step"]["per_call_s"],
              "metadata": run_metadata()}
    name = re.sub(r"[^A-Za-z0-9_.-]+", "-", f"step_parts_{report['device']}_b{args.batch}"
                  + ("" if (physics.mjx_contacts, physics.mjx_collider) == (4, "prisms")
                     else f"_{physics.mjx_collider}{physics.mjx_contacts}")
                  + "".join(f"_{k}{v}" for k, v in sorted(extra.items())))
    path = Path(args.out_dir) / f"{name}.json"
    atomic_write_json(path, report)
    print(json.dumps({k: v for k, v in report.items() if k != "metadata"}))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
