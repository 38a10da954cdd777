"""One factorisation and solve of the stance world's inertia-like matrices, batched: MJX's dense
Cholesky (``jax.scipy.linalg.cho_factor`` / ``cho_solve``, cuSOLVER on a GPU) against
``foothold.mjx_tree``'s tree-sparse LDLᵀ, as XLA ops (``tree``) and as its Pallas kernels
(``kernel_<warps>w``; in Pallas' interpreter off the GPU) (physics.md §6).

    PYTHONPATH=src python benchmarks/mjx_tree_factor.py [--batch 16384] [--warps 1 2 4]

Random symmetric positive definite matrices with the hexapod's dof-tree pattern, each scaled
per world; ten factor-and-solve rounds per call inside one jitted scan, the fastest of five
calls after a first (compile) call. Prints one JSON line: microseconds per factor and solve of
the whole batch for each form, and each form's largest difference from the Cholesky solution.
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
from foothold import mjx_tree, trials  # noqa: E402


def tree_matrices(parent, n: int, rng) -> np.ndarray:
    """``n`` symmetric positive definite matrices with the tree's pattern."""
    anc = mjx_tree.ancestors(parent)
    nv = len(parent)
    a = np.eye(nv) * 0.1
    for _ in range(60):
        k = rng.integers(nv)
        v = np.zeros(nv)
        v[[k] + anc[k]] = rng.normal(size=len(anc[k]) + 1)
        a += np.outer(v, v)
    return np.tile(a, (n, 1, 1)) * rng.uniform(0.5, 2.0, (n, 1, 1))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=None, help="matrices (default 16384 on a GPU, 1024 on the CPU)")
    parser.add_argument("--warps", type=int, nargs="*", default=[mjx_tree.KERNEL_WARPS],
                        help="the Pallas kernels' warps per program, one variant each (default: the module's)")
    parser.add_argument("--forms", nargs="*", default=None,
                        help="only the forms whose names start so (cho, tree, kernel)")
    args = parser.parse_args(argv)
    n = args.batch or (16384 if jax.default_backend() == "gpu" else 1024)
    parent = trials.world_model(trials.TrialConfig(backend="mjx")).dof_parentid
    tree = mjx_tree.tree_of(parent)
    rng = np.random.default_rng(0)
    a = jnp.asarray(tree_matrices(parent, n, rng), jnp.float32)
    b = jnp.asarray(rng.normal(size=(n, len(parent))), jnp.float32)
    rounds = 10

    def program(factor_solve):
        def body(carry, _):
            a, b = carry
            return (a, b + 1e-3 * factor_solve(a, b)), None
        return jax.jit(jax.vmap(lambda a, b: jax.lax.scan(body, (a, b), None, rounds)[0][1]))

    kernels = mjx_tree.kernels(tree.parent, interpret=jax.default_backend() != "gpu")
    variants = {
        "cho": (lambda a, b: jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a), b), None),
        "tree": (lambda a, b: mjx_tree.solve(mjx_tree.factor(a, tree), b, tree), None),
    }
    for warps in args.warps:
        variants[f"kernel_{warps}w"] = (lambda a, b: kernels.solve(kernels.factor(a), b), warps)
    out = {"device": jax.devices()[0].device_kind, "batch": n}
    results = {}
    for name, (fn, warps) in variants.items():
        if args.forms and not any(name.startswith(f) for f in args.forms):
            continue
        if warps is not None:
            mjx_tree.KERNEL_WARPS = warps  # read while tracing
        timing, results[name] = time_program(program(fn), (a, b), rounds)
        out[name] = {"lower_s": timing["lower_s"], "compile_s": timing["compile_s"],
                     "per_factor_solve_us": timing["per_round_us"]}
        if "cho" in results and name != "cho":
            out[name]["max_abs_difference"] = float(jnp.max(jnp.abs(results["cho"] - results[name])))
        print(name, json.dumps(out[name]), file=sys.stderr, flush=True)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
