"""The adversarial disturbance search in the falsifier (reachjax.search.adversary, falsify(disturbance=...))."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import reachjax as rj
from tests.toys import BlindValue

DT = rj.RolloutSettings(dt=0.05)
ADVERSARY = rj.AdversarySettings(segments=2, restarts=3, iterations=8, step=0.3)


def push(t, x):
    return jnp.ones((1,), x.dtype)


@pytest.mark.slow
def test_falsifier_finds_what_the_learned_disturbance_misses():
    value = BlindValue()
    learned = rj.falsify(value, rj.FalsifySettings(budget=64, batch=16, method="uniform"), rollout_settings=DT)
    assert len(learned.states) == 0 and learned.disturbance["model"] == "learned"
    budget = 4 * ADVERSARY.rollouts_per_state
    found = rj.falsify(value, rj.FalsifySettings(budget=budget, batch=4, method="uniform"), rollout_settings=DT,
                       disturbance=ADVERSARY)
    assert len(found.states) == 4 and found.rollouts == budget
    assert found.signals.shape == (4, 2, 1) and found.summary()["disturbance"]["model"] == "adversarial"
    assert np.all(found.costs <= 0) and np.all(found.times > 0)
    again = rj.search.signal_rollout(value, found.states, found.signals, DT)
    np.testing.assert_array_equal(again, found.costs)  # confirmed by the plain rollout of the found signal


def test_falsifier_with_a_user_disturbance_policy():
    value = BlindValue()
    settings = rj.FalsifySettings(budget=16, batch=8, method="uniform")
    found = rj.falsify(value, settings, rollout_settings=DT, disturbance=push)
    assert len(found.states) == 16 and found.disturbance["model"] == "policy"
    assert found.signals is None and np.all(found.times <= 2.2 + 1e-6)


@pytest.mark.slow
def test_gradient_falsifier_with_a_user_disturbance_policy():
    settings = rj.FalsifySettings(budget=32, batch=8, method="gradient", max_steps=2)
    found = rj.falsify(BlindValue(), settings, rollout_settings=DT, disturbance=push)
    assert len(found.states) > 0 and np.all(found.costs <= 0)
