"""Rollouts: fidelity to the original simulator, cost functionals, chunking, recompilation, errors."""

import dataclasses
import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.simulate.rollouts import Rollouts, RolloutSettings, rollout
from reachjax.systems import make_system
from reachjax.training.loading import load_value_model
from reachjax.value.base import ValueModel
from reachjax.value.deepreach_io import load_deepreach_model
from reachjax.value.normalisation import default_normalisation
from reachjax.zoo import pretrained_path
from tests.conftest import reference_path

rollout_mod = importlib.import_module("reachjax.simulate.rollouts")  # the module (rj.rollout is the function)


# reference file -> (checkpoint, system, mode, alpha, states checked)
REFERENCE = {
    "dubins3d_expert_avoid": ("dubins3d_expert_avoid", "dubins3d", "avoid", 1.2, 1024),
    "dubins3d_expert_reach": ("dubins3d_expert_reach", "dubins3d", "reach", 1.2, 1024),
    "dubins3d_poor_avoid": ("dubins3d_poor_avoid", "dubins3d", "avoid", 1.0, 1024),
    "multivehicle": ("multivehicle_avoid", "multivehicle", "avoid", 1.2, 512),
}


@pytest.mark.slow
@pytest.mark.parametrize("reference", sorted(REFERENCE))
def test_fidelity_against_original_simulator(reference):
    checkpoint, name, mode, alpha, n = REFERENCE[reference]
    data = np.load(reference_path(reference))
    system = make_system(name, mode)
    value = load_deepreach_model(pretrained_path(checkpoint), system,
                                 default_normalisation(system, angle_alpha_factor=alpha))
    assert value.model == load_value_model(pretrained_path(checkpoint)).model  # as its settings.json says
    assert float(data["dt"]) == 0.0025 and float(data["t"]) == 1.0
    out = rollout(value, data["states"][:n], RolloutSettings(chunk_size=256))
    ref_costs, ref_values = data["costs"][:n], data["values"][:n]
    assert np.all(np.abs(out.values - ref_values) <= 1e-5)
    assert np.mean(np.abs(out.costs - ref_costs) <= 1e-4) >= 0.99
    assert np.mean(out.unsafe == np.asarray(system.violation(ref_costs))) >= 0.999


def _numpy_rollout(model, params, x0, dt, steps):
    """Independent loop: explicit Euler with jax.grad for the policy, numpy for the rest."""
    system = model.system
    grad = jax.jit(jax.grad(model.raw_value, argnums=2))
    x = np.asarray(system.wrap(jnp.asarray(x0)), np.float32)
    ls, gs = [float(system.target(x))], [float(system.avoid_set(x))] if system.mode == "reach_avoid" else []
    for k in range(steps):
        t = np.float32(model.system.t_max - k * dt)
        p = grad(params, t, x)
        u, d = system.optimal_control(x, p), system.optimal_disturbance(x, p)
        x = np.asarray(system.wrap(x + np.float32(dt) * system.dynamics(x, u, d)), np.float32)
        ls.append(float(system.target(x)))
        if system.mode == "reach_avoid":
            gs.append(float(system.avoid_set(x)))
    if system.mode == "reach_avoid":
        worst = np.maximum.accumulate(-np.asarray(gs))
        return np.min(np.maximum(ls, worst))
    return np.min(ls)


@pytest.mark.parametrize("name,mode", [("air3d", "avoid"), ("rocket_landing", "reach"),
                                       ("rocket_landing_nogo", "reach_avoid"),
                                       ("dubins3d", "reach")])
@pytest.mark.slow
def test_cost_functional_matches_independent_loop(name, mode):
    system = make_system(name, mode, t_max=0.1)
    model = ValueModel(system, hidden_features=16, num_hidden_layers=1)
    params = model.init(jax.random.PRNGKey(0))
    states = system.sample_test_box(jax.random.PRNGKey(1), 4)
    dt, steps = 0.01, 10
    out = rollout(model.bind(params), states, RolloutSettings(dt=dt, chunk_size=4))
    expected = [_numpy_rollout(model, params, x, dt, steps) for x in np.asarray(states)]
    np.testing.assert_allclose(out.costs, expected, rtol=1e-4, atol=1e-5)
    assert np.array_equal(out.unsafe, np.asarray(system.violation(np.asarray(expected))))


