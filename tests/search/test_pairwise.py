"""Pairwise proofs of unsafety for the multi-vehicle tube: relative coordinates, the pair system, proofs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reachjax as rj
from reachjax.search.pairwise import (
    check_horizon,
    check_proofs,
    euler_allowance,
    nearest_the_margin,
    open_loop_escape,
    pair_states,
    proven_unsafe_volume,
    proven_unsafe_volumes,
    refined_resolution,
    solve_pairwise_brt,
)
from reachjax.simulate.rollouts import RolloutSettings
from reachjax.systems import DubinsPair, check_system
from reachjax.zoo import pretrained_path

MV = rj.make_system("multivehicle")
PAIR = DubinsPair.of(MV)


def _states(n, seed=0):
    return np.asarray(MV.sample_test_box(jax.random.PRNGKey(seed), n))


def test_relative_coordinates_keep_distances_and_headings():
    x = _states(64)
    rel = np.asarray(pair_states(x))
    pos = x[:, :6].reshape(-1, 3, 2)
    for index, (i, j) in enumerate(((0, 1), (0, 2), (1, 2))):
        assert np.allclose(np.hypot(rel[:, index, 0], rel[:, index, 1]),
                           np.linalg.norm(pos[:, j] - pos[:, i], axis=1), atol=1e-5)
        dpsi = np.angle(np.exp(1j * (x[:, 6 + j] - x[:, 6 + i] - rel[:, index, 2])))
        assert np.allclose(dpsi, 0, atol=1e-5)


def test_the_pair_dynamics_are_the_time_derivative_of_the_relative_coordinates():
    """d/dt pair_states(x(t)) under the 9D dynamics equals DubinsPair.dynamics with (w_i, w_j)."""
    x = jnp.asarray(_states(32, seed=1))
    u = jax.random.uniform(jax.random.PRNGKey(2), (32, 3), minval=-MV.omega_max, maxval=MV.omega_max)
    xdot = jax.vmap(lambda s, c: MV.dynamics(s, c, jnp.zeros((0,))))(x, u)
    _, rel_dot = jax.jvp(lambda s: pair_states(s), (x,), (xdot,))
    rel = pair_states(x)
    for index, (i, j) in enumerate(((0, 1), (0, 2), (1, 2))):
        expected = jax.vmap(PAIR.dynamics)(rel[:, index], jnp.stack([u[:, i], u[:, j]], 1),
                                           jnp.zeros((32, 0)))
        assert np.allclose(rel_dot[:, index], expected, atol=1e-4)


def test_the_pair_system_is_consistent_and_cooperative():
    check_system(PAIR)
    air = rj.make_system("air3d", velocity=PAIR.velocity, omega_max=PAIR.omega_max)
    x, p = jnp.array([0.3, -0.2, 0.7]), jnp.array([0.5, -1.0, 0.8])
    # the pursuer of Air3D now helps: H gains 2 w |p_psi| over the adversarial game
    assert float(PAIR.hamiltonian(x, p) - air.hamiltonian(x, p)) == pytest.approx(2 * PAIR.omega_max * 0.8, 1e-5)
    with pytest.raises(ValueError, match="extent"):
        DubinsPair(extent=1.0)


@pytest.fixture(scope="module")
def brt():
    # the smoke preset's pair grid and its two refinements (31 x 31 x 24, 46 x 46 x 36); the
    # margin is for rollouts at dt = 0.01 (100 steps: quick rollouts in the tests)
    return solve_pairwise_brt(MV, (21, 21, 16), time_step=0.1, dt=0.01)


def test_refined_grids_have_exactly_the_refinement_ratio_in_every_dimension():
    assert refined_resolution(PAIR, (61, 61, 48), 1.5) == (91, 91, 72)
    assert refined_resolution(PAIR, (61, 61, 48), 2.25) == (136, 136, 108)
    from reachjax.grid.value import GridInterpolant

    h = [GridInterpolant.for_system(PAIR, g, [0, 1]).spacing for g in ((61, 61, 48), (91, 91, 72), (136, 136, 108))]
    assert np.allclose(np.array(h[0]) / np.array(h[1]), 1.5) and np.allclose(np.array(h[1]) / np.array(h[2]), 1.5)
    with pytest.raises(ValueError, match="not a whole number"):
        refined_resolution(PAIR, (60, 60, 48), 1.5)


def test_the_margin_is_the_measured_order_factor_times_the_grid_error_plus_the_euler_allowance(brt):
    d = brt.margin_detail
    e01, e12 = d["grid_errors"]
    assert d["resolutions"] == [[21, 21, 16], [31, 31, 24], [46, 46, 36]]
    assert e01 > e12 > 0 and d["nodes_compared_each"][0] > 100
    order = np.log(e01 / e12) / np.log(1.5)
    assert d["observed_order"] == pytest.approx(order, rel=1e-12) and 0 < order
    used = min(order, 1.0)
    factor = 1.5 ** used / (1.5 ** used - 1)
    assert d["grid_error_factor"] == pytest.approx(factor, rel=1e-12) and factor >= 3.0  # 3 = r / (r - 1)
    assert d["euler_allowance"] == pytest.approx(0.6 * 0.01 * (1 + 1.1 * 1.0), rel=1e-12) and d["dt"] == 0.01
    assert brt.margin == pytest.approx(factor * e01 + d["euler_allowance"], rel=1e-12)
    # measured on the proven side too, where the proofs are made (no larger than over the band)
    assert 0 < d["grid_errors_proven_side"][0] <= e01 and d["horizon"] == brt.t_max == MV.t_max
    far = np.zeros((1, 9), np.float32)
    far[0, :6] = [-0.9, -0.9, 0.9, -0.9, 0.0, 0.9]
    assert not brt.proven_unsafe(far)[0]  # cars far apart
    touching = far.copy()
    touching[0, 2:4] = [-0.9 + 0.05, -0.9]  # cars 0 and 1 overlap already: certified, and trivial
    assert brt.proven_unsafe(touching)[0] and brt.trivial(touching)[0] and not brt.trivial(far)[0]


def _exact_and_euler(p0, th0, u, dt, sub=8):
    """Two cars under per-step held turn rates u (K, 2): the Euler steps (as the rollout) and
    the exact arcs sampled ``sub`` times per step (float64); returns (euler positions at the
    steps, exact positions at the steps, min Euler-step distance, min exact distance)."""
    v = MV.velocity
    pe, te, px, tx = p0.copy(), th0.copy(), p0.copy(), th0.copy()
    euler, exact = [pe.copy()], [px.copy()]
    d_euler, d_exact = [np.linalg.norm(pe[0] - pe[1])], [np.linalg.norm(px[0] - px[1])]
    for uk in u:
        pe = pe + dt * v * np.stack([np.cos(te), np.sin(te)], -1)
        te = te + dt * uk
        for s in range(1, sub + 1):
            tau = dt * s / sub
            arc = np.where(uk != 0, 1.0, 0.0)
            safe = np.where(uk != 0, uk, 1.0)
            dx = arc * v * (np.sin(tx + uk * tau) - np.sin(tx)) / safe + (1 - arc) * v * tau * np.cos(tx)
            dy = -arc * v * (np.cos(tx + uk * tau) - np.cos(tx)) / safe + (1 - arc) * v * tau * np.sin(tx)
            q = px + np.stack([dx, dy], -1)
            d_exact.append(np.linalg.norm(q[0] - q[1]))
        px, tx = q, tx + dt * uk
        euler.append(pe.copy())
        exact.append(px.copy())
        d_euler.append(np.linalg.norm(pe[0] - pe[1]))
    return np.array(euler), np.array(exact), min(d_euler), min(d_exact)


def test_the_euler_allowance_covers_euler_steps_against_exact_paths_and_its_per_car_part_is_tight():
    dt, steps = 0.01, 100  # T = 1 (a coarser dt than the rollouts' keeps the test fast; the bound scales with dt)
    w, v = MV.omega_max, MV.velocity
    allowance = euler_allowance(MV, dt)
    assert allowance == pytest.approx(v * dt * (1 + w * MV.t_max))
    rng = np.random.default_rng(0)
    worst_gap = 0.0
    for case in range(40):
        p0 = rng.uniform(-0.6, 0.6, (2, 2))
        th0 = rng.uniform(-np.pi, np.pi, 2)
        u = (np.full((steps, 2), w) * np.array([1, -1]) if case % 4 == 0
             else w * np.sign(rng.standard_normal((steps, 2))))
        euler, exact, d_euler, d_exact = _exact_and_euler(p0, th0, u, dt)
        per_car = np.max(np.linalg.norm(euler - exact, axis=-1))
        assert per_car <= v * w * MV.t_max * dt / 2 * (1 + 1e-9)
        if case % 4 == 0:   # a constant full turn: the per-car bound is nearly reached (sin(wT/2) / (wT/2))
            assert per_car >= 0.9 * v * w * MV.t_max * dt / 2
        worst_gap = max(worst_gap, d_euler - d_exact)
    assert worst_gap <= allowance


def test_trivial_and_dynamic_counts_add_up_in_every_volume(brt):
    box_value = rj.ValueFunction(MV, lambda t, x: jnp.ones(()), takes_params=False, name="one")
    report = proven_unsafe_volumes(brt, {"box": (box_value, 0.0)}, num=8192, seed=3)["box"]
    assert report["box"]["count"] == report["box_trivial"]["count"] + report["box_dynamic"]["count"] > 0
    assert report["of_set"]["count"] == report["of_set_trivial"]["count"] + report["of_set_dynamic"]["count"]
    assert report["box_trivial"]["count"] > 0 and report["box_dynamic"]["count"] >= 0
    # the set {l >= 0} excludes every state already in collision: nothing trivial left in it
    free = rj.ValueFunction(MV, lambda t, x: MV.target(x), takes_params=False, name="l")
    report = proven_unsafe_volumes(brt, {"free": (free, 1e-6)}, num=8192, seed=3)["free"]
    assert report["box_trivial"]["count"] == 0 and report["box"]["count"] == report["box_dynamic"]["count"]
    examples = np.asarray(report["examples"]["states"])
    assert not len(examples) or not brt.trivial(examples).any()


def test_the_pair_tube_is_used_only_at_its_own_horizon(brt):
    check_horizon(brt, 1.0, 0.01)
    check_horizon(brt, 1.0, 0.0025)      # a finer step than the margin's is covered
    with pytest.raises(ValueError, match=r"horizon 0\.5 must equal the pair tube's t_max 1\.0"):
        check_horizon(brt, 0.5)
    with pytest.raises(ValueError, match="exceeds the dt"):
        check_horizon(brt, 1.0, 0.02)
    straight = rj.ValueFunction(MV, lambda t, x: MV.target(x), takes_params=False, name="l")
    with pytest.raises(ValueError, match="t_max"):
        check_proofs(brt, straight, _states(4), RolloutSettings(dt=0.01, horizon=0.5))
    short = rj.make_system("multivehicle", t_max=0.5)
    other = rj.ValueFunction(short, lambda t, x: short.target(x), takes_params=False, name="l")
    with pytest.raises(ValueError, match="t_max"):
        proven_unsafe_volumes(brt, {"s": (other, 0.0)}, num=8)


def test_the_open_loop_search_finds_escapes_where_they_exist_and_none_in_a_collision():
    far = np.zeros((3, 9), np.float32)
    far[0, :6] = [-0.5, 0.0, 0.5, 0.0, 0.0, 0.9]               # 0 and 1 apart, back to back
    far[0, 6:8] = [np.pi, 0.0]
    far[1, :6] = [-0.05, 0.0, 0.05, 0.0, 0.0, 0.9]             # 0 and 1 overlap at t = 0
    far[2, :6] = [-0.45, 0.0, 0.45, 0.0, 0.0, 0.9]             # head on, 0.9 apart
    far[2, 6:8] = [0.0, np.pi]
    pairs = np.array([[0, 1]] * 3)
    best = open_loop_escape(MV, far, pairs, 0.01, 100, steps=40)
    zero = open_loop_escape(MV, far, pairs, 0.01, 100, steps=0, starts=1)   # no turn at all
    assert best[0] > 0.5 and best[1] <= -0.15
    assert zero[2] < 0 and best[2] > zero[2] + 0.05                       # turning helps head on


def _approaching(n, seed=0):
    """Cars 0 and 1 0.251-0.3 apart (R = 0.25) and heading at each other, car 2 far away."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(-np.pi, np.pi, n)
    d = rng.uniform(0.251, 0.3, n)
    x = np.zeros((n, 9), np.float32)
    x[:, 0:2] = rng.uniform(-0.3, 0.3, (n, 2))
    x[:, 2] = x[:, 0] + d * np.cos(a)
    x[:, 3] = x[:, 1] + d * np.sin(a)
    x[:, 4:6] = [0.95, 0.95]
    x[:, 6] = a + rng.normal(0, 0.05, n)
    x[:, 7] = a + np.pi + rng.normal(0, 0.05, n)
    x[:, 8] = 0.0
    return np.asarray(MV.wrap(jnp.asarray(x)))


