"""The value-function object: code fingerprints and compiled-code reuse across equal values."""

import dataclasses
import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.simulate.rollouts import RolloutSettings, rollout
from reachjax.systems import make_system
from reachjax.value.base import HeldControl, NeuralValue, Value, ValueFunction, ValueModel, as_value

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


@dataclasses.dataclass(frozen=True)
class _Linear(Value):
    """A user's value: subclassing ``Value`` registers it as a pytree (``w`` a child, ``label`` static)."""

    system: object
    w: jax.Array
    label: str = dataclasses.field(default="linear", metadata={"static": True})

    def value(self, t, x):
        return self.w @ x - t

    def fingerprint(self):
        return self.label


def test_a_user_subclass_of_value_is_a_pytree_with_derived_gradient_and_policy():
    value = _Linear(SYSTEM, jnp.array([1.0, 2.0, 0.0]))
    leaves, treedef = jax.tree_util.tree_flatten(value)
    assert len(leaves) == 1 and np.array_equal(leaves[0], value.w)
    rebuilt = jax.tree_util.tree_unflatten(treedef, leaves)
    assert type(rebuilt) is _Linear and rebuilt.w is value.w and rebuilt.label == "linear"
    fn = jax.jit(lambda v, x: v.value_and_grad(0.5, x))
    v, grad = fn(value, jnp.ones(3))
    assert float(v) == 2.5 and np.array_equal(grad, [1.0, 2.0, 0.0])
    size = fn._cache_size()
    fn(_Linear(SYSTEM, jnp.zeros(3)), jnp.ones(3))  # new leaves, same static data: no recompilation
    assert fn._cache_size() == size
    fn(_Linear(SYSTEM, jnp.zeros(3), label="other"), jnp.ones(3))  # a static field is part of the treedef
    assert fn._cache_size() == size + 1
    u, d = value.policy(0.5, jnp.ones(3))
    p = jnp.array([1.0, 2.0, 0.0])
    assert np.array_equal(u, SYSTEM.optimal_control(jnp.ones(3), p))
    assert np.array_equal(d, SYSTEM.optimal_disturbance(jnp.ones(3), p))
    # the library's kinds are registered the same way: parameters are the only leaves
    held = HeldControl(ValueFunction(SYSTEM, lambda p, t, x: p * x[0], jnp.float32(2.0)))
    assert [float(a) for a in jax.tree_util.tree_leaves(held)] == [2.0]


def test_a_value_subclass_must_define_fingerprint_and_be_a_dataclass():
    @dataclasses.dataclass(frozen=True)
    class NoFingerprint(Value):
        system: object

        def value(self, t, x):
            return x[0]

    with pytest.raises(TypeError, match="does not define fingerprint"):
        NoFingerprint(SYSTEM)

    class NotADataclass(Value):
        system = SYSTEM

        def value(self, t, x):
            return x[0]

        def fingerprint(self):
            return "x"

    with pytest.raises(TypeError, match="is not a dataclass"):
        jax.tree_util.tree_leaves(NotADataclass())
