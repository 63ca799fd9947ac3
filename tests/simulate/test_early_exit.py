"""Early-exit rollouts: identical outcomes to full rollouts, decision logic, speed bounds, errors."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.simulate import early_exit as ee
from reachjax.simulate.early_exit import early_exit_rollout, outcome_decided, target_lower_bound
from reachjax.simulate.rollouts import RolloutSettings, rollout
from reachjax.systems import SYSTEMS, System, make_system
from reachjax.systems.base import register_static_pytree
from reachjax.systems.dubins3d import Dubins3D
from reachjax.value.base import ValueFunction, ValueModel
from reachjax.value.deepreach_io import load_deepreach_model
from reachjax.zoo import pretrained_path
from tests.conftest import reference_path

ALL = [(name, mode) for name, cls in SYSTEMS.items() for mode in cls.modes]


def _check_against_rollout(value, states, settings, full=None, **kwargs):
    full = rollout(value, states, settings) if full is None else full
    out = early_exit_rollout(value, states, settings, **kwargs)
    np.testing.assert_array_equal(out.unsafe, full.unsafe)
    done = out.complete
    # trajectories that ran to the horizon: bitwise the same cost (same batch shape)
    if kwargs.get("min_slots") is None:
        np.testing.assert_array_equal(out.costs[done], full.costs[done])
        np.testing.assert_array_equal(out.values, full.values)
    assert np.all(np.isnan(out.costs[~done]))
    # the cost at retirement bounds the full cost from above (running minimum)
    assert np.all(out.cost_bounds >= full.costs - 1e-6 * (kwargs.get("min_slots") is not None))
    assert np.all(out.steps <= settings.num_steps(settings.resolve_horizon(value.system.t_max)))
    return full, out


@pytest.mark.parametrize("checkpoint,mode", [("dubins3d_expert_reach", "reach"),
                                             ("dubins3d_expert_avoid", "avoid")])
@pytest.mark.slow
def test_shipped_dubins_checkpoints_same_outcomes(checkpoint, mode):
    system = make_system("dubins3d", mode)  # the default normalisation (alpha 1.2) is the checkpoints'
    value = load_deepreach_model(pretrained_path(checkpoint), system)
    states = np.load(reference_path(checkpoint))["states"][:40]
    settings = RolloutSettings(chunk_size=16, horizon=0.5)
    full, out = _check_against_rollout(value, states, settings, prune_unreachable=True)
    assert 0 < full.unsafe.mean() < 1  # both outcomes occur
    assert out.steps.sum() < 0.8 * 40 * 200  # the early exit saved work
    _check_against_rollout(value, states, settings, full)


@pytest.mark.slow
@pytest.mark.parametrize("name,mode", ALL)
def test_random_networks_same_outcomes_every_system(name, mode):
    system = make_system(name, mode)
    model = ValueModel(system, hidden_features=32, num_hidden_layers=2)
    value = model.bind(model.init(jax.random.PRNGKey(11)))
    states = np.asarray(system.sample_test_box(jax.random.PRNGKey(12), 70))
    settings = RolloutSettings(dt=0.01, horizon=0.4 if name != "air3d" else 0.5, chunk_size=16)
    full, out = _check_against_rollout(value, states, settings, block_steps=3)
    assert out.complete.sum() < 70 or mode == "avoid"
    _check_against_rollout(value, states, settings, full, block_steps=3, prune_unreachable=True)
    if name == "dubins3d":  # shrinking the pool at the tail (other batch shapes) keeps the flags
        _check_against_rollout(value, states, settings, full, block_steps=3, min_slots=2)


@pytest.mark.slow
def test_reach_avoid_decides_on_no_go_and_on_target():
    """rocket_landing_nogo with a random net and a shortened horizon: both early decisions occur."""
    system = make_system("rocket_landing_nogo")
    model = ValueModel(system, hidden_features=32, num_hidden_layers=2)
    value = model.bind(model.init(jax.random.PRNGKey(3)))
    # start inside the wall (decided unsafe at once), on the pad (safe at once), and in the open
    states = np.array([[-25.0, 50.0, 0, 0, 0, 0], [0.0, 15.0, 0, 0, 0, 0], [100.0, 140.0, 0, 0, 0, 0],
                       [-60.0, 60.0, 0, 150.0, -20.0, 0]], np.float32)
    states = np.concatenate([states, np.asarray(system.sample_test_box(jax.random.PRNGKey(4), 28))])
    settings = RolloutSettings(dt=0.01, horizon=0.5, chunk_size=8)
    _full, out = _check_against_rollout(value, states, settings, block_steps=2)
    assert out.steps[0] == 0 and out.unsafe[0]       # in the wall: worst >= 0 at k = 0
    assert out.steps[1] == 0 and not out.unsafe[1]   # on the pad: cost < 0 at k = 0
    assert out.complete[2]                               # undecided without the bound


def _brute_force_flags(system, ls, gs):
    """For each prefix, (decided by outcome_decided, final violation flag)."""
    cost, worst = ls[0], -gs[0] if system.mode == "reach_avoid" else 0.0
    if system.mode == "reach_avoid":
        cost = max(ls[0], worst)
    decided = [bool(outcome_decided(system, cost, worst))]
    for l, g in zip(ls[1:], gs[1:], strict=True):
        if system.mode == "reach_avoid":
            worst = max(worst, -g)
            cost = min(cost, max(l, worst))
        else:
            cost = min(cost, l)
        decided.append(bool(outcome_decided(system, cost, worst)))
    return decided, bool(system.violation(cost))


@pytest.mark.parametrize("name,mode", [("dubins3d", "avoid"), ("dubins3d", "reach"),
                                       ("rocket_landing_nogo", "reach_avoid")])
def test_decided_outcomes_never_change(name, mode):
    """Property: once outcome_decided holds, the running cost's flag equals the final one."""
    system = make_system(name, mode)
    rng = np.random.default_rng(0)
    flips = 0
    for _ in range(400):
        ls, gs = rng.normal(0.5, 1, 12).astype(np.float32), rng.normal(0.5, 1, 12).astype(np.float32)
        decided, final = _brute_force_flags(system, ls, gs)
        for i, dec in enumerate(decided):
            sub = _brute_force_flags(system, ls[:i + 1], gs[:i + 1])[1]
            if dec:
                assert sub == final
            flips += sub != final
    assert flips > 0  # the undecided prefixes do change outcome: the test can see a wrong rule


