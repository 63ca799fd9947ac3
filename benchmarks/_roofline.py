"""Roofline helpers the speed benchmarks share: the SIREN's FLOPs and the machine's GEMM rate.

FLOPs of one closed-loop state-step (``siren_state_step_flops``), for layer widths
``w_0 = in, w_1, ..., w_L = 1`` (DeepReach's 3x512: ``in, 512, 512, 512, 512, 1``):

- forward: ``2 w_i w_{i+1}`` per product ``z W`` plus ``w_{i+1}`` for the bias; after each
  hidden layer ``sin(30 z)``: 2 per unit (the scale and the sine, counted as one operation);
- input-gradient pass (``dV/dx``, the policy's only need): per layer ``2 w_{i+1} w_i`` for
  ``g W^T`` and, at each hidden layer, 3 per unit (``cos``, times 30, times the incoming gradient).

The matrix products are ``4 sum_i w_i w_{i+1}`` (3.17 MFLOP for the 3x512 network with
``in = 10``); the elementwise terms add about 0.4 %. A training step also runs the parameter
backward pass of both passes (two more products per product), counted as three times the
state-step FLOPs (``siren_train_point_flops``).

The reference rate (``gemm_chain``) is a jitted chain of float32 ``(B, H) x (H, H)`` products
at the rollout's batch and width (``HIGHEST`` precision, as the rollouts run), timed in the same
run as the candidates, interleaved with them.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np


def siren_widths(model) -> tuple[int, ...]:
    """Layer widths ``(in, hidden, ..., hidden, 1)`` of a ``ValueModel``'s SIREN."""
    return (model.in_features,) + (model.hidden_features,) * (model.num_hidden_layers + 1) + (1,)


def siren_state_step_flops(widths: Sequence[int]) -> dict:
    """FLOPs of one forward plus input-gradient pass for one state (see the module docstring):
    ``{"matmul", "elementwise", "total"}``."""
    widths = [int(w) for w in widths]
    if len(widths) < 2 or min(widths) < 1:
        raise ValueError(f"widths must be at least two positive layer widths (in, ..., out); got {widths!r}")
    pairs = list(itertools.pairwise(widths))
    matmul = sum(4 * a * b for a, b in pairs)
    hidden_units = sum(widths[1:-1])
    elementwise = sum(b for _, b in pairs) + 2 * hidden_units + 3 * hidden_units
    return {"matmul": float(matmul), "elementwise": float(elementwise), "total": float(matmul + elementwise)}


def siren_train_point_flops(widths: Sequence[int]) -> float:
    """FLOPs of one collocation point of a training step: three times the state-step count
    (forward + input gradient, and the parameter backward pass of both)."""
    return 3 * siren_state_step_flops(widths)["total"]


def gemm_chain(batch: int, hidden: int, length: int):
    """``(thunk, flops)``: a jitted chain of ``length`` products ``x W`` then ``length`` of ``x W^T``
    (``(batch, hidden) x (hidden, hidden)`` float32, ``W`` orthogonal so norms stay put)."""
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(hidden, hidden)))
    w = jnp.asarray(q, jnp.float32)
    x = jax.random.normal(jax.random.PRNGKey(0), (batch, hidden), jnp.float32)

    @jax.jit
    def run(x, w):
        hi = jax.lax.Precision.HIGHEST
        x = jax.lax.scan(lambda c, _: (jnp.dot(c, w, precision=hi), None), x, None, length=length)[0]
        return jax.lax.scan(lambda c, _: (jnp.dot(c, w.T, precision=hi), None), x, None, length=length)[0]

    return (lambda: run(x, w)), float(2 * batch * hidden * hidden * 2 * length)


def roofline_entry(flops: float, seconds: float, gemm_gflop_per_s: float) -> dict:
    """``{"gflop_per_s", "gemm_gflop_per_s", "fraction_of_gemm"}`` of ``flops`` done in ``seconds``."""
    rate = flops / seconds / 1e9 if seconds > 0 else float("nan")
    return {"gflop_per_s": rate, "gemm_gflop_per_s": gemm_gflop_per_s,
            "fraction_of_gemm": rate / gemm_gflop_per_s if gemm_gflop_per_s > 0 else float("nan")}
