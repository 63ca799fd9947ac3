"""The sign conventions of avoid, reach and reach-avoid problems, in one place."""

import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.certificates import volumes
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


# ------------------------------------------------------------------ one membership rule
def _boundary_case(mode):
    """float32 values and a level one float64 step beyond one of them (outside the set)."""
    v = np.array([-0.3, 0.1, 0.25, 0.7], np.float32)
    edge = np.float64(v[1])
    level = np.nextafter(edge, np.inf if mode == "avoid" else -np.inf)
    assert np.float32(level) == v[1]  # in float32 the level IS the value: a float32 rule says inside
    expected = (v.astype(np.float64) >= level) if mode == "avoid" else (v.astype(np.float64) <= level)
    assert not expected[1]
    return v, float(level), expected


@pytest.mark.parametrize("mode", ["avoid", "reach", "reach_avoid"])
def test_a_level_one_float64_step_beyond_a_float32_value_has_one_membership_everywhere(mode, monkeypatch):
    import types

    import jax

    from reachjax.certificates.results import Certificate, Volume
    from reachjax.search import pairwise
    from reachjax.search.falsifier import Falsification, FalsifySettings
    from reachjax.study import steps as study_steps

    v, level, expected = _boundary_case(mode)
    m = Mode.parse(mode)
    system = make_system("dubins3d", "reach" if mode == "reach_avoid" else mode)
    checks = {
        "Mode.in_safe_set (numpy)": m.in_safe_set(v, level),
        "Mode.in_safe_set (jax)": m.in_safe_set(jnp.asarray(v), level),
        "Mode.in_safe_set (jit)": jax.jit(lambda x: m.in_safe_set(x, level))(jnp.asarray(v)),
    }
    for name, got in checks.items():
        np.testing.assert_array_equal(np.asarray(got), expected, err_msg=name)
    assert volumes.volume_of(v, level, mode).count == expected.sum()

    # the falsifier's count of counterexamples inside the certified set
    found = Falsification(states=np.zeros((4, 3), np.float32), values=v, costs=np.zeros(4, np.float32),
                          times=np.zeros(4, np.float32), found_at=np.arange(4), rollouts=4, candidates=4,
                          unconfirmed=0, settings=FalsifySettings(), system=system, wall_s=0.0)
    assert found.summary(certified_level=level)["in_certified_set"] == expected.sum()

    # the pairwise volumes: every state proven unsafe, so the proven share of the box is the set's
    class Sampler:
        batch = 4

        def __init__(self, *args):
            pass

        def draw(self, i):
            return np.zeros((4, 9), np.float32), v

    monkeypatch.setattr(pairwise, "SetSampler", Sampler)
    brt = types.SimpleNamespace(margin=0.1, proven_unsafe=lambda s: np.ones(len(s), bool),
                                trivial=lambda s: np.zeros(len(s), bool), t_max=1.0, margin_detail={},
                                pair_values=lambda s: np.zeros((len(s), 3)))
    value = types.SimpleNamespace(system=types.SimpleNamespace(mode=m, t_max=1.0))
    report = pairwise.proven_unsafe_volumes(brt, {"set": (value, level)}, num=4)["set"]
    assert report["box"]["count"] == report["box_dynamic"]["count"] == expected.sum()

    # the studies' paired difference: the same values under a level and under level +- 1 ulp of float32
    monkeypatch.setattr(study_steps, "volume_sample_values", lambda value, settings, horizon: v)
    study = types.SimpleNamespace(rollout=types.SimpleNamespace(resolve_horizon=lambda t: t),
                                  system=types.SimpleNamespace(mode=m, t_max=1.0), verify=None)

    def certified_at(lv):
        cert = Certificate("fixed_sequence", True, lv, 0, 1, 0.1, 0.1, Volume.empty(4))
        return types.SimpleNamespace(certificate=cert)

    d = volumes.paired_volume_difference(*study_steps.certified_members(study, None, None, certified_at(level),
                                                                        certified_at(float(v[1]))))
    assert (d["only_first"], d["only_second"]) == (0, 1)   # only the boundary point differs