@pytest.mark.slow
@pytest.mark.parametrize("name,mode", ALL)
def test_target_lower_bound_holds_for_any_control(name, mode):
    system = make_system(name, mode)
    steps, dt, n = 60, 0.01, 256
    x0 = system.sample_test_box(jax.random.PRNGKey(5), n)
    us = jnp.asarray(system.control_samples(200), jnp.float32)
    ds = jnp.asarray(system.disturbance_samples(200), jnp.float32)
    ku, kd = jax.random.split(jax.random.PRNGKey(6))
    iu = jax.random.randint(ku, (steps, n), 0, us.shape[0])
    idn = jax.random.randint(kd, (steps, n), 0, max(ds.shape[0], 1))

    @jax.jit
    def simulate(x0):
        def step(x, idx):
            u = us[idx[0]]
            d = ds[idx[1]] if ds.shape[1] else jnp.zeros((x.shape[0], 0), jnp.float32)
            x = jax.vmap(lambda xx, uu, dd: system.wrap(xx + jnp.float32(dt) * system.dynamics(xx, uu, dd)))(
                x, u, d)
            return x, jax.vmap(system.target)(x)
        _, ls = jax.lax.scan(step, x0, (iu, idn))
        return ls

    ls = np.asarray(simulate(x0))                      # (steps, n)
    for s in (1, 10, steps):
        bound = jax.vmap(target_lower_bound, in_axes=(None, 0, None, None))(
            system, x0, jnp.int32(s), np.float32(dt))
        assert np.all(ls[:s].min(axis=0) >= np.asarray(bound))


def test_target_lower_bound_is_tight_for_dubins():
    """Driving straight at the target attains the speed bound up to the float margin."""
    system = make_system("dubins3d", "reach")
    x = jnp.array([0.9, 0.0, np.pi], jnp.float32)
    bound = float(target_lower_bound(system, x, jnp.int32(100), np.float32(0.0025)))
    l_after = 0.9 - 0.6 * 0.25 - 0.25
    assert l_after - 3e-3 < bound < l_after


def test_early_exit_rejects_bad_arguments():
    system = make_system("dubins3d", "reach", t_max=0.05)
    model = ValueModel(system, hidden_features=8, num_hidden_layers=1)
    params = model.init(jax.random.PRNGKey(0))
    value = model.bind(params)
    states = np.zeros((3, 3), np.float32) + 0.5
    settings = RolloutSettings(dt=0.01, chunk_size=4)
    for kwargs, match in [(dict(block_steps=0), "block_steps"), (dict(num_slots=0), "num_slots"),
                          (dict(min_slots=5), "min_slots"), (dict(min_slots=0), "min_slots")]:
        with pytest.raises(ValueError, match=match):
            early_exit_rollout(value, states, settings, **kwargs)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        early_exit_rollout(value, np.zeros((2, 4)), settings)

    @register_static_pytree
    @dataclasses.dataclass(frozen=True)
    class Unbounded(Dubins3D):
        name = "unbounded"
        target_lower_bound = System.target_lower_bound  # a system that knows no speed bound

    model2 = ValueModel(Unbounded(mode="reach", t_max=0.05), hidden_features=8, num_hidden_layers=1)
    with pytest.raises(ValueError, match="no speed bound"):
        early_exit_rollout(model2.bind(params), states, settings, prune_unreachable=True)
    out = early_exit_rollout(value, np.zeros((0, 3)), settings)
    assert out.unsafe.shape == (0,) and out.values.shape == (0,)


