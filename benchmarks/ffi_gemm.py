"""A ``jax.ffi`` call into a tuned float32 GEMM (OpenBLAS, MKL) in place of XLA's dot.

The question: is XLA's own dot what holds the rollout below the machine's best float32
matrix-product rate, so that handing the products to the BLAS that numpy/scipy or torch
ship would make the rollout faster? ``benchmarks/_ffi_sgemm.cc`` (a typed-FFI handler
calling a Fortran ``sgemm_`` through a function pointer) is compiled with the machine's C++
compiler against ``jax.ffi.include_dir()`` into a temporary folder and registered for the
CPU; the GEMMs it is pointed at:

- ``openblas``: scipy's OpenBLAS, the ``sgemm`` of ``scipy.linalg.cython_blas``;
- ``mkl``: torch's MKL (``sgemm_`` of ``libtorch_cpu``; only with the ``bench-torch`` extra),
  2 OpenMP threads with the passive wait policy.

Timed in one process, candidates interleaved round by round (``--rounds``):

1. *chain*: ``h <- sin(h W)`` (and ``sin(h W^T)``), 40 products in one jitted
   ``fori_loop``, at ``(B, 512) x (512, 512)``: GFLOP/s of the products (fastest round);
2. *rollout*: the batch-major rollout step (``benchmarks.rollout_subbatch.batched``:
   ``networks._batched_pass`` and the Euler update over the whole chunk) with each GEMM,
   against the same step with XLA's dot and against the default ``rollout._rollout_chunk``
   (multivehicle 3x512, dt 0.0025, ``--steps`` steps, the first ``B`` reference states):
   ``xla / variant`` per round (> 1: the variant is faster), median and min-max, and the
   largest cost difference from the default with how many costs differ.

Each library runs beside XLA in a process of its own (two BLAS thread pools in one process
slow each other), the results merged into one JSON. Without a C++ compiler it prints a
notice and writes nothing; without torch the ``mkl`` entry says it was skipped.

Usage: ``python -m benchmarks.ffi_gemm [--gemms openblas,mkl] [--batch-sizes 256,2048]
[--steps 100] [--rounds 7] [--quick]``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # read when libgomp loads (with torch, below)

import argparse  # noqa: E402
import ctypes  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks._machine import write_report  # noqa: E402
from benchmarks._timing import interleave, spread  # noqa: E402
from benchmarks.peer_torch import REFERENCE, torch_available  # noqa: E402
from benchmarks.rollout_subbatch import batched  # noqa: E402
from benchmarks.rollout_throughput import CHECKPOINT  # noqa: E402
from reachjax.loading import load_value_model  # noqa: E402
from reachjax.rollout import _rollout_chunk, time_to_go_schedule, wrap_states  # noqa: E402

SOURCE = Path(__file__).with_name("_ffi_sgemm.cc")
CHAIN = 40


def build_handler(workdir: Path) -> ctypes.CDLL | None:
    """Compile ``_ffi_sgemm.cc`` into ``workdir`` and load it; None without a C++ compiler."""
    compiler = shutil.which("c++") or shutil.which("g++")
    if compiler is None:
        return None
    lib = workdir / "libreachjax_ffi_sgemm.so"
    subprocess.run([compiler, "-O2", "-shared", "-fPIC", "-std=c++17", "-w", f"-I{jax.ffi.include_dir()}",
                    str(SOURCE), "-o", str(lib)], check=True)
    handle = ctypes.CDLL(str(lib))
    handle.reachjax_set_sgemm.argtypes = [ctypes.c_void_p]
    return handle


def _capsule_pointer(capsule) -> int:
    api = ctypes.pythonapi
    api.PyCapsule_GetName.restype, api.PyCapsule_GetName.argtypes = ctypes.c_char_p, [ctypes.py_object]
    api.PyCapsule_GetPointer.restype = ctypes.c_void_p
    api.PyCapsule_GetPointer.argtypes = [ctypes.py_object, ctypes.c_char_p]
    return api.PyCapsule_GetPointer(capsule, api.PyCapsule_GetName(capsule))


def gemm_pointers(wanted=("openblas", "mkl")) -> dict[str, int]:
    """Addresses of the Fortran ``sgemm`` of each library wanted and present: scipy's OpenBLAS,
    torch's MKL."""
    import scipy.linalg.cython_blas as cython_blas

    found = {}
    if "openblas" in wanted:
        found["openblas"] = _capsule_pointer(cython_blas.__pyx_capi__["sgemm"])
    if "mkl" in wanted and torch_available():
        import torch

        torch.set_num_threads(2)
        libtorch = ctypes.CDLL(str(Path(torch.__file__).parent / "lib" / "libtorch_cpu.so"))
        found["mkl"] = ctypes.cast(libtorch.sgemm_, ctypes.c_void_p).value
    return found


