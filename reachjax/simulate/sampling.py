"""Uniform samples of the test box and of a learned set ``S_delta``, with their values.

Every batch is drawn with ``fold_in(key, batch_index)`` in a fixed batch size, so one
compiled function serves every draw and results depend only on the key.
"""

from __future__ import annotations

import functools
import math
from typing import TYPE_CHECKING

import jax
import numpy as np

from reachjax.certificates.volumes import rejection_sample
from reachjax.types import Array
from reachjax.value.base import Value, as_value

if TYPE_CHECKING:
    from reachjax.simulate.engine import Engine

__all__ = ["SetSampler"]


@functools.partial(jax.jit, static_argnums=(2,))
def _draw_states(system, key, num: int):
    return system.sample_test_box(key, num)


@functools.partial(jax.jit, static_argnums=(3,))
def _draw_with_values(value: Value, key, t, num: int):
    states = value.system.sample_test_box(key, num)
    values = jax.vmap(value.value, in_axes=(None, 0))(t, states)
    return states, values


class SetSampler:
    """Uniform test-box draws with their learned values, in fixed-size batches.

    Args:
        value: the value function (an ``rj.Value``) that defines ``S_delta``.
        key: base key of this stream; batch ``i`` uses ``fold_in(key, i)``.
        t: time-to-go of the tube (the horizon).
        batch: states per draw (fixed, so one compiled function serves every draw).
        engine: where the values are computed (``reachjax.simulate.engine.Engine``; default: the
            default device); the states and values do not depend on it.
    """

    def __init__(self, value: Value, key: Array, t: float, batch: int = 8192, engine: Engine | None = None) -> None:
        self.value, self.key, self.t, self.batch = as_value(value), key, t, batch
        self.engine = engine

    def draw(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """``(states (batch, d), values (batch,))`` of batch ``index`` as numpy arrays."""
        key = jax.random.fold_in(self.key, index)
        if self.engine is not None and self.engine.sharded:
            states = np.asarray(_draw_states(self.value.system, key, self.batch))
            return states, self.engine.values(self.value, self.t, states)
        states, values = _draw_with_values(self.value, key, np.float32(self.t), self.batch)
        return np.asarray(states), np.asarray(values)

    def values(self, num: int) -> np.ndarray:
        """Learned values of ``num`` uniform samples (for volumes)."""
        out = [self.draw(i)[1] for i in range(math.ceil(num / self.batch))]
        return np.concatenate(out)[:num]

    def inside(self, delta: float, num: int, max_draws: int) -> tuple[np.ndarray, np.ndarray]:
        """``num`` i.i.d. uniform samples of ``S_delta`` by rejection: ``(states, values)``.

        Raises ValueError stating the estimated volume when ``max_draws`` uniform
        draws do not suffice; never returns fewer samples.
        """
        cache = {}

        def sample_uniform(i, size):
            states, values = self.draw(i)
            cache["values"] = values[:size]
            return states[:size]

        def value_fn(states):
            return cache["values"]

        got = rejection_sample(sample_uniform, value_fn, delta, self.value.system.mode,
                                        num, max_draws=max_draws, batch=self.batch)
        return got.states, got.values.astype(np.float32)
