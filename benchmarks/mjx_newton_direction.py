"""One Newton direction of the stance world, batched: MJX's (``(J.T * w) @ J``, ``M +`` it,
symmetrised, ``cho_factor`` / ``cho_solve``), the same product with ``foothold.mjx_tree``'s
factor and solve kernels (what ``mjx_tree=1`` runs), and ``foothold.mjx_newton``'s one kernel
(in Pallas' interpreter off the GPU) (physics.md §6).

    PYTHONPATH=src python benchmarks/mjx_newton_direction.py [--batch 16384]

The mass matrices are random symmetric positive definite ones with the dof tree's pattern, the
Jacobians random with the pattern of the stance world's contact rows (each row on the trunk and
one leg), the rows' weights random with a quarter of them zero (``mjx_hessian.jacobians``). Ten
directions per call inside one jitted scan, each from the last one's gradient, with ``M`` and
``J`` fixed as in the solver's loop; the fastest of five calls after a first (compile) call.
Prints one JSON line: microseconds per direction of the whole batch for each form, and each
form's largest difference from MJX's in the sum of the ten directions (the first call's output:
each form compiles once), relative to that sum's largest entry.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from _common import time_program  # noqa: E402
from foothold import mjx_newton, mjx_tree, trials  # noqa: E402
from mjx_hessian import jacobians  # noqa: E402
from mjx_tree_factor import tree_matrices  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=None, help="worlds (default 16384 on a GPU, 256 on the CPU)")
    parser.add_argument("--rows", type=int, default=48, help="constraint rows per world (the stance world's 48)")
    args = parser.parse_args(argv)
    gpu = jax.default_backend() == "gpu"
    n = args.batch or (16384 if gpu else 256)
    parent = tuple(int(p) for p in trials.world_model(trials.TrialConfig(backend="mjx")).dof_parentid)
    tree = mjx_tree.tree_of(parent)
    rng = np.random.default_rng(0)
    m = jnp.asarray(tree_matrices(parent, n, rng), jnp.float32)
    j, w = (jnp.asarray(x) for x in jacobians(tree, n, args.rows, rng))
    g = jnp.asarray(rng.normal(size=(n, tree.nv)), jnp.float32)
    rounds = 10
    tree_kernels = mjx_tree.kernels(parent, interpret=not gpu)
    newton = mjx_newton.kernels(parent, args.rows, interpret=not gpu)

    def hessian(m, j, w):
        h = m + (j.T * w) @ j
        return (h + h.T) * 0.5

    forms = {
        "mjx": lambda m, j, w, g: jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(hessian(m, j, w)), g),
        "tree_kernels": lambda m, j, w, g: tree_kernels.solve(tree_kernels.factor(hessian(m, j, w)), g),
        "newton_kernel": newton,
    }

    def program(fn):
        def rounds_of(m, j, w, g):  # each direction's gradient is the last one's moved: none is hoisted
            def body(carry, _):
                g, total = carry
                x = fn(m, j, w, g)
                return (g + 1e-3 * x, total + x), None
            return jax.lax.scan(body, (g, jnp.zeros_like(g)), None, rounds)[0][1]  # the directions' sum
        return jax.jit(jax.vmap(rounds_of))

    out = {"device": jax.devices()[0].device_kind, "batch": n, "rows": args.rows}
    ref = None  # MJX's form's sum of the directions, to compare the forms by (one compile each)
    for name, fn in forms.items():
        timing, x = time_program(program(fn), (m, j, w, g), rounds)
        out[name] = {"lower_s": timing["lower_s"], "compile_s": timing["compile_s"],
                     "per_direction_us": timing["per_round_us"]}
        if ref is None:
            ref = x
        else:
            out[name]["max_rel_difference"] = float(jnp.max(jnp.abs(ref - x)) / jnp.max(jnp.abs(ref)))
        print(name, json.dumps(out[name]), file=sys.stderr, flush=True)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
