"""The scatters of the stance trials' MJX rollout program, with and without
``SimConfig.mjx_gathers``: how many, how many not marked ``unique_indices`` (those XLA rewrites
into a slower ordered form under ``--xla_gpu_deterministic_ops``), and where each comes from
(docs/design/physics.md §6).

    PYTHONPATH=src python benchmarks/rollout_scatters.py [--out FILE.json]
"""
import argparse
import collections
import json

import jax
import jax.numpy as jnp
from jax.extend import core as jcore

from foothold import devices, sim, trials


def walk(jaxpr, out):
    for e in jaxpr.eqns:
        if "scatter" in e.primitive.name:
            tb = e.source_info.traceback
            frames = [f"{f.file_name.split('site-packages/')[-1].split('src/')[-1]}:{f.line_num}" for f in tb.frames
                      if "mujoco" in f.file_name or "foothold" in f.file_name][:2] if tb else []
            out[(e.primitive.name, bool(e.params.get("unique_indices")), " <- ".join(frames))] += 1
        for p in e.params.values():
            for sub in (p if isinstance(p, (list, tuple)) else [p]):
                if isinstance(sub, jcore.ClosedJaxpr):
                    walk(sub.jaxpr, out)
                elif isinstance(sub, jcore.Jaxpr):
                    walk(sub, out)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="write the counts as JSON here too")
    args = parser.parse_args()
    config = trials.TrialConfig(backend="mjx")
    model, physics = trials.world_model(config), config.sim
    batch, n_steps = 4, 10
    specs = [jax.ShapeDtypeStruct((batch, *shape), jnp.float32) for shape in
             ((model.nhfielddata,), (model.nq,), (model.nv,), (n_steps, model.nu))]
    report = {"jax": jax.__version__}
    for gathers in (False, True):
        program = sim._rollout_program(model, n_steps, (n_steps - 1,), "jax", physics.mjx_contacts,
                                       physics.mjx_collider, devices.batch_mesh(), sim.MjxSwaps(gathers=gathers))
        found = collections.Counter()
        walk(jax.make_jaxpr(program)(*specs).jaxpr, found)
        report[f"gathers={gathers}"] = {
            "scatters": sum(found.values()),
            "not_unique": sum(n for (_, unique, _), n in found.items() if not unique),
            "sources": [{"op": op, "unique": unique, "from": where, "count": n}
                        for (op, unique, where), n in sorted(found.items())]}
        print(f"mjx_gathers={gathers}: {report[f'gathers={gathers}']['scatters']} scatters per step, "
              f"{report[f'gathers={gathers}']['not_unique']} not marked unique")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
