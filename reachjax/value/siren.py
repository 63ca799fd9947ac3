"""SIREN value networks (DeepReach's architecture and initialisation) in flax."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

#: Frequency of the sine activations, ``sin(OMEGA_0 * z)``.
OMEGA_0 = 30.0


# Cody-Waite split of pi/2 for float32 range reduction (exact products with |q| < 2**12).
_PIO2_HI = 1.5703125
_PIO2_MID = 4.837512969970703125e-4
_PIO2_LO = 7.54978995489188216e-8


def sincos(x):
    """``(sin x, cos x)`` in float32 from one range reduction and two short polynomials.

    Vectorises under XLA (``jnp.sin``/``jnp.cos`` lower to scalar libm calls on CPU).
    Max error about 1e-7 for ``|x| < 6000`` (checked in tests).
    """
    dtype = x.dtype
    c = lambda v: jnp.asarray(v, dtype)
    q = jnp.round(x * c(2 / jnp.pi))
    r = ((x - q * c(_PIO2_HI)) - q * c(_PIO2_MID)) - q * c(_PIO2_LO)
    r2 = r * r
    sin_r = r + r * r2 * (c(-1.6666654611e-1) + r2 * (c(8.3321608736e-3) + r2 * c(-1.9515295891e-4)))
    cos_r = c(1) - c(0.5) * r2 + r2 * r2 * (
        c(4.166664568298827e-2) + r2 * (c(-1.388731625493765e-3) + r2 * c(2.443315711809948e-5)))
    quadrant = q.astype(jnp.int32) & 3
    odd = (quadrant & 1) == 1
    sin_x = jnp.where(odd, cos_r, sin_r)
    cos_x = jnp.where(odd, sin_r, cos_r)
    sin_x = jnp.where(quadrant >= 2, -sin_x, sin_x)
    cos_x = jnp.where((quadrant == 1) | (quadrant == 2), -cos_x, cos_x)
    return sin_x, cos_x


def fast_sin(x):
    """``sin x`` via ``sincos`` (see there), with the matching derivative ``cos x``."""
    return _fast_sin(x)


@jax.custom_jvp
def _fast_sin(x):
    return sincos(x)[0]


@_fast_sin.defjvp
def _fast_sin_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return s, c * dx


def _uniform(limit_fn):
    def init(key, shape, dtype=jnp.float32):
        limit = limit_fn(shape[0])  # flax kernels are (fan_in, fan_out)
        return jax.random.uniform(key, shape, dtype, -limit, limit)
    return init


def _sine_kernel_init(first: bool):
    if first:
        return _uniform(lambda fan_in: 1.0 / fan_in)
    return _uniform(lambda fan_in: (6.0 / fan_in) ** 0.5 / OMEGA_0)


def _bias_init(fan_in: int):
    def init(key, shape, dtype=jnp.float32):
        limit = 1.0 / fan_in ** 0.5
        return jax.random.uniform(key, shape, dtype, -limit, limit)
    return init


class Siren(nn.Module):
    """``in -> hidden x (num_hidden_layers + 1) -> 1`` with ``sin(30 z)`` after each hidden layer.

    DeepReach's default is ``hidden_features=512, num_hidden_layers=3``: four sine
    layers and a linear output. Parameters are ``params["dense_{i}"]`` with
    ``kernel`` of shape ``(fan_in, fan_out)`` and ``bias`` ``(fan_out,)``.

    Input ``(..., in_features)``; output ``(..., 1)``.
    """

    hidden_features: int = 512
    num_hidden_layers: int = 3
    precision: Any = jax.lax.Precision.HIGHEST

    @nn.compact
    def __call__(self, inputs):
        z = inputs
        num_layers = self.num_hidden_layers + 2
        for i in range(num_layers):
            fan_in = z.shape[-1]
            last = i == num_layers - 1
            z = nn.Dense(
                1 if last else self.hidden_features,
                kernel_init=_sine_kernel_init(first=i == 0),
                bias_init=_bias_init(fan_in),
                precision=self.precision,
                name=f"dense_{i}",
            )(z)
            if not last:
                z = fast_sin(OMEGA_0 * z)
        return z


def _siren_pass(params, inputs, precision=jax.lax.Precision.HIGHEST):
    """One input's forward pass and input gradient, with what the parameter VJP needs.

    The forward pass keeps ``cos(30 z)`` of every sine layer (from the same range
    reduction as the sine); the input gradient is one matrix-vector product per layer:
    ``delta_i = d out / d h_i`` (``h_i`` the output of sine layer ``i``) and
    ``u_i = delta_i * 30 cos(30 z_i)``, ``delta_{i-1} = W_i u_i``, ``d out / d inputs = W_0 u_0``.
    Returns ``(out (), input_grad (in,), (hs, cs, deltas, us))``.
    """
    layers = params["params"]
    num_layers = len(layers)
    a, hs, cs = inputs, [inputs], []
    for i in range(num_layers - 1):
        layer = layers[f"dense_{i}"]
        z = jnp.dot(a, layer["kernel"], precision=precision) + layer["bias"]
        a, cos_z = sincos(OMEGA_0 * z)
        hs.append(a)
        cs.append(cos_z)
    last = layers[f"dense_{num_layers - 1}"]
    out = jnp.dot(a, last["kernel"][:, 0], precision=precision) + last["bias"][0]
    delta, deltas, us = last["kernel"][:, 0], [], []
    for i in range(num_layers - 2, -1, -1):
        u = delta * (OMEGA_0 * cs[i])
        deltas.append(delta)
        us.append(u)
        delta = jnp.dot(layers[f"dense_{i}"]["kernel"], u, precision=precision)
    return out, delta, (hs, cs, deltas[::-1], us[::-1])


def siren_value_and_input_grad(params, inputs, precision=jax.lax.Precision.HIGHEST):
    """SIREN output and its gradient with respect to the inputs, sharing one pass.

    Written for one input; ``vmap`` turns the products into matmuls (for a batch that
    is also differentiated with respect to the parameters, use ``siren_and_input_grad``).

    Args:
        params: SIREN parameter tree (``{"params": {"dense_i": ...}}``).
        inputs: ``(in_features,)``.
    Returns:
        ``(output (), input_grad (in_features,))``.
    """
    out, grad, _ = _siren_pass(params, inputs, precision)
    return out, grad


def _dot(a, b):
    return jnp.dot(a, b, precision=jax.lax.Precision.HIGHEST)


def _batched_pass(params, inputs, precision=jax.lax.Precision.HIGHEST):
    """``_siren_pass`` over a batch ``(n, in_features)``, written batch-major.

    Every product keeps the points on the leading axis (``a W`` forward, ``u W^T`` down
    the input-gradient chain), so XLA needs no feature-major ``(hidden, n)`` products
    and no transposes of the saved activations (``vmap`` of ``_siren_pass`` produced
    both for ``delta = W u``). Same values, in the same order of operations.
    """
    def product(a, w, transpose):
        return jnp.dot(a, w.T if transpose else w, precision=precision)

    layers = params["params"]
    num_layers = len(layers)
    a, hs, cs = inputs, [inputs], []
    for i in range(num_layers - 1):
        layer = layers[f"dense_{i}"]
        z = product(a, layer["kernel"], False) + layer["bias"]
        a, cos_z = sincos(OMEGA_0 * z)
        hs.append(a)
        cs.append(cos_z)
    last = layers[f"dense_{num_layers - 1}"]
    out = jnp.dot(a, last["kernel"][:, 0], precision=precision) + last["bias"][0]
    delta, deltas, us = jnp.broadcast_to(last["kernel"][:, 0], a.shape), [], []
    for i in range(num_layers - 2, -1, -1):
        u = delta * (OMEGA_0 * cs[i])
        deltas.append(delta)
        us.append(u)
        delta = product(u, layers[f"dense_{i}"]["kernel"], True)
    return out, delta, (hs, cs, deltas[::-1], us[::-1])


@jax.custom_vjp
def siren_and_input_grad(params, inputs):
    """Raw SIREN output ``o`` (n,) and ``d o / d inputs`` (n, in_features) for a batch of inputs.

    ``siren_value_and_input_grad`` over a batch, differentiable once in reverse mode with
    respect to ``params`` and ``inputs`` by a hand-written backward pass that reuses the
    forward pass's sines, cosines and input-gradient chain (what the HJB residual loss
    needs: a parameter gradient of an expression in ``o`` and ``d o / d inputs``).
    """
    out, grad_in, _ = _batched_pass(params, inputs)
    return out, grad_in


def _siren_fwd(params, inputs):
    out, grad_in, saved = _batched_pass(params, inputs)
    return (out, grad_in), (params, saved)


def _siren_bwd(res, cotangents):
    params, (hs, cs, deltas, us) = res
    out_bar, grad_in_bar = cotangents
    layers = [(params["params"][f"dense_{i}"]["kernel"], params["params"][f"dense_{i}"]["bias"])
              for i in range(len(params["params"]))]
    n_sine = len(layers) - 1
    w_bar = [None] * len(layers)
    b_bar = [None] * len(layers)
    # adjoint of the input-gradient chain, bottom up: grad_in = u_0 W_0^T, delta_i = u_{i+1} W_{i+1}^T
    u_bar = _dot(grad_in_bar, layers[0][0])
    w_bar[0] = _dot(grad_in_bar.T, us[0])
    z_bar_cos = []
    for i in range(n_sine):
        s, c = hs[i + 1], cs[i]
        delta_bar = u_bar * (OMEGA_0 * c)
        z_bar_cos.append(u_bar * deltas[i] * (-OMEGA_0 ** 2 * s))
        if i + 1 < n_sine:
            u_bar = _dot(delta_bar, layers[i + 1][0])
            w_bar[i + 1] = _dot(delta_bar.T, us[i + 1])
        else:
            top_bar = jnp.sum(delta_bar, axis=0)  # delta_top = W_out[:, 0] for every point
    # adjoint of the forward chain, top down
    w_out = layers[-1][0]
    w_bar[-1] = (_dot(hs[-1].T, out_bar) + top_bar)[:, None]
    b_bar[-1] = jnp.sum(out_bar)[None]
    h_bar = out_bar[:, None] * w_out[:, 0][None, :]
    for i in range(n_sine - 1, -1, -1):
        z_bar = OMEGA_0 * cs[i] * h_bar + z_bar_cos[i]
        w_bar[i] = w_bar[i] + _dot(hs[i].T, z_bar)
        b_bar[i] = jnp.sum(z_bar, axis=0)
        h_bar = _dot(z_bar, layers[i][0].T)  # at i == 0: the cotangent of the inputs
    grads = {"params": {f"dense_{i}": {"kernel": w_bar[i], "bias": b_bar[i]} for i in range(len(layers))}}
    return grads, h_bar


siren_and_input_grad.defvjp(_siren_fwd, _siren_bwd)


def siren_shape(params) -> tuple[int, int, int]:
    """``(in_features, hidden_features, num_hidden_layers)`` of a SIREN parameter tree."""
    layers = params["params"]
    kernels = [layers[f"dense_{i}"]["kernel"] for i in range(len(layers))]
    return kernels[0].shape[0], kernels[0].shape[1], len(kernels) - 2


def init_siren(key, in_features: int, hidden_features: int = 512, num_hidden_layers: int = 3):
    """Fresh DeepReach-initialised parameters for a SIREN with ``in_features`` inputs."""
    model = Siren(hidden_features, num_hidden_layers)
    return model.init(key, jnp.zeros((in_features,), jnp.float32))
