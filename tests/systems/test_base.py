"""``reachjax.systems.base``: static pytrees, frozen dataclasses, and the hint for unhashable or
unregistered systems."""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import jax
import numpy as np
import pytest

import reachjax as rj
from reachjax.systems.base import register_static_pytree, tracing_hint
from tests.toys import Cart


def test_register_static_pytree_is_idempotent():
    assert register_static_pytree(Cart) is Cart  # already registered on subclassing: left alone
    assert register_static_pytree(Cart) is Cart
    assert jax.tree_util.tree_leaves(Cart()) == []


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


def test_a_system_subclass_without_a_frozen_dataclass_is_a_clear_error():
    from reachjax.systems.dubins3d import Dubins3D

    class NoDataclass(Dubins3D):
        gain: float = 2.0

    with pytest.raises(TypeError, match=r"NoDataclass declares the field gain but is not a dataclass: write "
                                        r"@dataclasses.dataclass\(frozen=True\) above class NoDataclass"):
        NoDataclass()

    class Constants(Dubins3D):  # ClassVars only: nothing to declare, fine
        from typing import ClassVar
        gain: ClassVar[float] = 2.0

    assert Constants().gain == 2.0

    @dataclasses.dataclass(frozen=True)
    class Fine(Dubins3D):
        gain: float = 2.0

    assert Fine(gain=3.0).gain == 3.0
