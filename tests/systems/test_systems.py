"""Systems: dynamics and targets at hand-computed points, Hamiltonians against sampled controls."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.systems import SYSTEMS, make_system, system_from_dict, system_to_dict, wrap_angle
from reachjax.systems.rocket_landing_nogo import box_signed_distance
from reachjax.value.base import ValueModel
from reachjax.value.normalisation import default_normalisation

ALL = [(name, mode) for name, cls in SYSTEMS.items() for mode in cls.modes]


def _inner_extremum(system, x, p, us, ds):
    """max_u min_d <p, f(x, u, d)> (avoid) or min_u max_d (reach), over sampled u, d."""
    f = jax.vmap(lambda u: jax.vmap(lambda d: p @ system.dynamics(x, u, d))(ds))(us)
    inner = f.min(axis=1).max() if system.mode == "avoid" else f.max(axis=1).min()
    return inner, jnp.abs(f).max()


@pytest.mark.parametrize("name,mode", ALL)
def test_hamiltonian_is_extremum_over_sampled_controls(name, mode):
    system = make_system(name, mode)
    xs = system.sample_test_box(jax.random.PRNGKey(1), 24)
    ps = jax.random.normal(jax.random.PRNGKey(2), (24, system.state_dim))
    num = 40000 if name.startswith("rocket") else 201
    us = jnp.asarray(system.control_samples(num), jnp.float32)
    ds = jnp.asarray(system.disturbance_samples(num), jnp.float32)
    ds = ds if ds.shape[1] else ds[:1]

    @jax.jit
    def check(x, p):
        best, scale = _inner_extremum(system, x, p, us, ds)
        u, d = system.optimal_control(x, p), system.optimal_disturbance(x, p)
        return system.hamiltonian(x, p), best, p @ system.dynamics(x, u, d), scale

    h, best, attained, scale = jax.lax.map(lambda xp: check(*xp), (xs, ps))
    # float32: tolerance relative to the size of the terms <p, f> that the extremum compares
    tol = 1e-5 * (np.asarray(scale) + 1e-6)
    assert np.all(np.abs(h - best) <= tol), np.max(np.abs(h - best) / tol)
    assert np.all(np.abs(attained - h) <= tol), np.max(np.abs(attained - h) / tol)


@pytest.mark.parametrize("name,mode", ALL)
def test_optimal_control_is_admissible(name, mode):
    system = make_system(name, mode)
    xs = system.sample_test_box(jax.random.PRNGKey(3), 64)
    ps = jax.random.normal(jax.random.PRNGKey(4), (64, system.state_dim)) * 10
    us = jax.jit(jax.vmap(system.optimal_control))(xs, ps)
    if name.startswith("rocket"):
        assert np.all(np.linalg.norm(us, axis=1) <= system.thrust_max * (1 + 1e-6))
    else:
        assert np.all(np.abs(us) <= system.omega_max * (1 + 1e-6))


def test_dubins_dynamics_and_target_by_hand():
    s = make_system("dubins3d", "avoid")
    x = jnp.array([0.3, -0.4, np.pi / 3])
    np.testing.assert_allclose(s.dynamics(x, jnp.array([0.7]), None),
                               [0.6 * 0.5, 0.6 * np.sqrt(3) / 2, 0.7], rtol=1e-6)
    np.testing.assert_allclose(s.target(x), 0.5 - 0.25, rtol=1e-6)
    p = jnp.array([1.0, 2.0, -3.0])
    np.testing.assert_allclose(s.hamiltonian(x, p), 0.6 * (0.5 + np.sqrt(3)) + 1.1 * 3, rtol=1e-6)
    np.testing.assert_allclose(s.optimal_control(x, p), [-1.1])
    r = make_system("dubins3d", "reach")
    np.testing.assert_allclose(r.hamiltonian(x, p), 0.6 * (0.5 + np.sqrt(3)) - 1.1 * 3, rtol=1e-6)
    np.testing.assert_allclose(r.optimal_control(x, p), [1.1])


def test_air3d_by_hand():
    s = make_system("air3d")
    x = jnp.array([0.5, 0.2, np.pi / 2])
    f = s.dynamics(x, jnp.array([1.0]), jnp.array([-2.0]))
    np.testing.assert_allclose(f, [-0.75 + 0.0 + 0.2, 0.75 - 0.5, -3.0], atol=1e-6)
    p = jnp.array([1.0, -1.0, 0.5])
    switch = 1.0 * 0.2 - (-1.0) * 0.5 - 0.5
    expected = 3 * abs(switch) - 3 * 0.5 + 0.75 * (0 - 1) * 1.0 + 0.75 * 1 * -1.0
    np.testing.assert_allclose(s.hamiltonian(x, p), expected, rtol=1e-6)


def test_multivehicle_target_is_min_over_all_pairs():
    s = make_system("multivehicle")
    x = jnp.array([0.0, 0.0, 1.0, 0.0, 1.0, 0.3, 0, 0, 0])  # pair (2, 3) is closest
    np.testing.assert_allclose(s.target(x), 0.3 - 0.25, rtol=1e-5)
    f = s.dynamics(x.at[6:].set(jnp.array([0.0, np.pi / 2, np.pi])), jnp.array([1.0, -1.0, 0.5]), None)
    np.testing.assert_allclose(f, [0.6, 0, 0, 0.6, -0.6, 0, 1.0, -1.0, 0.5], atol=1e-6)


def test_rocket_target_and_dynamics_by_hand():
    s = make_system("rocket_landing")
    # lam = max(|px| - 20, py - 20)
    np.testing.assert_allclose(s.target(jnp.array([50.0, 10.0, 0, 0, 0, 0])), 30 / 150, rtol=1e-6)
    np.testing.assert_allclose(s.target(jnp.array([5.0, 10.0, 0, 0, 0, 0])), -10 / 10, rtol=1e-6)
    x = jnp.array([0.0, 50.0, np.pi / 2, 3.0, -4.0, 0.5])
    f = s.dynamics(x, jnp.array([100.0, 50.0]), None)
    np.testing.assert_allclose(f, [3.0, -4.0, 0.5, -50.0, 100 - 9.81, 30.0], atol=1e-4)
    # DeepReach's rocket network takes one constant extra input (the default normalisation's, not the system's)
    assert ValueModel(s).in_features == 8 and ValueModel(make_system("rocket_landing_nogo")).in_features == 7


def test_nogo_wall_signed_distance_and_finite_gradient():
    s = make_system("rocket_landing_nogo")
    np.testing.assert_allclose(box_signed_distance(jnp.array([-35.0, 50.0]), (-30, 0), (-20, 100)), 5.0)
    np.testing.assert_allclose(box_signed_distance(jnp.array([-25.0, 50.0]), (-30, 0), (-20, 100)), -5.0)
    np.testing.assert_allclose(box_signed_distance(jnp.array([-17.0, 104.0]), (-30, 0), (-20, 100)), 5.0)
    np.testing.assert_allclose(s.avoid_set(jnp.array([0.0, 3.0, 0, 0, 0, 0])), 3.0)  # ground closest
    inside = jnp.array([[-25.0, 50.0], [-29.0, 1.0], [-21.0, 99.0]])
    for p in inside:
        x = jnp.zeros(6).at[:2].set(p)
        assert np.all(np.isfinite(jax.grad(s.avoid_set)(x)))
        assert np.all(np.isfinite(jax.grad(s.boundary_value)(x)))


def test_angle_wrap_is_floor_mod():
    a = jnp.array([-np.pi, np.pi, 3 * np.pi, -3 * np.pi - 0.1, 0.5, 7.0], jnp.float64
                  if jax.config.jax_enable_x64 else jnp.float32)
    expected = np.mod(np.asarray(a) + np.pi, 2 * np.pi) - np.pi
    np.testing.assert_allclose(wrap_angle(a), expected, atol=1e-6)
    assert float(wrap_angle(jnp.float32(np.pi))) < np.pi  # range [-pi, pi)
    s = make_system("multivehicle")
    x = s.wrap(jnp.array([5.0] * 6 + [4.0, -4.0, 10.0]))
    np.testing.assert_allclose(x[:6], 5.0)  # positions untouched
    assert np.all((x[6:] >= -np.pi) & (x[6:] < np.pi))


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_systems_hash_by_value_and_roundtrip(name):
    a, b = make_system(name), make_system(name)
    assert a == b and hash(a) == hash(b) and a is not b
    assert jax.tree_util.tree_leaves(a) == []
    assert system_from_dict(system_to_dict(a)) == a


def test_sampling_stays_in_test_box():
    for name in SYSTEMS:
        s = make_system(name)
        x = np.asarray(s.sample_test_box(jax.random.PRNGKey(0), 1000))
        lo, hi = np.array(s.state_test_range).T
        assert np.all(x >= lo - 1e-5) and np.all(x <= hi + 1e-5)


def test_bad_system_arguments():
    with pytest.raises(ValueError, match="unknown system 'cartpole'"):
        make_system("cartpole")
    with pytest.raises(ValueError, match="mode"):
        make_system("multivehicle", "reach")
    with pytest.raises(ValueError, match="t_max"):
        make_system("dubins3d", t_max=-1.0)


@pytest.mark.parametrize("alpha", [0.0, -1.2, float("nan"), float("inf")])
def test_angle_alpha_factor_must_be_positive_and_finite(alpha):
    for name in ("dubins3d", "multivehicle", "rocket_landing"):
        with pytest.raises(ValueError, match="angle_alpha_factor must be a positive finite number"):
            default_normalisation(make_system(name), angle_alpha_factor=alpha)
    with pytest.raises(ValueError, match="t_max must be a positive finite"):
        make_system("dubins3d", t_max=float("inf"))
