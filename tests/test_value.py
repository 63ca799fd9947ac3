"""The value-function object: code fingerprints and compiled-code reuse across equal values."""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.simulate.rollouts import RolloutSettings, rollout
from reachjax.systems import make_system
from reachjax.value.base import NeuralValue, ValueFunction, ValueModel, as_value

rollout_mod = importlib.import_module("reachjax.simulate.rollouts")
SYSTEM = make_system("dubins3d", "reach", t_max=0.05)


def _fingerprint(fn):
    return ValueFunction(SYSTEM, fn, takes_params=False).fingerprint()


def test_fingerprint_follows_the_code_and_its_closure():
    base = _fingerprint(lambda t, x: jnp.sum(x ** 2) - t)
    assert _fingerprint(lambda t, x: jnp.sum(x ** 2) - t) == base  # an identical fresh lambda
    assert _fingerprint(lambda t, x: jnp.sum(x ** 2) + t) != base  # a different body

    def make(scale):
        return lambda t, x: scale * jnp.sum(x ** 2) - t

    assert _fingerprint(make(2.0)) == _fingerprint(make(2.0))
    assert _fingerprint(make(2.0)) != _fingerprint(make(3.0))  # a different closure constant


def test_fingerprint_follows_params():
    def fn(p, t, x):
        return p * jnp.sum(x ** 2) - t

    a = ValueFunction(SYSTEM, fn, params=jnp.float32(1.0))
    assert a.fingerprint() == ValueFunction(SYSTEM, fn, params=jnp.float32(1.0)).fingerprint()
    assert a.fingerprint() != ValueFunction(SYSTEM, fn, params=jnp.float32(2.0)).fingerprint()


def test_equal_new_neural_value_does_not_recompile():
    model = ValueModel(SYSTEM, hidden_features=8, num_hidden_layers=1)
    params = model.init(jax.random.PRNGKey(0))
    states = np.zeros((3, 3), np.float32) + 0.5
    settings = RolloutSettings(dt=0.01, chunk_size=4)
    first = rollout(model.bind(params), states, settings)
    size = rollout_mod._rollout_chunk._cache_size()
    fresh = NeuralValue(ValueModel(make_system("dubins3d", "reach", t_max=0.05), 8, 1),
                        jax.tree.map(jnp.array, params))  # equal, newly built, same parameter values
    second = rollout(fresh, states, settings)
    assert rollout_mod._rollout_chunk._cache_size() == size
    np.testing.assert_array_equal(first.costs, second.costs)


def test_a_model_params_pair_is_refused():
    model = ValueModel(SYSTEM, hidden_features=8, num_hidden_layers=1)
    with pytest.raises(ValueError, match="bind"):
        as_value((model, model.init(jax.random.PRNGKey(0))))
