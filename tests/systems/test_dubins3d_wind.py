"""The Dubins car in a bounded wind (``dubins3d_wind``), and the grid game's disturbance.

The grid solves are coarse (25^3, one output time) so that each compiles and solves in seconds.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.grid import solve as G
from reachjax.systems import Air3D, Dubins3DWind, check_system, make_system, system_from_dict, system_to_dict
from reachjax.systems.base import speed_target_bound


def test_dynamics_shapes_and_values_by_hand():
    s = make_system("dubins3d_wind")
    assert isinstance(s, Dubins3DWind) and s.mode == "avoid" and s.disturbance_dim == 2
    x = jnp.array([0.3, -0.4, np.pi / 2])
    assert s.drift(x).shape == (3,) and s.control_matrix(x).shape == (3, 1) and s.disturbance_matrix(x).shape == (3, 2)
    f = s.dynamics(x, jnp.array([0.5]), jnp.array([0.1, -0.05]))
    np.testing.assert_allclose(f, [0.1, 0.6 - 0.05, 0.5], atol=1e-6)
    assert s.disturbance_bounds == ((-0.15, -0.15), (0.15, 0.15))
    # the wind blows the car toward the disc: d* = -wind sign(p_xy), and it lowers H by wind * |p_xy|_1
    p = jnp.array([0.7, -0.2, 0.3])
    np.testing.assert_allclose(s.optimal_disturbance(x, p), [-0.15, 0.15])
    calm = dataclasses.replace(s, wind=0.0)
    np.testing.assert_allclose(calm.hamiltonian(x, p) - s.hamiltonian(x, p), 0.15 * 0.9, rtol=1e-5)
    assert system_from_dict(system_to_dict(s)) == s
    assert float(s.target(jnp.array([0.25, 0.0, 1.0]))) == pytest.approx(0.0, abs=1e-6)


def test_check_system_passes_and_a_negative_wind_is_refused():
    for system in (make_system("dubins3d_wind"), make_system("air3d")):
        assert check_system(system, num_states=64, num_inputs=16).largest <= 1e-4
    with pytest.raises(ValueError, match="wind must be a finite speed >= 0"):
        Dubins3DWind(wind=-0.1)


def test_target_lower_bound_holds_for_any_inputs_and_needs_the_wind():
    """Euler trajectories under random box inputs (corners included) never beat the bound; the
    bound without the wind's speed is beaten by the car driving downwind into the disc."""
    s = make_system("dubins3d_wind")
    steps, dt, n = 40, np.float32(0.01), 512
    x0 = s.sample_test_box(jax.random.PRNGKey(0), n)
    us = jnp.asarray(s.control_samples(9), jnp.float32)
    ds = jnp.asarray(s.disturbance_samples(16), jnp.float32)  # the 4 corners first
    iu = jax.random.randint(jax.random.PRNGKey(1), (steps, n), 0, len(us))
    idn = jax.random.randint(jax.random.PRNGKey(2), (steps, n), 0, len(ds))

    def step(x, idx):
        x = jax.vmap(lambda xx, u, d: s.wrap(xx + dt * s.dynamics(xx, u, d)))(x, us[idx[0]], ds[idx[1]])
        return x, jax.vmap(s.target)(x)

    ls = np.asarray(jax.lax.scan(step, x0, (iu, idn))[1])
    for k in (1, 10, steps):
        bound = jax.vmap(s.target_lower_bound, in_axes=(0, None, None))(x0, jnp.int32(k), dt)
        assert np.all(ls[:k].min(axis=0) >= np.asarray(bound))
    # heading straight at the origin with the wind at (-wind, -wind) from (0.7, 0.7): speed v + sqrt(2) wind
    x = jnp.array([0.7, 0.7, -3 * np.pi / 4], jnp.float32)
    d = jnp.array([-s.wind, -s.wind], jnp.float32)
    for _ in range(steps):
        x = x + dt * s.dynamics(x, jnp.zeros(1), d)
    reached = float(s.target(x))
    assert reached >= float(s.target_lower_bound(jnp.array([0.7, 0.7, -3 * np.pi / 4]), jnp.int32(steps), dt))
    airspeed_only = speed_target_bound(s.target(jnp.array([0.7, 0.7, 0.0])), jnp.array([0.7, 0.7]), s.velocity,
                                       jnp.int32(steps), dt)
    assert reached < float(airspeed_only)


@dataclasses.dataclass(frozen=True)
class _Air3DStraightPursuer(Air3D):
    """Air3D with the pursuer's turn rate fixed at 0 (no disturbance)."""

    @property
    def disturbance_bounds(self):
        return (0.0,), (0.0,)

    def disturbance_samples(self, num, seed=0):
        return np.zeros((num, 1))


@pytest.mark.slow
@pytest.mark.parametrize("disturbed,calm", [(Dubins3DWind(), Dubins3DWind(wind=0.0)),
                                            (Air3D(), _Air3DStraightPursuer())], ids=["dubins3d_wind", "air3d"])
def test_the_grid_disturbance_plays_adversarially(disturbed, calm):
    """With the disturbance the grid value is nowhere larger (up to the solver's error) and the BRT
    grows: the solver's disturbance plays against the control."""
    gt, gt_calm = (G.solve_ground_truth(s, 25, accuracy="medium") for s in (disturbed, calm))
    assert gt.brt_fraction > gt_calm.brt_fraction * 1.15, (gt.brt_fraction, gt_calm.brt_fraction)
    assert np.all(gt.values <= gt_calm.values + 0.02)
    assert np.mean(gt.values < gt_calm.values - 0.02) > 0.05
