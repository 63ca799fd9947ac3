"""The falsifier: counterexamples in S_delta, each re-checked, deterministic, never in the certificate."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

import reachjax as rj
from reachjax.search.falsifier import FALSIFY_METHODS, FalsifySettings, HeldControl, falsify, violation_times
from reachjax.simulate.rollouts import RolloutSettings, rollout, rollout_one, time_to_go_schedule
from reachjax.systems import make_system
from reachjax.util.limits import WorkLimitExceeded
from reachjax.zoo import pretrained_path

SYSTEM = rj.make_system("dubins3d")


ROLL = RolloutSettings(dt=0.0025, horizon=0.5, chunk_size=256)


def _distance(t, x):  # an optimistic "value": the distance to the obstacle, blind to the heading
    del t
    return SYSTEM.target(x)


#: V = l: the set {V >= 0} is everything outside the obstacle; the policy (grad l has no
#: heading component, so the turn rate is 0) drives straight, into the obstacle when aimed at it.
TOY = rj.ValueFunction(SYSTEM, _distance, takes_params=False, name="distance")


def _straight_line_hit_time(x, dt, steps):
    """First Euler step at which a car driving straight is within the obstacle (numpy)."""
    p = np.array(x[:2], np.float64)
    for k in range(steps + 1):
        if np.hypot(*p) - SYSTEM.radius <= 0:
            return k * dt
        p = p + dt * SYSTEM.velocity * np.array([np.cos(x[2]), np.sin(x[2])])
    return None


@pytest.fixture(scope="module")
def searches():
    # keep_value=False: the toy's violations lie deep inside the set (see FalsifySettings)
    return {m: falsify(TOY, FalsifySettings(budget=256, method=m, batch=32, seed=0, keep_value=False),
                       rollout_settings=ROLL)
            for m in FALSIFY_METHODS}


@pytest.mark.parametrize("method", FALSIFY_METHODS)
def test_every_counterexample_is_in_the_set_and_violates_under_a_plain_rollout(searches, method):
    found = searches[method]
    assert len(found.states) > 0 and found.unconfirmed == 0
    assert np.all(np.asarray([SYSTEM.target(x) for x in found.states]) >= 0)  # inside {V >= 0}
    again = rollout(TOY, found.states, ROLL)
    assert np.all(again.unsafe) and np.allclose(again.costs, found.costs)
    assert len(np.unique(found.states, axis=0)) == len(found.states)  # deduplicated
    assert np.all(np.diff(found.found_at) >= 0) and found.found_at[-1] <= found.rollouts <= 256


@pytest.mark.parametrize("method", FALSIFY_METHODS)
def test_every_counterexample_violates_on_the_certificates_early_exit_path(searches, method):
    from reachjax.simulate.early_exit import early_exit_rollout

    assert SYSTEM.has_target_bound  # so the certificate's path prunes here
    found = searches[method]
    out = early_exit_rollout(TOY, found.states, ROLL, prune_unreachable=True, values=False)
    assert np.all(out.unsafe)


@pytest.mark.parametrize("method", ["uniform", "gradient"])
def test_a_state_the_certificates_path_calls_safe_is_not_a_counterexample(method, monkeypatch):
    """Confirmation needs both paths: where early exit with pruning disagrees with the plain
    rollout (here forced for every other state), the state is dropped and counted unconfirmed."""
    import importlib

    F = importlib.import_module("reachjax.simulate.engine")  # the default engine runs the confirmations
    real, calls = F.early_exit_rollout, []

    def disagreeing(value, states, settings, **kw):
        calls.append(kw)
        out = real(value, states, settings, **kw)
        flip = np.arange(len(states)) % 2 == 0
        return dataclasses.replace(out, unsafe=out.unsafe & ~flip)

    settings = FalsifySettings(budget=256, method=method, batch=32, seed=0, keep_value=False)
    honest = falsify(TOY, settings, rollout_settings=ROLL)
    monkeypatch.setattr(F, "early_exit_rollout", disagreeing)
    found = falsify(TOY, settings, rollout_settings=ROLL)
    assert calls and all(kw["prune_unreachable"] is True for kw in calls)
    assert 0 < len(found.states) < len(honest.states)
    assert found.candidates == honest.candidates and found.unconfirmed == found.candidates - len(found.states)
    kept = {tuple(x) for x in found.states}
    assert kept < {tuple(x) for x in honest.states}


def test_violation_times_are_the_first_step_inside_the_obstacle(searches):
    found = searches["gradient"]
    steps = ROLL.num_steps(0.5)
    expected = [_straight_line_hit_time(x, ROLL.dt, steps) for x in found.states]
    assert None not in expected
    assert np.allclose(found.times, expected, atol=1e-6)
    assert np.allclose(violation_times(TOY, found.states, ROLL), found.times)


def test_the_gradient_search_finds_more_per_rollout_than_uniform_sampling(searches):
    assert searches["gradient"].per_thousand > 1.5 * searches["uniform"].per_thousand > 0


def test_the_search_is_deterministic_for_a_seed_and_changes_with_it(searches):
    again = falsify(TOY, FalsifySettings(budget=256, method="gradient", batch=32, seed=0, keep_value=False),
                    rollout_settings=ROLL)
    other = falsify(TOY, FalsifySettings(budget=256, method="gradient", batch=32, seed=1, keep_value=False),
                    rollout_settings=ROLL)
    assert np.array_equal(again.states, searches["gradient"].states)
    assert not np.array_equal(other.states[:5], again.states[:5])


def test_held_control_rollout_has_the_plain_rollouts_costs():
    import jax
    import jax.numpy as jnp

    value = rj.load_value_model(_ckpt())
    states = np.asarray(value.system.sample_test_box(jax.random.PRNGKey(0), 16))
    settings = RolloutSettings(dt=0.01, horizon=0.3)
    times = jnp.asarray(time_to_go_schedule(0.3, 0.01, 30))
    with jax.default_matmul_precision("highest"):
        held = jax.vmap(lambda x: rollout_one(HeldControl(value), x, times, np.float32(0.01))[0])(states)
        grads = jax.vmap(jax.grad(lambda x: rollout_one(HeldControl(value), x, times,
                                                        np.float32(0.01))[0]))(jnp.asarray(states))
    assert np.allclose(np.asarray(held), rollout(value, states, settings).costs, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(grads))) and np.any(np.asarray(grads) != 0)


def _ckpt():
    return pretrained_path("dubins3d_expert_avoid")


@pytest.mark.parametrize("field,value", [("method", "newton"), ("budget", 0), ("batch", -1), ("step_size", 0.0),
                                         ("elite_fraction", 1.5), ("delta", float("nan"))])
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        FalsifySettings(**{field: value})


def test_a_budget_below_one_iteration_is_refused():
    with pytest.raises(ValueError, match="budget=10 is smaller than one iteration"):
        FalsifySettings(budget=10, batch=32)


def test_verify_reports_falsification_and_leaves_the_certificate_untouched(tmp_path):
    settings = rj.VerifySettings(n=2000, epsilon=0.2, beta=0.01, volume_samples=20_000, iterative_rounds=0)
    plain = rj.verify(TOY, settings, rollout_settings=ROLL, progress=False)
    searched = rj.verify(TOY, settings, rollout_settings=ROLL, progress=False,
                         falsify=FalsifySettings(budget=128, batch=32))
    for key in ("learned_volume", "learned_set", "sweep", "certificate", "per_level_selection", "diagnostics"):
        assert getattr(searched, key) == getattr(plain, key)
    section = searched.falsification
    assert section["counterexamples"] == len(searched.counterexamples.states) > 0
    assert section["uniform_per_1000_rollouts"] == pytest.approx(1000 * plain.learned_set.k / 2000)
    level = plain.certificate.level if plain.certificate.certified else None
    expected = 0 if level is None else int(np.sum(searched.counterexamples.values >= level))
    assert section["in_certified_set"] == expected
    rj.save_verification(searched, tmp_path)
    with np.load(tmp_path / "counterexamples.npz") as data:
        assert np.array_equal(data["states"], searched.counterexamples.states)
    assert rj.load_verification(tmp_path).falsification["counterexamples"] == section["counterexamples"]


@pytest.mark.slow
def test_multivehicle_counterexamples_in_the_learned_set_recheck():
    policy = rj.load_value_model(pretrained_path("multivehicle_avoid"))
    found = falsify(policy, FalsifySettings(budget=512, batch=64, seed=1))
    assert len(found.states) >= 2 and found.unconfirmed == 0
    again = rollout(policy, found.states)
    assert np.all(again.unsafe) and np.all(again.costs <= 0)
    values = np.asarray(rj.value.chunked_values(policy, 1.0, found.states))
    assert np.all(values >= 0)
    assert dataclasses.asdict(found.settings)["budget"] == 512


@pytest.mark.slow
def test_dubins3d_expert_counterexamples_lie_in_the_grid_brt():
    """Near the learned boundary (delta = -0.05, where the expert tube holds violators) every
    counterexample of the near-optimal expert policy is in the grid BRT, within one cell."""
    from reachjax.grid.metrics import grid_brt_agreement
    from reachjax.grid.solve import solve_ground_truth

    policy = rj.load_value_model(pretrained_path("dubins3d_expert_avoid"))
    found = falsify(policy, FalsifySettings(budget=512, batch=64, delta=-0.05))
    agreement = grid_brt_agreement(solve_ground_truth(policy.system, 51), found.states)
    assert agreement["counterexamples"] == len(found.states) >= 2
    assert agreement["within_one_cell"] == len(found.states)
    assert np.all(found.values >= -0.05)


DUBINS_AVOID = make_system("dubins3d", "avoid")


def test_falsify_seed_and_budget_are_bounded():
    import reachjax as rj
    from reachjax.search.falsifier import FalsifySettings
    from reachjax.value.base import ValueFunction

    with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 2\*\*63\)"):
        FalsifySettings(seed=2 ** 64)
    with pytest.raises(ValueError, match="budget must be a positive integer"):
        FalsifySettings(budget=True)
    value = ValueFunction(DUBINS_AVOID, lambda p, t, x: jnp.linalg.norm(x[:2]) - 0.3)
    with pytest.raises(WorkLimitExceeded, match=r"falsify budget=10,000,000,000 trajectories of 400 Euler steps "
                                                r"plans 4e\+12 Euler steps"):
        rj.falsify(value, FalsifySettings(budget=10 ** 10, method="uniform"))