def ffi_matmul(handle: ctypes.CDLL, name: str, pointer: int):
    """``matmul(a, w, transpose)`` (``a w`` or ``a w^T``) through the handler of ``handle``
    pointed at the ``sgemm`` at ``pointer``, registered as the FFI target ``reachjax_sgemm_<name>``
    (one library per process: the pointer is the handler's one global)."""
    target = f"reachjax_sgemm_{name}"
    handle.reachjax_set_sgemm(pointer)
    jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(handle.ReachjaxFfiSgemm), platform="cpu")

    def matmul(a, w, transpose):
        n = w.shape[0] if transpose else w.shape[1]
        call = jax.ffi.ffi_call(target, jax.ShapeDtypeStruct((a.shape[0], n), jnp.float32))
        return call(a, w, trans_b=np.int32(transpose))

    matmul.__name__ = f"ffi_{name}"
    return matmul


def _xla(a, w, transpose):
    return jnp.dot(a, w.T if transpose else w, precision=jax.lax.Precision.HIGHEST)


def _chain(matmul, transpose: bool):
    @jax.jit
    def run(h, w):
        return jax.lax.fori_loop(0, CHAIN, lambda _, a: jnp.sin(matmul(a, w, transpose)), h)
    return run


def chain_rates(matmuls: dict, batch: int, rounds: int) -> dict:
    """GFLOP/s (fastest round) of a chain of ``sin(h W)`` / ``sin(h W^T)`` products per GEMM,
    with the largest difference of one product from XLA's."""
    rng = np.random.default_rng(0)
    h = jnp.asarray(rng.standard_normal((batch, 512), np.float32))
    w = jnp.asarray(rng.standard_normal((512, 512), np.float32) / 22)
    fns, diffs = {}, {}
    for name, mm in matmuls.items():
        for transpose in (False, True):
            key = f"{name}{' W^T' if transpose else ' W'}"
            fns[key] = functools.partial(_chain(mm, transpose), h, w)
            diffs[key] = float(jnp.max(jnp.abs(jax.jit(mm, static_argnums=2)(h, w, transpose)
                                               - _xla(h, w, transpose))))
            fns[key]()
    wall = interleave(fns, rounds)[0]
    flop = 2.0 * batch * 512 * 512 * CHAIN
    return {key: {"gflop_per_s": flop / min(wall[key]) / 1e9, "seconds": spread(wall[key]),
                  "max_abs_diff_from_xla": diffs[key]} for key in fns}


def rollout_variants(matmuls: dict, batch: int, steps: int, rounds: int) -> dict:
    """The batch-major rollout step with each GEMM against XLA's dot and the default chunk."""
    model, params = load_value_model(CHECKPOINT)
    dt, horizon = np.float32(0.0025), np.float32(steps * 0.0025)
    times = jnp.asarray(time_to_go_schedule(float(horizon), float(dt), steps))
    states = wrap_states(model.system, jnp.asarray(np.load(REFERENCE)["states"][:batch], jnp.float32))
    fns = {"default": functools.partial(_rollout_chunk, model, params, states, times, dt, horizon)}
    for name, mm in matmuls.items():
        fns[name] = functools.partial(batched, model, params, states, times, dt, horizon, batch,
                                      None if name == "xla" else mm)
    costs = {name: np.asarray(jax.block_until_ready(fn())[1], np.float64) for name, fn in fns.items()}
    wall = interleave(fns, rounds)[0]
    out = {}
    for name in fns:
        diff = np.abs(costs[name] - costs["default"])
        out[name] = {"seconds": spread(wall[name]),
                     "xla_over_variant": spread([a / b for a, b in zip(wall["xla"], wall[name])]),
                     "max_abs_cost_diff_from_default": float(np.max(diff)),
                     "costs_differing_from_default": int(np.sum(diff > 0))}
    return out


