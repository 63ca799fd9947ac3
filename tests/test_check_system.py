"""``check_system`` and the errors a user's system meets: each bad input gets a one-line error
naming the method (or class variable) at fault and the fix."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reachjax as rj
from reachjax.systems import SystemCheckError
from reachjax.systems.base import register_static_pytree, tracing_hint
from tests.toys import Cart, PlainCart


def _check(cls, **fields):
    return rj.check_system(cls(**fields), num_states=16, num_inputs=8)


def test_a_plain_frozen_dataclass_is_a_static_pytree_and_passes():
    system = Cart()
    assert jax.tree_util.tree_leaves(system) == [] and hash(system) == hash(Cart())
    errors = _check(Cart)
    assert set(errors.as_dict()) == {"hamiltonian_vs_optimal_inputs", "control_beaten_by_sample",
                                     "disturbance_beaten_by_sample"}
    # equal systems share compiled code: the system is static aux data of the pytree
    fn = jax.jit(lambda s, x: s.target(x))
    fn(Cart(), jnp.zeros(2))
    size = fn._cache_size()
    fn(Cart(), jnp.ones(2))
    assert fn._cache_size() == size


def test_register_static_pytree_is_idempotent():
    assert register_static_pytree(Cart) is Cart  # already registered on subclassing: left alone
    assert register_static_pytree(Cart) is Cart
    assert jax.tree_util.tree_leaves(Cart()) == []


class TargetOfShapeOne(Cart):
    def target(self, x):
        return (0.5 - x[0])[None]


class DriftTooShort(Cart):
    def drift(self, x):
        return x[1:]


class ControlMatrixFlat(Cart):
    def control_matrix(self, x):
        return jnp.array([0.0, 1.0], x.dtype)


class ComplexTarget(Cart):
    def target(self, x):
        return (0.5 - x[0]) * (1 + 0j)


class LogTarget(Cart):
    def target(self, x):
        return jnp.log(0.5 - x[0])  # NaN beyond the wall


class PythonBranch(Cart):
    def target(self, x):
        return 0.5 - x[0] if x[0] < 0.5 else 0.0  # a Python branch on a traced value


class WideSamples(Cart):
    def control_samples(self, num, seed=0):
        return np.zeros((num, 2))


@pytest.mark.parametrize("cls,match", [
    (TargetOfShapeOne, r"^cart: TargetOfShapeOne\.target\(x\) must return a scalar \(shape \(\)\); got shape \(1,\)$"),
    (DriftTooShort, r"^cart: DriftTooShort\.drift\(x\) must return shape \(2,\); got shape \(1,\)$"),
    (ControlMatrixFlat, r"ControlMatrixFlat\.control_matrix\(x\) must return shape \(2, 1\); got shape \(2,\)$"),
    (ComplexTarget, r"ComplexTarget\.target\(x\) must return real floating-point values; got dtype complex"),
    (LogTarget, r"LogTarget\.target\(x\) is not finite at x = \["),
    (PythonBranch, r"PythonBranch\.target\(x\) fails under jax\.jit / vmap on one state: TracerBoolConversionError"),
    (WideSamples, r"WideSamples\.control_samples\(num, seed\) must return an \(n, 1\) array with n >= 1; got shape"),
])
def test_bad_methods_are_named_in_one_line(cls, match):
    with pytest.raises(SystemCheckError, match=match) as info:
        _check(cls)
    assert "\n" not in str(info.value)


@dataclasses.dataclass(frozen=True)
class Disturbed(Cart):
    disturbance_dim: ClassVar[int] = 1
    disturbance_bounds: tuple = ((-0.1,), (0.1,))

    def disturbance_matrix(self, x):
        return jnp.ones((2,), x.dtype)  # not (state_dim, disturbance_dim)


def test_a_disturbance_matrix_of_the_wrong_shape_is_named():
    with pytest.raises(SystemCheckError, match=r"Disturbed\.disturbance_matrix\(x\) must return shape \(2, 1\)"):
        _check(Disturbed)


class PlainDynamicsTooLong(PlainCart):
    def control_samples(self, num, seed=0):
        return np.linspace(-1, 1, num)[:, None]

    def dynamics(self, x, u, d):
        return jnp.stack([x[1], u[0], 0.0])


def test_a_plain_system_names_what_it_lacks():
    with pytest.raises(SystemCheckError, match=r"^plain_cart: PlainCart\.control_samples\(num, seed\) is not defined"):
        _check(PlainCart)
    with pytest.raises(SystemCheckError, match=r"PlainDynamicsTooLong\.dynamics\(x, u, d\) must return shape \(2,\)"):
        _check(PlainDynamicsTooLong)

    @dataclasses.dataclass(frozen=True)
    class NoPhysics(rj.System):
        mode: str = "avoid"
        t_max: float = 1.0
        state_test_range: ClassVar[tuple] = ((-1.0, 1.0),)

        def target(self, x):
            return x[0]

    with pytest.raises(TypeError, match=r"NoPhysics does not define dynamics, hamiltonian, optimal_control: .*"
                                        r"ControlAffineSystem"):
        NoPhysics()

    @dataclasses.dataclass(frozen=True)
    class NoDrift(rj.ControlAffineSystem):
        mode: str = "avoid"
        t_max: float = 1.0
        state_test_range: ClassVar[tuple] = ((-1.0, 1.0),)

        def target(self, x):
            return x[0]

    with pytest.raises(TypeError, match="NoDrift does not define control_matrix, drift"):
        NoDrift()


def test_missing_bounds_fields_and_bad_declarations_are_named():
    @dataclasses.dataclass(frozen=True)
    class Unbounded(Cart):
        control_bounds = None

    with pytest.raises(TypeError, match=r"Unbounded must define control_bounds = \(\(lo,\) \* 1, \(hi,\) \* 1\)"):
        Unbounded()

    @dataclasses.dataclass(frozen=True)
    class NoHorizon(rj.ControlAffineSystem):
        mode: str = "avoid"
        state_dim: ClassVar[int] = 1
        state_test_range: ClassVar[tuple] = ((-1.0, 1.0),)

        def drift(self, x):
            return x

        def control_matrix(self, x):
            return jnp.zeros((1, 0), x.dtype)

        def target(self, x):
            return x[0]

    with pytest.raises(TypeError, match=r"NoHorizon must declare the dataclass field t_max \(e\.g\. mode: str"):
        NoHorizon()

    class ShortBox(Cart):
        state_test_range = ((-1.0, 1.0),)

    with pytest.raises(SystemCheckError, match=r"ShortBox\.state_test_range must be \(\(lo, hi\),\) \* state_dim"):
        _check(ShortBox)


def test_the_mode_error_names_modes():
    with pytest.raises(ValueError, match=r"cart supports mode in Cart\.modes = \('avoid',\) \(the ClassVar listing"):
        Cart(mode="reach")


def test_unhashable_and_unregistered_systems_get_a_hint():
    @dataclasses.dataclass(frozen=True)
    class Weighted(Cart):
        weights: tuple = (1.0, 2.0)

    bad = Weighted(weights=[1.0, 2.0])  # a list: the system no longer hashes
    with pytest.raises(TypeError, match=r"system Weighted is not hashable .*hint: Weighted must be a System subclass "
                                        r"written as @dataclasses.dataclass\(frozen=True\)"):
        rj.check_system(bad)
    value = rj.ValueFunction(bad, lambda t, x: bad.target(x), takes_params=False)
    with pytest.raises(TypeError, match="the system of value Weighted is not hashable"):
        rj.rollout(value, np.zeros((2, 2), np.float32), rj.RolloutSettings(dt=0.1))

    @dataclasses.dataclass(frozen=True)
    class Duck:  # quacks like a system, but is no System subclass: not a static pytree
        state_dim: int = 2

    with pytest.raises(TypeError, match="system Duck is not registered as a static pytree; hint: Duck must be a"):
        rj.check_system(Duck())
    # a JAX tracing error raised inside gets the hint appended, on one line
    with pytest.raises(TypeError, match=r"is not a valid JAX type\. \(hint: Cart must be a System subclass") as info:
        with tracing_hint(Cart()):
            raise TypeError("Argument 'Cart()' of type <class 'Cart'> is not a valid JAX type.\nmore detail")
    assert "\n" not in str(info.value)
