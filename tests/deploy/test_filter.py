"""The safety filter (``reachjax.deploy.filter``): input box, pass-through, switching, the box QP
against a brute-force grid, and its settings."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.certificates.results import Certificate, Volume
from reachjax.deploy import (
    SafetyFilter,
    box_qp,
)
from reachjax.systems import make_system
from reachjax.value.base import ValueFunction, ValueModel

SYSTEM = make_system("multivehicle")


def _certificate(level=0.1) -> Certificate:
    return Certificate("fixed_sequence", True, level, 3, 20_000, 1e-2, 1e-6, Volume.of(10, 100))


@pytest.fixture(scope="module")
def siren():
    """A small random SIREN on multivehicle (fast, with every feature of a trained one)."""
    model = ValueModel(SYSTEM, 16, 1)
    return model.bind(model.init(jax.random.PRNGKey(0)))


@pytest.fixture(scope="module")
def distance():
    """``V = l(x)``: the pairwise clearance, for which "deep inside" is plain geometry."""
    return ValueFunction(SYSTEM, lambda t, x: SYSTEM.target(x), takes_params=False, name="clearance")


def _states(n, seed=1):
    return SYSTEM.sample_test_box(jax.random.PRNGKey(seed), n)


@pytest.mark.parametrize("mode", ["switch", "qp"])
def test_the_filter_never_leaves_the_input_box(siren, mode):
    f = SafetyFilter(siren, _certificate(), mode=mode, margin=0.05)
    x = _states(128)
    u_nom = 3.0 * jax.random.normal(jax.random.PRNGKey(2), (128, 3))  # mostly outside [-1.1, 1.1]^3
    t = jax.random.uniform(jax.random.PRNGKey(3), (128,), maxval=1.0)
    out = jax.jit(f.batch())(t, x, u_nom)
    u = np.asarray(out.u)
    assert np.all(u >= -SYSTEM.omega_max - 1e-6) and np.all(u <= SYSTEM.omega_max + 1e-6)
    assert 0 < np.mean(np.asarray(out.active)) < 1  # both branches were exercised


def _far_apart(n):
    """States whose cars are at least 1.6 apart pairwise (clearance >= 1.35)."""
    base = np.array([[-0.9, -0.9], [0.9, -0.9], [0.0, 0.9]])
    rng = np.random.default_rng(0)
    pos = base[None] + rng.uniform(-0.05, 0.05, (n, 3, 2))
    th = rng.uniform(-np.pi, np.pi, (n, 3))
    return jnp.asarray(np.concatenate([pos.reshape(n, 6), th], axis=1), jnp.float32)


@pytest.mark.parametrize("mode", ["switch", "qp"])
def test_deep_inside_the_set_the_nominal_input_passes_unchanged(distance, mode):
    f = SafetyFilter(distance, _certificate(0.1), mode=mode, margin=0.2)
    x = _far_apart(64)
    u_nom = jax.random.uniform(jax.random.PRNGKey(4), (64, 3), minval=-1.1, maxval=1.1)
    out = jax.jit(f.batch())(jnp.full((64,), 0.7), x, u_nom)
    assert not np.any(np.asarray(out.active))
    np.testing.assert_array_equal(np.asarray(out.u), np.asarray(u_nom))


def test_switch_applies_the_safety_policy_outside_the_margin(siren):
    f = SafetyFilter(siren, _certificate(), margin=0.05)
    x = _states(128)

    @jax.jit
    def run(f, x):
        margin = jax.vmap(f.monitor, (None, 0))(0.5, x)
        out = jax.vmap(f.filter, (None, 0, 0))(0.5, x, jnp.zeros((128, 3)))
        return margin, out, jax.vmap(lambda y: f.value.policy(0.5, y)[0])(x), jax.vmap(f.value.value, (None, 0))(0.5, x)

    margin, out, u_star, values = run(f, x)
    taken = np.asarray(margin) < 0.05
    assert taken.any() and (~taken).any()
    np.testing.assert_array_equal(np.asarray(out.active), taken)
    np.testing.assert_array_equal(np.asarray(out.u)[taken], np.asarray(u_star)[taken])
    np.testing.assert_array_equal(np.asarray(out.u)[~taken], 0.0)
    np.testing.assert_allclose(np.asarray(margin), np.asarray(values) - 0.1, atol=1e-6)


def test_the_box_qp_is_the_closest_admissible_input_on_a_brute_force_grid():
    lo, hi = jnp.array([-1.0, -0.5]), jnp.array([1.0, 2.0])
    g0, g1 = np.meshgrid(np.linspace(-1.0, 1.0, 401), np.linspace(-0.5, 2.0, 501), indexing="ij")
    grid = np.stack([g0.ravel(), g1.ravel()], axis=1)
    step = max(2.0 / 400, 2.5 / 500)
    rng = np.random.default_rng(0)
    solve = jax.jit(box_qp)
    checked = {"feasible": 0, "infeasible": 0, "binding": 0}
    for _ in range(40):
        u_nom = rng.uniform([-1.0, -0.5], [1.0, 2.0])
        b = rng.normal(size=2) * rng.choice([0.0, 1.0], size=2, p=[0.15, 0.85])
        r = rng.normal() * 1.5
        u, active = (np.asarray(a) for a in solve(jnp.asarray(u_nom, jnp.float32), jnp.asarray(b, jnp.float32),
                                                  jnp.float32(r), lo, hi))
        assert np.all(u >= np.asarray(lo)) and np.all(u <= np.asarray(hi))
        feasible = grid @ b >= r
        box_max = float(np.sum(np.where(b > 0, b * np.asarray(hi), b * np.asarray(lo))))  # max of b . u on the box
        if box_max >= r + 1e-3 and feasible.any():
            checked["feasible"] += 1
            assert u @ b >= r - 1e-5
            grid_best = np.min(np.linalg.norm(grid[feasible] - u_nom, axis=1))
            dist = np.linalg.norm(u - u_nom)
            assert dist <= grid_best + 1e-5  # no feasible grid point is closer
            assert dist >= grid_best - 2 * step  # and the grid's nearest is about as close
            checked["binding"] += bool(active)
            assert bool(active) == (u_nom @ b < r)
        elif box_max < r - 1e-3:  # nothing meets it: the input that comes closest
            checked["infeasible"] += 1
            assert bool(active)
            np.testing.assert_allclose(u @ b, box_max, atol=1e-5)
    assert checked["feasible"] >= 15 and checked["infeasible"] >= 2 and checked["binding"] >= 4


@pytest.mark.slow
def test_the_qp_filter_meets_its_constraint_where_it_can(siren):
    f = SafetyFilter(siren, _certificate(), mode="qp", alpha=2.0)
    x = _states(128, seed=5)
    u_nom = jax.random.uniform(jax.random.PRNGKey(6), (128, 3), minval=-1.1, maxval=1.1)
    out, (b, r) = jax.jit(lambda f, x, u: (jax.vmap(f.filter, (None, 0, 0))(0.4, x, u),
                                           jax.vmap(f._constraint, (None, 0))(0.4, x)[:2]))(f, x, u_nom)
    b, r, u = np.asarray(b), np.asarray(r), np.asarray(out.u)
    box_max = np.sum(np.abs(b), axis=1) * SYSTEM.omega_max
    feasible = box_max >= r + 1e-4
    assert feasible.sum() > 50 and np.asarray(out.active).any()
    assert np.all(np.sum(b * u, axis=1)[feasible] >= r[feasible] - 1e-4 * (1 + np.abs(r[feasible])))
    # the constraint is dm/dt >= -alpha m: check it against autodiff of the monitor along the dynamics
    i = int(np.argmax(np.asarray(out.active)))
    dm = jax.jvp(lambda s, y: f.monitor(s, y), (jnp.float32(0.4), x[i]),
                 (jnp.float32(-1.0), SYSTEM.dynamics(x[i], out.u[i], jnp.zeros(0))))[1]
    np.testing.assert_allclose(float(dm), float(np.sum(b[i] * u[i]) - r[i] - 2.0 * f.monitor(0.4, x[i])),
                               rtol=1e-3, atol=1e-3)


def test_a_filter_needs_a_certified_set_and_valid_settings(siren):
    nothing = Certificate.nothing("fixed_sequence", 1e-6, 100, note="too many violations")
    with pytest.raises(ValueError, match="too many violations"):
        SafetyFilter(siren, nothing)
    with pytest.raises(ValueError, match="mode must be one of"):
        SafetyFilter(siren, _certificate(), mode="cbf")
    with pytest.raises(ValueError, match="margin must be"):
        SafetyFilter(siren, _certificate(), margin=-1.0)
    with pytest.raises(ValueError, match="control-affine"):
        rocket = make_system("rocket_landing")
        SafetyFilter(ValueFunction(rocket, lambda t, x: rocket.target(x), takes_params=False), _certificate(),
                     mode="qp")