def measure(gemm: str, batch_sizes: list[int], steps: int, rounds: int) -> dict | None:
    """Chain and rollout figures with XLA's dot and the one library ``gemm``; None without a compiler."""
    with tempfile.TemporaryDirectory() as tmp:
        handle = build_handler(Path(tmp))
        if handle is None:
            return None
        pointers = gemm_pointers([gemm])
        if gemm not in pointers:
            return {"skipped": f"{gemm} is not available (mkl needs the bench-torch extra)"}
        matmuls = {"xla": _xla, gemm: ffi_matmul(handle, gemm, pointers[gemm])}
        results = []
        for batch in batch_sizes:
            chain = chain_rates(matmuls, batch, rounds)
            for key, row in chain.items():
                print(f"B={batch} chain {key:14s} {row['gflop_per_s']:6.1f} GFLOP/s "
                      f"(max |diff| from XLA {row['max_abs_diff_from_xla']:.1e})", flush=True)
            rollout = rollout_variants(matmuls, batch, steps, rounds)
            for name, row in rollout.items():
                r = row["xla_over_variant"]
                print(f"B={batch} rollout {name:8s} {row['seconds']['median']:.3f} s  xla/variant "
                      f"{r['median']:.3f} ({r['min']:.3f}-{r['max']:.3f})  cost diff from default "
                      f"{row['max_abs_cost_diff_from_default']:.1e} ({row['costs_differing_from_default']} differ)",
                      flush=True)
            results.append({"batch": batch, "chain": chain, "rollout": rollout})
    return {"results": results}


def main(argv=None) -> dict | None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch-sizes", default="256,2048")
    parser.add_argument("--steps", type=int, default=100, help="Euler steps of dt 0.0025 per rollout")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--gemms", default="openblas,mkl",
                        help="libraries, each measured beside XLA in its own process (no two BLAS thread pools)")
    parser.add_argument("--quick", action="store_true", help="batch 256, 20 steps, 2 rounds")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "ffi_gemm.json")
    args = parser.parse_args(argv)
    if args.quick:
        args.batch_sizes, args.steps, args.rounds = "256", 20, 2
    if shutil.which("c++") is None and shutil.which("g++") is None:
        print("ffi_gemm: skipped, no C++ compiler (c++ or g++) on PATH; nothing measured, no JSON written")
        return None
    gemms, load = args.gemms.split(","), os.getloadavg()
    batch_sizes = [int(b) for b in args.batch_sizes.split(",")]
    if len(gemms) == 1:
        libraries = {gemms[0]: measure(gemms[0], batch_sizes, args.steps, args.rounds)}
    else:
        libraries = {}
        for gemm in gemms:  # one process per library, results through a temporary JSON
            with tempfile.TemporaryDirectory() as tmp:
                part = Path(tmp) / "part.json"
                cmd = [sys.executable, "-m", "benchmarks.ffi_gemm", "--gemms", gemm, "--out", str(part),
                       "--batch-sizes", args.batch_sizes, "--steps", str(args.steps), "--rounds", str(args.rounds)]
                subprocess.run(cmd, check=True)
                libraries[gemm] = json.loads(part.read_text())["libraries"][gemm]
    return write_report(args.out, {"benchmark": "ffi_gemm", "steps": args.steps, "rounds": args.rounds,
                                   "chain_length": CHAIN, "libraries": libraries}, load_before=load)


if __name__ == "__main__":
    main()