@pytest.mark.slow
def test_proofs_are_checked_on_dynamic_states_nearest_the_margin(brt):
    x = np.concatenate([_approaching(512), _states(512, seed=7)])
    sample = nearest_the_margin(brt, x, 8)
    assert len(sample) and not brt.trivial(sample).any() and brt.proven_unsafe(sample).all()
    depth = np.nanmin(brt.pair_values(sample), axis=1)
    assert np.all(np.diff(depth) <= 0) and depth[0] <= -brt.margin
    others = x[brt.proven_unsafe(x) & ~brt.trivial(x)]
    assert depth[0] >= np.nanmin(brt.pair_values(others), axis=1).max() - 1e-7
    straight = rj.ValueFunction(MV, lambda t, x: MV.target(x), takes_params=False, name="l")
    checked = check_proofs(brt, straight, sample, RolloutSettings(dt=0.01), search_steps=20)
    assert checked["checked"] == checked["dynamic"] == len(sample) and checked["trivial"] == 0
    assert checked["fine_resolution"] == list(brt.fine_values.shape[1:]) == [46, 46, 36]
    for name in ("learned_policy", "evasive_pair", "evasive_fine_pair", "open_loop"):
        assert checked[f"{name}_unsafe"] == checked[f"{name}_unsafe_dynamic"] == len(sample)
        assert checked[f"largest_{name}_cost"] <= 0


