"""``reachjax.deploy.closed_loop``: the filtered loop is a policy that rollouts and verify take."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reachjax as rj
from reachjax.certificates.results import Certificate, Volume
from reachjax.deploy import (
    SafetyFilter,
    filter_policy,
    simulate_filter,
)
from reachjax.simulate.rollouts import RolloutSettings, rollout
from reachjax.systems import make_system
from reachjax.value.base import ValueModel

SYSTEM = make_system("multivehicle")


def _certificate(level=0.1) -> Certificate:
    return Certificate("fixed_sequence", True, level, 3, 20_000, 1e-2, 1e-6, Volume.of(10, 100))


@pytest.fixture(scope="module")
def siren():
    """A small random SIREN on multivehicle (fast, with every feature of a trained one)."""
    model = ValueModel(SYSTEM, 16, 1)
    return model.bind(model.init(jax.random.PRNGKey(0)))


def _states(n, seed=1):
    return SYSTEM.sample_test_box(jax.random.PRNGKey(seed), n)


def _toward_origin(t, x):
    """Each car turns toward the origin (a nominal controller that collides)."""
    pos, th = x[:6].reshape(3, 2), x[6:9]
    heading = jnp.arctan2(-pos[:, 1], -pos[:, 0])
    return jnp.clip(4.0 * rj.systems.wrap_angle(heading - th), -1.1, 1.1)


@pytest.mark.slow
def test_the_filtered_loop_is_a_policy_rollouts_and_verify_take(siren):
    f = SafetyFilter(siren, _certificate(), margin=0.05)
    policy = filter_policy(f, _toward_origin)
    other = filter_policy(f, lambda t, x: jnp.zeros(3))
    assert policy.fingerprint() != other.fingerprint() != siren.fingerprint()
    settings = RolloutSettings(dt=0.05, chunk_size=64)
    x = np.asarray(_states(64, seed=7))
    filtered, pure = rollout(policy, x, settings), rollout(siren, x, settings)
    values, costs, unsafe = np.asarray(filtered.values), np.asarray(filtered.costs), np.asarray(filtered.unsafe)
    pure_values, pure_costs = np.asarray(pure.values), np.asarray(pure.costs)
    np.testing.assert_array_equal(values, pure_values)  # the set's value, at the horizon
    assert not np.array_equal(costs, pure_costs)  # a different closed loop
    loop = simulate_filter(policy, x, settings, keep=2)  # the demo's simulator: the same loop
    np.testing.assert_allclose(loop.costs, costs, atol=1e-5)  # float32: fused differently, same steps
    assert np.mean(loop.unsafe == unsafe) >= 0.95
    assert loop.trajectories.shape == (2, 21, 9) and 0 < loop.intervention_rate()["steps"] < 1
    alone = simulate_filter(filter_policy(f, _toward_origin, enabled=False), x, settings)
    assert alone.intervention_rate() == {"steps": 0.0, "trajectories": 0.0}
    assert alone.collision_rate().k > loop.collision_rate().k
    result = rj.verify(policy, rj.VerifySettings(n=64, epsilon=0.5, beta=1e-2, volume_samples=2000,
                                                 iterative_rounds=0), set_value=siren,
                       rollout_settings=settings, progress=False)
    assert result.provenance["policy_fingerprint"] == policy.fingerprint()
    assert result.learned_set.n == 64
