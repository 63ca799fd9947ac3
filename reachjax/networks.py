"""SIREN value networks (DeepReach's architecture and initialisation) in flax."""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

#: Frequency of the sine activations, ``sin(OMEGA_0 * z)``.
OMEGA_0 = 30.0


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
                z = jnp.sin(OMEGA_0 * z)
        return z


def siren_shape(params) -> tuple[int, int, int]:
    """``(in_features, hidden_features, num_hidden_layers)`` of a SIREN parameter tree."""
    layers = params["params"]
    kernels = [layers[f"dense_{i}"]["kernel"] for i in range(len(layers))]
    return kernels[0].shape[0], kernels[0].shape[1], len(kernels) - 2


def init_siren(key, in_features: int, hidden_features: int = 512, num_hidden_layers: int = 3):
    """Fresh DeepReach-initialised parameters for a SIREN with ``in_features`` inputs."""
    model = Siren(hidden_features, num_hidden_layers)
    return model.init(key, jnp.zeros((in_features,), jnp.float32))