@pytest.mark.slow
def test_proven_unsafe_states_violate_under_the_learned_and_the_most_evasive_policy(brt):
    policy = rj.load_value_model(pretrained_path("multivehicle_avoid"))
    x = _states(8192, seed=5)
    proven = brt.proven_unsafe(x)
    trivial = brt.trivial(x)
    assert 0.005 < proven.mean() < 0.3
    assert (proven & trivial).sum() > 0.5 * proven.sum()  # most certified box states collide at t = 0 already
    dynamic = nearest_the_margin(brt, _approaching(2048, seed=5), 48)
    assert len(dynamic) == 48
    sample = np.concatenate([dynamic, x[proven & trivial][:16]])
    checked = check_proofs(brt, policy, sample)
    assert checked["checked"] == len(sample) and checked["trivial"] == 16 and checked["dynamic"] == 48
    assert checked["learned_policy_unsafe"] == len(sample) and checked["evasive_pair_unsafe"] == len(sample)
    assert checked["evasive_fine_pair_unsafe"] == checked["open_loop_unsafe"] == len(sample)
    report = proven_unsafe_volume(brt, policy, num=20_000)
    box, of_set = report["box"], report["of_set"]
    assert box["low"] <= box["estimate"] <= box["high"] and of_set["total"] > 15_000
    assert box["count"] == of_set["count"]  # both count the set's samples that are proven unsafe
    assert len(report["examples"]["states"]) == min(5, box["count"])
    # several sets on one draw: each report as the single-set call gives it
    both = proven_unsafe_volumes(brt, {"learned": (policy, 0.0), "tighter": (policy, 0.05)}, num=20_000)
    assert both["learned"] == report
    assert both["tighter"] == proven_unsafe_volume(brt, policy, level=0.05, num=20_000)
    assert both["tighter"]["of_set"]["total"] < of_set["total"]


def test_a_pairwise_brt_file_reads_back(tmp_path):
    from reachjax.search.pairwise import PairwiseBRT, load_pairwise_brt, save_pairwise_brt

    system = rj.make_system("multivehicle", "avoid")
    brt = PairwiseBRT(system=system, pair=DubinsPair.of(system), values=np.arange(2 * 5 * 5 * 5, dtype=np.float32)
                      .reshape(2, 5, 5, 5), times=np.array([0.0, 1.0]), margin=0.01, margin_detail={"grid": 0.01},
                      solve_seconds=1.5)
    back = load_pairwise_brt(save_pairwise_brt(brt, tmp_path / "brt.npz"))
    np.testing.assert_array_equal(back.values, brt.values)
    np.testing.assert_array_equal(back.times, brt.times)
    assert (back.system, back.margin, back.margin_detail, back.solve_seconds) == (system, 0.01, {"grid": 0.01}, 1.5)
