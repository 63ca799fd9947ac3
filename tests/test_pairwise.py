"""Pairwise proofs of unsafety for the multi-vehicle tube: relative coordinates, the pair system, proofs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reachjax as rj
from reachjax.pairwise import check_proofs, pair_states, proven_unsafe_volume, proven_unsafe_volumes, solve_pairwise_brt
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
    return solve_pairwise_brt(MV, (25, 25, 20), check_resolution=(37, 37, 30), time_step=0.1)


def test_the_margin_covers_the_measured_grid_error_and_the_euler_allowance(brt):
    d = brt.margin_detail
    assert d["grid_error"] > 0 and d["nodes_compared"] > 100
    assert brt.margin == pytest.approx(2 * d["grid_error"] + 2 * 0.6 * 0.0025 * (1 + 2 * 1.1 * 1.0))
    far = np.zeros((1, 9), np.float32)
    far[0, :6] = [-0.9, -0.9, 0.9, -0.9, 0.0, 0.9]
    assert not brt.proven_unsafe(far)[0]  # cars far apart
    touching = far.copy()
    touching[0, 2:4] = [-0.9 + 0.05, -0.9]  # cars 0 and 1 overlap already
    assert brt.proven_unsafe(touching)[0]


@pytest.mark.slow
def test_proven_unsafe_states_violate_under_the_learned_and_the_most_evasive_policy(brt):
    policy = rj.load_value_model(pretrained_path("multivehicle_avoid"))
    x = _states(8192, seed=5)
    proven = brt.proven_unsafe(x)
    assert 0.02 < proven.mean() < 0.3
    not_yet = proven & (np.asarray(jax.vmap(MV.target)(x)) > 0)  # no collision at t = 0 yet
    sample = np.concatenate([x[not_yet][:48], x[proven & ~not_yet][:16]])
    assert not_yet.sum() >= 48  # most proofs concern cars not yet in collision
    checked = check_proofs(brt, policy, sample)
    assert checked["checked"] == len(sample)
    assert checked["learned_policy_unsafe"] == len(sample) and checked["evasive_pair_unsafe"] == len(sample)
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
    from reachjax.pairwise import PairwiseBRT, load_pairwise_brt, save_pairwise_brt

    system = rj.make_system("multivehicle", "avoid")
    brt = PairwiseBRT(system=system, pair=DubinsPair.of(system), values=np.arange(2 * 5 * 5 * 5, dtype=np.float32)
                      .reshape(2, 5, 5, 5), times=np.array([0.0, 1.0]), margin=0.01, margin_detail={"grid": 0.01},
                      solve_seconds=1.5)
    back = load_pairwise_brt(save_pairwise_brt(brt, tmp_path / "brt.npz"))
    np.testing.assert_array_equal(back.values, brt.values)
    np.testing.assert_array_equal(back.times, brt.times)
    assert (back.system, back.margin, back.margin_detail, back.solve_seconds) == (system, 0.01, {"grid": 0.01}, 1.5)
