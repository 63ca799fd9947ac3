"""``reachjax.grid.value``: the grid tube as a certifiable value function."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.grid import solve as G
from reachjax.grid import value as GV
from reachjax.systems import make_system

TUBE_TIMES = (0.02, 0.25, 0.5, 1.0)


@pytest.fixture(scope="module")
def avoid_tube():
    system = make_system("dubins3d", "avoid")
    states, values = G.solve_tube(system, 31, TUBE_TIMES)
    return system, states, values


@pytest.fixture(scope="module")
def avoid_gt31(avoid_tube):
    system, states, values = avoid_tube
    return G.GroundTruth(states=states, values=values[-1], system=system)


@pytest.fixture(scope="module")
def grid_vf():
    """The 31^3 dubins3d avoid tube at 21 times-to-go as a ``ValueFunction`` (values in its params)."""
    return GV.grid_value_function(make_system("dubins3d", "avoid"), 31, time_step=0.05)


def test_interpolant_lattice_is_the_solver_grid_and_exact_on_affine_data():
    system = make_system("dubins3d", "avoid")
    shape = (7, 9, 8)
    interp = GV.GridInterpolant.for_system(system, shape, [0.0, 0.4, 1.0])
    states = G.grid_states(system, shape)  # hj's grid: the angle dim has no endpoint
    for i, n in enumerate(shape):
        coords = np.unique(states[..., i])
        np.testing.assert_allclose(coords, interp.lower[i] + interp.spacing[i] * np.arange(n), atol=1e-6)
    assert interp.periodic == (False, False, True)
    # multilinear interpolation reproduces data affine in (t, x, y) exactly anywhere in the box
    times = np.asarray(interp.times)
    values = (0.3 + 2.0 * times[:, None, None, None] - 0.5 * states[None, ..., 0] + 1.5 * states[None, ..., 1])
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (256, 3)).astype(np.float32) * np.float32([1, 1, np.pi])
    t = rng.uniform(0, 1, 256).astype(np.float32)
    got = jax.jit(jax.vmap(interp, in_axes=(None, 0, 0)))(jnp.asarray(values, jnp.float32), t, x)
    np.testing.assert_allclose(got, 0.3 + 2.0 * t - 0.5 * x[:, 0] + 1.5 * x[:, 1], atol=2e-6)
    # clamped outside the box and beyond the last time
    far = jnp.asarray([[3.0, -2.0, 0.1]], jnp.float32)
    np.testing.assert_allclose(jax.vmap(interp, in_axes=(None, None, 0))(jnp.asarray(values), 2.0, far),
                               [0.3 + 2.0 - 0.5 * 1.0 + 1.5 * -1.0], atol=2e-6)
    with pytest.raises(ValueError, match="starting at 0"):
        GV.GridInterpolant.for_system(system, shape, [0.1, 1.0])


def test_grid_value_function_reproduces_solve_tube_at_nodes_and_solved_times(grid_vf):
    vf = grid_vf
    params = vf.params
    system = vf.system
    assert params.dtype == jnp.float32 and params.shape == (21, 31, 31, 31)
    assert vf.fn.times[0] == 0.0 and vf.fn.times[-1] == system.t_max
    np.testing.assert_allclose(np.diff(vf.fn.times), 0.05, rtol=1e-9)
    states, values = G.solve_tube(system, 31, vf.fn.times)  # an independent solve on the same times
    np.testing.assert_array_equal(np.asarray(params), values)
    flat = jnp.asarray(states.reshape(-1, 3), jnp.float32)
    at = jax.jit(jax.vmap(lambda v, t, x: v.value(t, x), in_axes=(None, None, 0)))
    for k in (0, 1, 10, 20):
        got = np.asarray(at(vf, np.float32(vf.fn.times[k]), flat)).reshape(values.shape[1:])
        np.testing.assert_allclose(got, values[k], rtol=0, atol=2e-6)
    # halfway between two solved times: the mean of the two slices (linear in t)
    mid = np.asarray(at(vf, np.float32(0.125), flat)).reshape(values.shape[1:])
    np.testing.assert_allclose(mid, 0.5 * (values[2] + values[3]), atol=2e-6)


def test_grid_value_function_is_periodic_in_the_heading_and_differentiable(grid_vf):
    vf = grid_vf
    x = np.asarray(vf.system.sample_test_box(jax.random.PRNGKey(4), 512))
    value_and_grad = jax.jit(jax.vmap(lambda v, t, x: v.value_and_grad(t, x), in_axes=(None, None, 0)))
    v, g = value_and_grad(vf, 0.63, jnp.asarray(x))
    for shift in (2 * np.pi, -2 * np.pi):
        vs, gs = value_and_grad(vf, 0.63, jnp.asarray(x + np.float32([0, 0, shift])))
        np.testing.assert_allclose(vs, v, atol=1e-5)
        np.testing.assert_allclose(gs, g, atol=2e-4)
    # continuous across the seam theta = pi ~ -pi (the cell between the last node and the first)
    seam = np.stack([x[:, 0], x[:, 1], np.full(len(x), np.pi - 1e-4, np.float32)], -1)
    across = seam * np.float32([1, 1, -1])
    np.testing.assert_allclose(value_and_grad(vf, 0.63, jnp.asarray(seam))[0],
                               value_and_grad(vf, 0.63, jnp.asarray(across))[0], atol=1e-3)
    # the gradient is that of the multilinear interpolant (central differences inside a cell)
    h = 1e-3
    for i in range(3):
        e = np.zeros(3, np.float32)
        e[i] = h
        fd = (value_and_grad(vf, 0.63, jnp.asarray(x + e))[0] - value_and_grad(vf, 0.63, jnp.asarray(x - e))[0])
        close = np.abs(np.asarray(fd) / (2 * h) - np.asarray(g[:, i])) < 2e-2
        assert close.mean() > 0.97, (i, close.mean())  # pairs straddling a cell face differ
    # an equal system gives an equal (equally hashed) value function: compiled code is reused
    again = GV.tube_value_function(make_system("dubins3d", "avoid"), np.asarray(vf.params), vf.fn.times)
    same, ours = jax.tree.structure(again), jax.tree.structure(vf)
    assert same == ours and hash(same) == hash(ours) and again.fingerprint() == vf.fingerprint()
    before = value_and_grad._cache_size()
    value_and_grad(jax.tree.map(lambda a: a * 1.0, again), 0.63, jnp.asarray(x))
    assert value_and_grad._cache_size() == before, "new values recompiled: params must not be baked in"


def test_verify_certifies_the_grid_tube(grid_vf, avoid_gt31):
    """The grid's own tube under its own policy: the learned volume is the grid's safe set and
    rollouts from it stay safe (measured: 4 violations of 3000 at V >= 0, all at V < 0.055;
    the time-reversed tube gives 77, x and y swapped 178, a half-cell heading shift 16, the
    reach game's tube a volume of 0.80)."""
    import reachjax as rj

    vf = grid_vf
    settings = rj.VerifySettings(n=3000, epsilon=0.01, beta=1e-6, volume_samples=50_000, iterative_rounds=0)
    results = rj.verify(vf, settings, rollout_settings=rj.RolloutSettings(dt=0.0025),
                        progress=False, return_samples=True)
    safe_fraction = 1.0 - avoid_gt31.brt_fraction
    volume = results.learned_volume
    assert abs(volume.estimate - safe_fraction) < 0.005, (volume, safe_fraction)
    assert results.learned_set.k <= 9, results.learned_set
    values, violations = results.samples["values"], results.samples["violations"]
    assert not np.any(violations[values >= 0.1]), values[violations]
    cert = results.certificate
    assert cert.certified and abs(cert.volume.estimate - safe_fraction) < 0.01, cert
