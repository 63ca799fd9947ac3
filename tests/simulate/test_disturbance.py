"""Disturbance models of rollouts and certificates (reachjax.simulate.disturbance, verify(disturbance=...))."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

import reachjax as rj
from reachjax.cli import build_parser
from reachjax.simulate.disturbance import PolicyDisturbance, as_disturbance
from reachjax.simulate.early_exit import early_exit_rollout
from reachjax.simulate.rollouts import rollout
from tests.toys import BlindValue, Slide2D

DT = rj.RolloutSettings(dt=0.05)
SMALL = rj.VerifySettings(n=120, epsilon=0.1, beta=1e-3, volume_samples=1000, iterative_rounds=0)
STATES = np.random.default_rng(0).uniform(-1, 1, (48, 2)).astype(np.float32)


def push(t, x):
    """Full disturbance toward the failure set: every state of the box fails within 2.2 s."""
    return jnp.ones((1,), x.dtype)


def push_too_hard(t, x):
    return 1.5 * jnp.ones((1,), x.dtype)


def leaves_late(t, x):
    """Inside the box on the test box (``q <= 1``), outside once the state has left it."""
    return jnp.where(x[1] > 1.0, 2.0, 1.0) * jnp.ones((1,), x.dtype)


def test_learned_is_the_default_path_bit_for_bit():
    value = BlindValue()
    plain = rollout(value, STATES, DT)
    named = rollout(value, STATES, DT, disturbance="learned")
    np.testing.assert_array_equal(plain.costs, named.costs)
    early = early_exit_rollout(value, STATES, DT, disturbance=rj.LearnedDisturbance())
    np.testing.assert_array_equal(early.unsafe, plain.unsafe)
    default = rj.verify(value, SMALL, rollout_settings=DT, progress=False, return_samples=True)
    learned = rj.verify(value, SMALL, rollout_settings=DT, progress=False, return_samples=True, disturbance="learned")
    for key in ("states", "values", "violations", "uniform_values"):
        np.testing.assert_array_equal(default.samples[key], learned.samples[key])
    assert default.certificate == learned.certificate and default.learned_set == learned.learned_set
    assert default.disturbance["model"] == "learned"


def test_toy_certifies_everything_under_learned():
    value = BlindValue()
    learned = rj.verify(value, SMALL, rollout_settings=DT, progress=False)
    assert learned.learned_set.k == 0 and learned.certificate.certified
    assert learned.certificate.volume.estimate == 1.0
    assert "learned value's own d*" in learned.guarantee() and "time-to-go 2.5 s" in learned.guarantee()


@pytest.mark.slow
def test_toy_certifies_nothing_under_adversarial():
    value = BlindValue()
    adversary = rj.AdversarySettings(segments=2, restarts=3, iterations=8, step=0.3)
    attacked = rj.verify(value, SMALL, rollout_settings=DT, progress=False, disturbance=adversary)
    assert attacked.learned_set.k == attacked.learned_set.n == SMALL.n
    assert not attacked.certificate.certified and attacked.certificate.volume.estimate == 0.0
    assert attacked.guarantee().startswith("Not certified") and "not a proof" in attacked.guarantee()
    record = attacked.to_json()
    assert record["settings"]["disturbance"]["model"] == "adversarial"
    assert record["settings"]["disturbance"]["segments"] == 2 and "not a proof" in record["guarantee"]
    again = rj.Verification.from_json(json.loads(json.dumps(record)))
    assert again.disturbance["restarts"] == 3


@pytest.mark.slow
def test_adversarial_signal_is_confirmed_by_the_plain_rollout():
    value = BlindValue()
    settings = rj.AdversarySettings(segments=3, restarts=3, iterations=8, step=0.3)
    found = rj.adversarial_rollout(value, STATES[:8], settings, DT)
    assert found.unsafe.all() and found.signals.shape == (8, 3, 1)
    assert np.all(np.abs(found.signals) <= 1.0)
    np.testing.assert_array_equal(rj.search.signal_rollout(value, STATES[:8], found.signals, DT), found.costs)
    zero = rj.search.signal_rollout(value, STATES[:8], np.zeros_like(found.signals), DT)
    assert not rj.Mode.AVOID.violation(zero).any()  # the midpoint signal is the learned d* here: safe


def test_a_user_policy_in_bounds_is_used():
    pushed = rj.verify(BlindValue(), SMALL, rollout_settings=DT, progress=False, disturbance=push)
    assert pushed.learned_set.k == SMALL.n and not pushed.certificate.certified
    assert pushed.disturbance["callable"].endswith("push") and pushed.disturbance["reproducible"] is False


def test_a_user_policy_out_of_bounds_raises():
    with pytest.raises(ValueError, match=r"disturbance .*push_too_hard leaves the disturbance bounds"):
        rj.verify(BlindValue(), SMALL, rollout_settings=DT, progress=False, disturbance=push_too_hard)
    with pytest.raises(ValueError, match="leaves_late left the disturbance bounds"):  # the probe passes
        rollout(BlindValue(), STATES, DT, disturbance=leaves_late)
    with pytest.raises(ValueError, match="leaves_late left the disturbance bounds"):
        early_exit_rollout(BlindValue(), STATES, DT, disturbance=leaves_late)
    with pytest.raises(ValueError, match="shape"):
        PolicyDisturbance(lambda t, x: jnp.ones((2,))).check(Slide2D(), 2.5)


def test_sampled_is_reproducible_and_seeded():
    value = BlindValue()
    a = rollout(value, STATES, DT, disturbance=rj.SampledDisturbance(seed=3))
    b = rollout(value, STATES, DT, disturbance=rj.SampledDisturbance(seed=3))
    c = rollout(value, STATES, DT, disturbance=rj.SampledDisturbance(seed=4))
    np.testing.assert_array_equal(a.costs, b.costs)
    assert not np.array_equal(a.costs, c.costs)
    early = early_exit_rollout(value, STATES, DT, disturbance=rj.SampledDisturbance(seed=3))
    np.testing.assert_array_equal(early.unsafe, a.unsafe)
    held = rollout(value, STATES, DT, disturbance=rj.SampledDisturbance(seed=3, hold_steps=25))
    assert not np.array_equal(held.costs, a.costs)
    one = rj.verify(value, SMALL, rollout_settings=DT, progress=False, disturbance="sampled", return_samples=True)
    replay = rollout(value, one.samples["states"], DT, disturbance=rj.SampledDisturbance(seed=SMALL.seed))
    np.testing.assert_array_equal(one.samples["violations"], replay.unsafe)  # verify's draws: the seed's stream
    assert 0 < one.learned_set.k < SMALL.n
    assert one.disturbance["seed"] == SMALL.seed and "over those draws" in one.guarantee()
    with pytest.raises(ValueError, match="hold_steps"):
        rj.SampledDisturbance(hold_steps=0)


def test_systems_without_a_disturbance_reduce_to_learned():
    from tests.user_system import Drift2D

    system = Drift2D()
    value = rj.ValueFunction(system, lambda t, x: jnp.sqrt(x @ x) - 0.3, takes_params=False)
    settings = rj.VerifySettings(n=32, epsilon=0.2, beta=1e-2, volume_samples=500, iterative_rounds=0)
    out = rj.verify(value, settings, rollout_settings=rj.RolloutSettings(dt=0.05), progress=False,
                    disturbance="adversarial")
    assert out.disturbance["model"] == "learned" and out.disturbance["requested"] == "adversarial"
    assert "reduces to the learned d*" in out.guarantee()


def test_bad_disturbance_arguments_are_refused():
    with pytest.raises(ValueError, match="disturbance must be one of"):
        as_disturbance("worst")
    with pytest.raises(ValueError, match="a search, not a rollout model"):
        rollout(BlindValue(), STATES, DT, disturbance="adversarial")
    with pytest.raises(ValueError, match="segments"):
        rj.AdversarySettings(segments=0)


def test_cli_verify_takes_disturbance():
    args = build_parser().parse_args(["verify", "--system", "air3d", "--checkpoint", "x", "--n", "10",
                                      "--epsilon", "0.1", "--beta", "0.01", "--out", "o", "--disturbance", "sampled"])
    assert args.disturbance == "sampled"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["verify", "--system", "air3d", "--checkpoint", "x", "--n", "10", "--epsilon",
                                   "0.1", "--beta", "0.01", "--out", "o", "--disturbance", "worst"])


def test_the_sharded_engine_takes_the_model():
    value, model = BlindValue(), rj.SampledDisturbance(seed=3)
    plain = rollout(value, STATES, DT, disturbance=model)
    engine = rj.Engine.on(1)  # the sharded path on one device
    np.testing.assert_array_equal(engine.rollout(value, STATES, DT, disturbance=model).costs, plain.costs)
    early = engine.early_exit_rollout(value, STATES, DT, disturbance=model, values=False)
    np.testing.assert_array_equal(early.unsafe, plain.unsafe)
