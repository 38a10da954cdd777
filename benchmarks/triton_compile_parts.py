"""Where Triton spends the compile of foothold's Pallas kernels, measured off the GPU.

On a GPU, XLA compiles each Pallas kernel's Triton IR (TTIR) with its own copy of Triton when it
compiles the program; physics.md §6 has what it costs a program with ``mjx_newton=1``. This
script lowers the kernels for CUDA (``lowering_platforms``: no GPU needed), takes each Triton
custom call's IR out of the lowered module as TTIR text, and, where the ``triton`` package is
installed (``pip install triton``: not a foothold dependency), compiles it for an NVIDIA target
(sm_90 by default, the H100/H200) with MLIR's pass timing, one kernel per subprocess. It writes
per kernel the TTIR's size (lines, loads, stores), the compile seconds and the passes that took
longest, and for one MJX step with the three kernel swaps the Triton calls per kernel and the
distinct programs among them (what XLA compiles). pip's Triton is not the device's XLA's, so
the seconds are a proxy for where the time goes, not the device's figure.

Usage: PYTHONPATH=src python benchmarks/triton_compile_parts.py [--kernel newton ...] [--arch 90]
       [--out benchmarks/acceptance/triton_compile_parts_<host>.json]
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

KERNELS = ("tree_factor", "tree_solve", "linesearch", "newton")
_PASS = re.compile(r"^\s*([0-9.]+) \(\s*[0-9.]+%\)\s+(\S.*?)\s*$")


def kernel_cases(batch: int = 64) -> dict:
    """Each kernel of the stance world as (function of one batch, example arguments)."""
    import jax
    import jax.numpy as jp

    from foothold import mjx_linesearch, mjx_newton, mjx_tree, trials

    model = trials.world_model(trials.TrialConfig(backend="mjx"))
    parent = tuple(int(p) for p in model.dof_parentid)
    nv, rows = int(model.nv), 48
    tree = mjx_tree.kernels(parent)
    z = jp.zeros
    return {
        "tree_factor": (jax.vmap(tree.factor), (z((batch, nv, nv)),)),
        "tree_solve": (jax.vmap(tree.solve), (z((batch, nv, nv)), z((batch, nv)))),
        "linesearch": (jax.vmap(mjx_linesearch.kernels(rows, 5)), (z((batch, rows)),) * 3 + (z((batch, 3)), z(batch))),
        "newton": (jax.vmap(mjx_newton.kernels(parent, rows)),
                   (z((batch, nv, nv)), z((batch, rows, nv)), z((batch, rows)), z((batch, nv)))),
    }


def triton_ir(fn, args) -> list[tuple[str, int]]:
    """The TTIR text and warp count of each Triton custom call in ``fn`` lowered for CUDA."""
    import jax
    from jax._src.lib import triton as jax_triton
    from jax._src.lib.mlir import ir

    from foothold import mjx_tree

    out = []
    for config in mjx_tree.triton_configs(jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",))):
        code = bytes(ir.StringAttr(config["ir"]).value_bytes)
        with ir.Context() as context:
            jax_triton.dialect.register_dialect(context)
            out.append((str(ir.Module.parse(code)), ir.IntegerAttr(config["num_warps"]).value))
    return out


def step_calls(batch: int = 64) -> dict:
    """The Triton custom calls of one vmapped MJX step of the stance world with the three kernel
    swaps (their Pallas form), lowered for CUDA: the calls per kernel and the distinct configs
    among them. XLA compiles one Triton program per distinct config (its kernel cache is keyed
    by the call's config string, the IR's locations included), so ``configs`` is what a GPU
    compiles; ``lower_s`` is the trace and lowering (physics.md §6)."""
    import hashlib

    import jax
    import jax.numpy as jp
    from mujoco import mjx

    from foothold import mjx_collision, mjx_linesearch, mjx_newton, mjx_tree, trials

    config = trials.TrialConfig(backend="mjx")
    model, physics = trials.world_model(config), config.sim
    mx = mjx.put_model(model)
    qpos = jp.tile(jp.asarray(model.qpos0, jp.float32), (batch, 1))
    tic = time.perf_counter()
    with (mjx_collision.use(physics.mjx_contacts, physics.mjx_collider), mjx_tree.use(model, "pallas"),
          mjx_linesearch.use(model, "pallas"), mjx_newton.use(model, "pallas")):
        d = jax.vmap(lambda q: mjx.make_data(mx).replace(qpos=q))(qpos)
        lowered = jax.jit(jax.vmap(mjx.step, in_axes=(None, 0))).trace(mx, d).lower(lowering_platforms=("cuda",))
    lower_s = time.perf_counter() - tic
    found: dict[str, list[str]] = {}
    for name, config in mjx_tree.triton_calls(lowered):
        found.setdefault(name, []).append(hashlib.sha256(config.encode()).hexdigest()[:16])
    text = lowered.as_text()
    return {"batch": batch, "lower_s": round(lower_s, 3),
            "kernels": {name: {"custom_calls": len(digests), "configs": len(set(digests)),
                               "call_sites": max(len(digests), text.count(f"call @{name}("))}
                        for name, digests in sorted(found.items())},
            "programs_xla_compiles": sum(len(set(d)) for d in found.values())}


def compile_one(path: str, warps: int, arch: int) -> None:
    """(In a subprocess with MLIR_ENABLE_TIMING=1.) Compiles one TTIR file as XLA does, Triton's
    TTIR passes (canonicalisation, CSE, ...) first, then the rest; prints its seconds and the size
    of the TTIR the GPU passes get. ``triton.compile`` of an IR file alone would skip the passes of
    the file's own stage, leaving the coalescing pass an IR three times larger."""
    import triton
    from triton._C.libtriton import ir
    from triton.backends.compiler import GPUTarget
    from triton.compiler.compiler import IRSource, make_backend

    target = GPUTarget("cuda", arch, 32)
    backend = make_backend(target)
    options = {"num_warps": warps, "num_stages": 1}
    parsed = backend.parse_options(options)
    tic = time.perf_counter()
    context = ir.context()
    module = IRSource(path, context, backend).make_ir(target, parsed, backend.get_codegen_implementation(parsed),
                                                       backend.get_module_map(), context)
    backend.make_ttir(module, {}, parsed, arch)
    text = str(module)
    passed = Path(path).with_suffix(".passed.ttir")
    passed.write_text(text)
    print(f"ttir_passed_ops {len(re.findall(r'= [a-z_]+[.][a-z_]+', text))}")
    print(f"ttir_passed_memory_ops {text.count('tt.load') + text.count('tt.store')}")
    triton.compile(str(passed), target=target, options=options)
    print(f"compile_s {time.perf_counter() - tic:.3f}")


