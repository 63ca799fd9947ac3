"""The sign conventions of avoid, reach and reach-avoid problems, in one place."""

import jax.numpy as jnp
import numpy as np
import pytest

from reachjax import volumes
from reachjax.modes import Mode
from reachjax.systems import make_system


def test_parse_accepts_only_the_canonical_spellings():
    assert Mode.parse("reach_avoid") is Mode.REACH_AVOID and Mode.parse(Mode.AVOID) is Mode.AVOID
    for bad in ("reach-avoid", "Avoid", "", None, 1):
        with pytest.raises(ValueError, match=r"mode must be one of \['avoid', 'reach', 'reach_avoid'\]"):
            Mode.parse(bad)
    with pytest.raises(ValueError, match="reach_avoid"):
        make_system("rocket_landing_nogo", "reach-avoid")
    with pytest.raises(ValueError, match="mode must be one of"):
        volumes.volume_of(np.zeros(2), 0.0, "reach-avoid")


def test_mode_equals_and_hashes_like_its_string():
    assert Mode.AVOID == "avoid" and hash(Mode.AVOID) == hash("avoid")
    assert {"avoid": 1}[Mode.AVOID] == 1
    system = make_system("dubins3d", "reach")
    assert system.mode is Mode.REACH and system == make_system("dubins3d", Mode.REACH)


@pytest.mark.parametrize("mode,inside,violation,conservative", [
    ("avoid", [False, True, True], [True, True, False], [True, False, False]),
    ("reach", [True, True, False], [False, True, True], [False, False, True]),
    ("reach_avoid", [True, True, False], [False, True, True], [False, False, True]),
])
def test_sign_conventions(mode, inside, violation, conservative):
    m = Mode.parse(mode)
    v = np.array([-1.0, 0.0, 1.0])
    assert list(m.in_safe_set(v, 0.0)) == inside
    assert list(m.violation(v)) == violation
    assert list(m.conservative(v, np.zeros(3))) == conservative
    assert m.sign == (1.0 if mode == "avoid" else -1.0)
    # the oriented score puts the safe set on the same side in every mode
    assert list(m.sign * v >= m.sign * 0.0) == inside
    np.testing.assert_array_equal(np.asarray(m.in_safe_set(jnp.asarray(v), 0.0)), inside)


def test_decided_rules():
    cost = np.array([-0.1, 0.0, 0.1, 0.1])
    worst = np.array([-1.0, -1.0, -1.0, 0.0])
    assert list(Mode.AVOID.decided(cost, worst)) == [True, True, False, False]
    assert list(Mode.REACH.decided(cost, worst)) == [True, False, False, False]
    assert list(Mode.REACH_AVOID.decided(cost, worst)) == [True, False, False, True]


def test_nan_costs_are_violations_in_every_mode():
    for name, mode in (("dubins3d", "avoid"), ("dubins3d", "reach"), ("rocket_landing_nogo", "reach_avoid")):
        system = make_system(name, mode)
        assert bool(system.violation(np.float32(np.nan)))
        assert bool(Mode.parse(mode).violation(np.array([np.nan]))[0])


def test_one_membership_rule_compares_in_float64():
    """A float32 value and a level one float64 step above it: every caller agrees it is outside."""
    value = np.float32(0.3)
    level = np.nextafter(np.float64(value), np.inf)
    assert not Mode.AVOID.in_safe_set(np.array([value]), level)[0]
    assert Mode.REACH.in_safe_set(np.array([value]), level)[0]
    assert volumes.volume_of(np.array([value]), level, "avoid").count == 0
    assert not Mode.AVOID.in_safe_set(jnp.array([value]), level)[0]  # a concrete JAX array too