def test_equal_new_system_does_not_recompile():
    def run():
        system = make_system("dubins3d", "reach", t_max=0.05)
        model = ValueModel(system, hidden_features=8, num_hidden_layers=1)
        value = model.bind(model.init(jax.random.PRNGKey(0)))
        states = np.zeros((5, 3), np.float32) + 0.5
        return early_exit_rollout(value, states, RolloutSettings(dt=0.01, chunk_size=4))

    run()
    size = ee._advance._cache_size()
    run()
    assert ee._advance._cache_size() == size


def test_a_row_with_j_steps_to_go_is_bitwise_a_plain_rollout_of_horizon_j_dt():
    system = make_system("dubins3d", "avoid")
    # the policy's turn (sign of dV/dtheta = sin(6 t)) flips with the time-to-go it queries
    policy = ValueFunction(system, lambda t, x: system.target(x) + 0.3 * jnp.sin(6.0 * t) * jnp.sin(x[2]),
                           takes_params=False, name="time-varying")
    states = np.asarray(policy.system.sample_test_box(jax.random.PRNGKey(4), 16))
    top = RolloutSettings(dt=0.05, chunk_size=16)  # K = 20
    mixed = np.array([1, 7, 20, 3] * 4)
    out = early_exit_rollout(policy, states, top, values=False, steps_to_go=mixed)
    assert np.all(out.steps <= mixed) and np.all(out.steps[out.complete] == mixed[out.complete])
    for j in (1, 3, 7, 20):
        rows = mixed == j
        plain = rollout(policy, states[rows], dataclasses.replace(top, horizon=1.0 - 0.05 * (20 - j)))
        np.testing.assert_array_equal(out.unsafe[rows], plain.unsafe)
        done = out.complete[rows]
        assert done.any()  # rows are bitwise independent of the batch on XLA CPU
        np.testing.assert_array_equal(out.costs[rows][done], plain.costs[done])
    with pytest.raises(ValueError, match="values=False"):
        early_exit_rollout(policy, states, top, steps_to_go=mixed)
    with pytest.raises(ValueError, match=r"in \[0, K=20\]"):
        early_exit_rollout(policy, states, top, values=False, steps_to_go=mixed + 20)


# ---- heading-aware prune bounds: no discrete trajectory beats them ---------------------------------

TURNING = [("multivehicle", "avoid"), ("dubins3d", "avoid"), ("dubins3d", "reach"), ("air3d", "avoid"),
           ("dubins_pair", "avoid")]