def passes(log: str, top: int = 5) -> list[dict]:
    """The ``top`` longest MLIR passes of a pass-timing report (every pipeline in ``log``)."""
    found = [(float(m.group(1)), m.group(2)) for m in map(_PASS.match, log.splitlines())
             if m and m.group(2) not in ("Total", "Rest")]
    return [{"pass": name, "s": round(s, 3)} for s, name in sorted(found, reverse=True)[:top]]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kernel", action="append", choices=KERNELS, help="kernels to treat (default: all)")
    parser.add_argument("--arch", type=int, default=90, help="CUDA compute capability of the target (90: H100/H200)")
    parser.add_argument("--out", default=None)
    parser.add_argument("--compile-one", nargs=2, metavar=("TTIR", "WARPS"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.compile_one:
        compile_one(args.compile_one[0], int(args.compile_one[1]), args.arch)
        return
    from _common import write_acceptance

    from foothold.devices import device_kind
    from foothold.runs import run_metadata

    try:
        import triton  # noqa: F401
        have_triton = True
    except ImportError:
        have_triton = False
        print("triton is not installed: TTIR sizes only (pip install triton to time the compile)", file=sys.stderr)
    calls = step_calls()
    print("step", calls, file=sys.stderr, flush=True)
    cases = kernel_cases()
    rows = {}
    with tempfile.TemporaryDirectory() as folder:
        for name in args.kernel or KERNELS:
            (text, warps), = triton_ir(*cases[name])
            row = {"ttir_lines": text.count("\n"), "loads": text.count("tt.load"), "stores": text.count("tt.store"),
                   "num_warps": warps}
            if have_triton:
                path = Path(folder) / f"{name}.ttir"
                path.write_text(text)
                env = dict(os.environ, MLIR_ENABLE_TIMING="1", TRITON_CACHE_DIR=str(Path(folder) / "cache"),
                           TRITON_DEFAULT_FP_FUSION="1")
                run = subprocess.run([sys.executable, __file__, "--arch", str(args.arch), "--compile-one", str(path),
                                      str(warps)], capture_output=True, text=True, env=env, timeout=1800)
                if run.returncode != 0:
                    raise SystemExit(f"{name}: triton's compile failed: {run.stderr[-2000:]}")
                row["compile_s"] = float(re.search(r"compile_s ([0-9.]+)", run.stdout).group(1))
                for key in ("ttir_passed_ops", "ttir_passed_memory_ops"):
                    row[key] = int(re.search(key + r" ([0-9]+)", run.stdout).group(1))
                row["top_passes"] = passes(run.stdout + run.stderr)
            rows[name] = row
            print(name, row, file=sys.stderr, flush=True)
    write_acceptance({"benchmark": "triton_compile_parts", "arch": args.arch,
                      "triton": triton.__version__ if have_triton else None, "kernels": rows, "step_calls": calls,
                      "host": device_kind(None), "metadata": run_metadata()},
                     f"triton_compile_parts_{device_kind(None)}", args.out)


if __name__ == "__main__":
    main()