def test_reach_avoid_cost_counts_no_go_before_target():
    """A cost is positive if the trajectory hit the wall, even if it lands afterwards."""
    from reachjax.simulate.rollouts import running_cost_init, running_cost_update

    system = make_system("rocket_landing_nogo")

    def cost_of(points):
        path = [jnp.array(p + [0.0] * 4) for p in points]
        cost, worst = running_cost_init(system, path[0])
        for x in path[1:]:
            cost, worst = running_cost_update(system, cost, worst, x)
        return float(cost)

    start, wall, pad = [-40.0, 50.0], [-25.0, 50.0], [0.0, 15.0]
    # l(start) = 30/150; in the wall g = -5; on the pad l = -5/10
    assert cost_of([start, pad]) == pytest.approx(-0.5)
    assert cost_of([start, wall, pad]) == pytest.approx(0.2)  # min(0.2, max(0.2, 5), max(-0.5, 5))
    assert bool(system.violation(cost_of([start, wall, pad])))
    assert not bool(system.violation(cost_of([start, pad])))


def test_chunk_size_does_not_change_results():
    system = make_system("dubins3d", "avoid", t_max=0.05)
    model = ValueModel(system, hidden_features=16, num_hidden_layers=1)
    value = model.bind(model.init(jax.random.PRNGKey(2)))
    states = np.asarray(system.sample_test_box(jax.random.PRNGKey(3), 23))
    a = rollout(value, states, RolloutSettings(dt=0.01, chunk_size=5))
    b = rollout(value, states, RolloutSettings(dt=0.01, chunk_size=64))
    # different batch shapes may round matmuls differently (float32 ulps), nothing more
    np.testing.assert_allclose(a.values, b.values, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(a.costs, b.costs, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(a.unsafe, b.unsafe)
    # the same chunk shape gives bitwise the same numbers wherever a state sits in the queue
    c = rollout(value, states[::-1], RolloutSettings(dt=0.01, chunk_size=5))
    np.testing.assert_array_equal(c.costs[::-1][:20], a.costs[:20])


def test_equal_new_system_does_not_recompile():
    def run():
        system = make_system("dubins3d", "reach", velocity=0.6, t_max=0.05)
        model = ValueModel(system, hidden_features=8, num_hidden_layers=1)
        value = model.bind(model.init(jax.random.PRNGKey(0)))
        states = np.zeros((3, 3), np.float32) + 0.5
        return rollout(value, states, RolloutSettings(dt=0.01, chunk_size=4))

    run()
    size = rollout_mod._rollout_chunk._cache_size()
    run()
    assert rollout_mod._rollout_chunk._cache_size() == size


def test_bad_rollout_inputs():
    system = make_system("dubins3d")
    model = ValueModel(system, hidden_features=8, num_hidden_layers=1)
    value = model.bind(model.init(jax.random.PRNGKey(0)))
    with pytest.raises(ValueError, match="bind"):  # the old (model, params) pair
        rollout((model, value.params), np.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"shape \(n, 3\).*\(5, 4\)"):
        rollout(value, np.zeros((5, 4)))
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        rollout(value, np.zeros(3))
    bad = np.zeros((4, 3))
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"NaN or inf in 1 rows \(first: \[2\]\)"):
        rollout(value, bad)
    bad[2, 1] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        rollout(value, bad)
    with pytest.raises(ValueError, match="does not divide the horizon"):
        rollout(value, np.zeros((2, 3)), RolloutSettings(dt=0.003))
    with pytest.raises(ValueError, match="does not divide the horizon"):
        RolloutSettings(dt=0.3, horizon=1.0)
    for dt in (0.0, -0.01, float("nan")):
        with pytest.raises(ValueError, match="dt must be a positive number"):
            RolloutSettings(dt=dt)


@pytest.mark.parametrize("name,mode", [("dubins3d", "avoid"), ("dubins3d", "reach"),
                                       ("rocket_landing_nogo", "reach_avoid")])
@pytest.mark.slow
def test_nonfinite_trajectories_are_violations_in_every_mode(name, mode):
    """A policy that turns the state NaN used to 'reach' the target (smooth_norm(NaN) was 0)."""
    from reachjax.simulate.early_exit import early_exit_rollout
    from reachjax.simulate.rollouts import running_cost_init

    system = make_system(name, mode)
    model = ValueModel(system, hidden_features=8, num_hidden_layers=1)
    value = model.bind(jax.tree.map(lambda w: w * jnp.nan, model.init(jax.random.PRNGKey(0))))
    states = np.asarray(system.sample_test_box(jax.random.PRNGKey(1), 16))
    settings = RolloutSettings(dt=0.05, horizon=0.5, chunk_size=8)
    # decided at the first state (avoid: inside the obstacle; reach: inside the target): kept
    decided_at_start = np.asarray(system.mode.decided(*jax.vmap(running_cost_init, (None, 0))(system, states)))
    assert (~decided_at_start).sum() >= 8
    with pytest.warns(RuntimeWarning, match=f"{(~decided_at_start).sum()} of 16 trajectories became non-finite"):
        full = rollout(value, states, settings)
    np.testing.assert_array_equal(full.nonfinite, ~decided_at_start)
    assert full.unsafe[~decided_at_start].all() and np.isnan(full.costs[~decided_at_start]).all()
    assert not np.isnan(full.costs[decided_at_start]).any()
    with pytest.warns(RuntimeWarning, match="non-finite"):
        early = early_exit_rollout(value, states, settings)
    np.testing.assert_array_equal(early.unsafe, full.unsafe)
    np.testing.assert_array_equal(early.nonfinite, full.nonfinite)
    assert early.steps.max() <= 1  # decided at the first step


def test_states_that_overflow_float32_or_are_complex_are_refused():
    model = ValueModel(make_system("dubins3d"), hidden_features=8, num_hidden_layers=1)
    value = model.bind(model.init(jax.random.PRNGKey(0)))
    with pytest.raises(ValueError, match="overflows float32"):
        rollout(value, np.array([[1e30, 0.0, 0.0], [1e39, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="real numbers"):
        rollout(value, np.zeros((2, 3), complex))


def test_horizon_beyond_the_trained_one_needs_extrapolate():
    model = ValueModel(make_system("dubins3d"), hidden_features=8, num_hidden_layers=1)
    value = model.bind(model.init(jax.random.PRNGKey(0)))
    x = np.zeros((1, 3), np.float32) + 0.5
    with pytest.raises(ValueError, match=r"exceeds the system's t_max 1\.0"):
        rollout(value, x, RolloutSettings(dt=0.5, horizon=5.0))
    out = rollout(value, x, RolloutSettings(dt=0.5, horizon=5.0, extrapolate=True))
    assert np.isfinite(out.costs).all()


def test_rollouts_is_a_frozen_pytree_that_jitted_code_can_return():
    costs = np.array([-1.0, 0.5, np.nan], np.float32)
    out = Rollouts(values=np.zeros(3, np.float32), costs=costs, unsafe=np.array([False, True, True]),
                   nonfinite=np.isnan(costs))
    assert len(jax.tree_util.tree_leaves(out)) == 4  # the unset early-exit fields are empty subtrees
    back = jax.jit(lambda r: dataclasses.replace(r, costs=r.costs + 1, unsafe=~r.unsafe))(out)
    assert isinstance(back, Rollouts) and back.complete is None and back.slot_steps is None
    np.testing.assert_array_equal(back.costs, costs + 1)
    np.testing.assert_array_equal(back.unsafe, [True, False, False])
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.unsafe = out.nonfinite  # type: ignore[misc]