def _turn_signals(strategy, rng, steps, n, dim, w):
    """``(steps, n, dim)`` inputs in ``[-w, w]``: constant max turn, bang-bang switching, random."""
    if strategy == "constant":
        return np.broadcast_to(w * rng.choice([-1.0, 1.0], (1, n, dim)), (steps, n, dim))
    if strategy == "bang_bang":
        period = rng.integers(1, max(steps // 2, 2), (1, n, dim))
        phase = rng.integers(0, 2, (1, n, dim))
        return w * np.where(((np.arange(steps)[:, None, None] // period) + phase) % 2 == 0, 1.0, -1.0)
    return rng.uniform(-w, w, (steps, n, dim))


def _discrete_min_target(system, x0, us, ds, dt):
    """``(steps + 1, n)`` running minimum of ``l`` along forward-Euler trajectories (wrapped)."""
    @jax.jit
    def simulate(x0, us, ds):
        def step(x, inputs):
            u, d = inputs
            x = jax.vmap(lambda xx, uu, dd: system.wrap(xx + jnp.float32(dt) * system.dynamics(xx, uu, dd)))(x, u, d)
            return x, jax.vmap(system.target)(x)
        _, ls = jax.lax.scan(step, x0, (us, ds))
        return jnp.minimum.accumulate(jnp.concatenate([jax.vmap(system.target)(x0)[None], ls]), axis=0)
    return np.asarray(simulate(x0, jnp.asarray(us, jnp.float32), jnp.asarray(ds, jnp.float32)))


@pytest.mark.parametrize("name,mode", TURNING)
@pytest.mark.parametrize("dt,steps", [(0.0025, 400), (0.05, 40)])
def test_heading_bound_holds_for_turning_controls(name, mode, dt, steps):
    """Constant max turn, bang-bang and random turn rates (and disturbances): the running minimum
    of ``l`` over ``s`` Euler steps never falls below ``target_lower_bound(x0, s)``."""
    system = make_system(name, mode)
    rng = np.random.default_rng(steps + 10 * len(name) + len(mode))
    n = 160
    x0 = np.asarray(system.sample_test_box(jax.random.PRNGKey(steps), n))
    w = system.omega_max
    sizes = (1, 7, steps // 4, steps // 2, steps)
    bounds = {s: np.asarray(jax.vmap(system.target_lower_bound, in_axes=(0, None, None))(
        jnp.asarray(x0), jnp.int32(s), np.float32(dt))) for s in sizes}
    slack = np.inf
    for strategy in ("constant", "bang_bang", "random"):
        us = _turn_signals(strategy, rng, steps, n, system.control_dim, w)
        ds = _turn_signals(strategy, rng, steps, n, system.disturbance_dim, w)
        ls = _discrete_min_target(system, x0, us, ds, dt)
        for s in sizes:
            assert np.all(ls[s] >= bounds[s]), (strategy, s, float(np.min(ls[s] - bounds[s])))
            slack = min(slack, float(np.min(ls[s] - bounds[s])))
    assert slack < 0.05  # some trajectory comes close: the check can see an unsound bound


@pytest.mark.slow
@pytest.mark.parametrize("name,mode", TURNING)
def test_heading_bound_beats_the_speed_bound(name, mode):
    """The heading-aware bound is never below the plain speed bound and well above it on many states."""
    from reachjax.systems.base import speed_target_bound

    system = make_system(name, mode)
    x0 = system.sample_test_box(jax.random.PRNGKey(1), 500)
    s, dt = jnp.int32(400), np.float32(0.0025)
    new = np.asarray(jax.vmap(system.target_lower_bound, in_axes=(0, None, None))(x0, s, dt))
    rate = system.velocity * (1 if name == "dubins3d" else 2)
    dims = 6 if name == "multivehicle" else 2
    old = np.asarray(jax.vmap(lambda x: speed_target_bound(system.target(x), x[:dims], rate, s, dt))(x0))
    assert np.all(new >= old - 1e-6)
    assert np.mean(new > old + 0.1) > 0.2


@pytest.mark.slow
def test_multivehicle_pruning_and_tail_pool_keep_labels_bitwise():
    """The shipped multivehicle network on reference states: full rollouts, plain early exit and
    early exit with the heading-aware pruning and a pool halving at the tail give bitwise the same
    flags (and costs where integrated to the horizon); the pruning saves steps."""
    from reachjax.training.loading import load_value_model

    value = load_value_model(pretrained_path("multivehicle_avoid"))
    states = np.load(reference_path("multivehicle"))["states"][:48]
    settings = RolloutSettings(chunk_size=16)
    full, plain = _check_against_rollout(value, states, settings)
    size = ee._advance._cache_size()
    pruned = early_exit_rollout(value, states, settings, prune_unreachable=True, min_slots=2, values=False)
    assert ee._advance._cache_size() - size <= 3  # at most one compilation per pool size (16 is cached)
    np.testing.assert_array_equal(pruned.unsafe, full.unsafe)
    np.testing.assert_array_equal(pruned.costs[pruned.complete], full.costs[pruned.complete])
    assert 0 < full.unsafe.sum() < len(states)
    assert pruned.steps.sum() < 0.8 * plain.steps.sum()  # the heading bound retires safe trajectories early
    assert pruned.slot_steps < plain.slot_steps


@pytest.mark.slow
def test_a_slot_frozen_inside_a_block_retires_even_if_the_check_after_it_disagrees():
    """The block's own check and the check after it evaluate the prune bound in two compiled
    places; at its threshold they can round differently. A slot the block froze (decided) while
    the check after it said "undecided" used to stay in the pool for ever."""
    system = make_system("dubins3d", "avoid")
    model = ValueModel(system, hidden_features=16, num_hidden_layers=1)
    value = model.bind(model.init(jax.random.PRNGKey(3)))
    states = np.asarray(system.sample_test_box(jax.random.PRNGKey(4), 40))
    settings = RolloutSettings(dt=0.01, horizon=0.3, chunk_size=8)
    full = rollout(value, states, settings)
    calls = []

    def disagreeing(value, x, k, cost, worst, fresh, prune, times, dt, *, block_steps, **kwargs):
        x, k_out, cost, worst, done = ee._advance(value, x, k, cost, worst, fresh, prune, times, dt,
                                                  block_steps=block_steps, **kwargs)
        calls.append(1)
        assert len(calls) < 500, "the pool never emptied"
        return x, k_out, cost, worst, done & (k_out >= times.shape[0])  # decided slots said undecided

    out = early_exit_rollout(value, states, settings, block_steps=4, prune_unreachable=True, advance=disagreeing)
    np.testing.assert_array_equal(out.unsafe, full.unsafe)
    assert not out.complete.all()  # some slots were decided early, and they retired
