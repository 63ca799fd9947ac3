"""``reachjax.simulate.sampling.SetSampler``: keyed test-box batches with their values, and
rejection samples of ``S_delta``."""

import jax
import numpy as np
import pytest

import reachjax as rj
from reachjax.simulate.sampling import SetSampler

SYSTEM = rj.make_system("dubins3d")  # avoid: S_delta = {V >= delta}


def _sampler(batch=64, seed=0):
    value = rj.ValueFunction(SYSTEM, lambda t, x: x[0], takes_params=False)
    return SetSampler(value, jax.random.PRNGKey(seed), SYSTEM.t_max, batch=batch)


def test_a_batch_depends_only_on_the_key_and_its_index():
    sampler = _sampler()
    states, values = sampler.draw(3)
    assert states.shape == (64, 3) and values.shape == (64,)
    np.testing.assert_array_equal(values, states[:, 0])  # V = x
    again = _sampler().draw(3)
    np.testing.assert_array_equal(again[0], states)
    assert not np.array_equal(sampler.draw(4)[0], states)
    assert not np.array_equal(_sampler(seed=1).draw(3)[0], states)
    assert np.all(SYSTEM.in_test_box(states))


def test_values_are_the_first_num_of_the_consecutive_batches():
    sampler = _sampler()
    values = sampler.values(100)
    np.testing.assert_array_equal(values, np.concatenate([sampler.draw(0)[1], sampler.draw(1)[1]])[:100])


def test_inside_returns_exactly_num_members_of_the_set_or_says_why_not():
    sampler = _sampler()
    states, values = sampler.inside(0.5, 40, max_draws=10_000)
    assert states.shape == (40, 3) and values.dtype == np.float32
    assert np.all(SYSTEM.mode.in_safe_set(values, 0.5)) and np.all(values == states[:, 0])
    with pytest.raises(ValueError, match="max_draws=128"):
        sampler.inside(1e9, 5, max_draws=128)
