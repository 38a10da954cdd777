"""The Newton solver's constraint Hessian ``Jᵀ D J`` of the stance world, batched: MJX's
batched matrix product (``(J.T * D) @ J``, cuBLAS on a GPU) against the same sum as XLA
multiply-reduce fusions over the rows, dense or only at the entries of the dof tree's pattern
(physics.md §6).

    PYTHONPATH=src python benchmarks/mjx_hessian.py [--batch 16384]

The Jacobians are random with the pattern of the stance world's contact rows (each row on the
trunk's dofs and one leg's), the rows' weights random with a quarter of them inactive; ten
rounds per call inside one jitted scan, the fastest of five calls after a first (compile)
call. Prints one JSON line: microseconds per Hessian of the whole batch for each form, and each
form's largest difference from the product's.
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


def jacobians(tree: mjx_tree.Tree, n: int, rows: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """``n`` worlds' ``(rows, nv)`` Jacobians, each row on the trunk and one chain, and weights."""
    chains = [c for group in tree.groups for c in group]
    j = np.zeros((n, rows, tree.nv), np.float32)
    for r in range(rows):
        dofs = list(range(tree.trunk)) + list(chains[r * len(chains) // rows])
        j[:, r, dofs] = rng.normal(size=(n, len(dofs)))
    d = rng.uniform(0.0, 2.0, (n, rows)) * (rng.uniform(size=(n, rows)) > 0.25)
    return j, d.astype(np.float32)


def pattern(tree: mjx_tree.Tree) -> tuple[np.ndarray, np.ndarray]:
    """The (k, i) entries, i <= k, of the tree's pattern."""
    anc = mjx_tree.ancestors(tree.parent)
    pairs = [(k, k) for k in range(tree.nv)] + [(k, i) for k in range(tree.nv) for i in anc[k]]
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=None, help="worlds (default 16384 on a GPU, 1024 on the CPU)")
    parser.add_argument("--rows", type=int, default=48, help="constraint rows per world (the stance world's 48)")
    args = parser.parse_args(argv)
    n = args.batch or (16384 if jax.default_backend() == "gpu" else 1024)
    tree = mjx_tree.tree_of(trials.world_model(trials.TrialConfig(backend="mjx")).dof_parentid)
    rng = np.random.default_rng(0)
    j, d = (jnp.asarray(x) for x in jacobians(tree, n, args.rows, rng))
    ks, is_ = pattern(tree)
    rounds = 10

    def gemm(j, d):
        return (j.T * d) @ j

    def reduce(j, d):
        return jnp.sum(j[:, :, None] * (d[:, None] * j)[:, None, :], axis=0)

    def tree_entries(j, d):
        entries = jnp.sum(j[:, ks] * d[:, None] * j[:, is_], axis=0)
        h = jnp.zeros((tree.nv, tree.nv), j.dtype).at[ks, is_].set(entries)
        return h.at[is_, ks].set(entries)

    def program(fn):
        def rounds_of(j, d):  # each round's weights depend on the last round's sum: none is hoisted
            def body(acc, _):
                return acc + fn(j, d + acc[0, 0] * 0.0), None
            return jax.lax.scan(body, jnp.zeros((tree.nv, tree.nv), j.dtype), None, rounds)[0]
        return jax.jit(jax.vmap(rounds_of))

    out = {"device": jax.devices()[0].device_kind, "batch": n, "rows": args.rows,
           "pattern_entries": int(len(ks))}
    results = {}
    for name, fn in (("gemm", gemm), ("reduce", reduce), ("tree_entries", tree_entries)):
        timing, results[name] = time_program(program(fn), (j, d), rounds)
        out[name] = {"lower_s": timing["lower_s"], "compile_s": timing["compile_s"],
                     "per_hessian_us": timing["per_round_us"]}
        if name != "gemm":
            scale = float(jnp.max(jnp.abs(results["gemm"])))
            out[name]["max_rel_difference"] = float(jnp.max(jnp.abs(results["gemm"] - results[name]))) / scale
        print(name, json.dumps(out[name]), file=sys.stderr, flush=True)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
