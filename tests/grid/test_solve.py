"""``reachjax.grid.solve``: the hj_reachability adapter, the grid tube, cell weights, ground-truth files."""

from __future__ import annotations

import dataclasses
import itertools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.grid import solve as G
from reachjax.grid import value as GV
from reachjax.systems import make_system, system_to_dict

#: dubins3d avoid BRT volume fraction (v 0.6, w 1.1, R 0.25, T 1, test box) on a 101^3
#: very_high grid (0.07443); 41^3 .. 61^3 give 0.0741 .. 0.0745.
DUBINS_AVOID_FRACTION_FINE = 0.0744


TUBE_TIMES = (0.02, 0.25, 0.5, 1.0)


def _index(coords, value):
    return int(np.argmin(np.abs(np.asarray(coords) - value)))


def _value_at(states, values, point):
    """Value at the grid point nearest ``point`` (per-axis nearest coordinates)."""
    axes = [np.unique(states[..., i]) for i in range(states.shape[-1])]
    idx = tuple(_index(a, p) for a, p in zip(axes, point, strict=True))
    return float(values[idx]), tuple(float(a[i]) for a, i in zip(axes, idx, strict=True))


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
def avoid_gt41():
    return G.solve_ground_truth(make_system("dubins3d", "avoid"), 41)


@pytest.fixture(scope="module")
def reach_gt31():
    return G.solve_ground_truth(make_system("dubins3d", "reach"), 31)


def test_adapter_matches_hj_air3d_hamiltonian_and_dissipation_bounds():
    """Our Air3D through the adapter == hj_reachability's own Air3d (evader max, pursuer min)."""
    hj = G._hj()  # raises ImportError naming the package if hj-reachability is missing
    system = make_system("air3d")
    ours = G.SystemDynamics(system)
    theirs = hj.systems.Air3d(evader_speed=system.velocity, pursuer_speed=system.velocity,
                              evader_max_turn_rate=system.omega_max, pursuer_max_turn_rate=system.omega_max)
    x = system.sample_test_box(jax.random.PRNGKey(0), 256)
    p = jax.random.normal(jax.random.PRNGKey(1), (256, 3))
    both = lambda dyn: jax.jit(jax.vmap(lambda x, p: (dyn.hamiltonian(x, 0.0, 0.0, p),
                                                      dyn.partial_max_magnitudes(x, 0.0, 0.0, None))))(x, p)
    (h_ours, m_ours), (h_theirs, m_theirs) = both(ours), both(theirs)
    np.testing.assert_allclose(h_ours, h_theirs, atol=1e-5)
    np.testing.assert_allclose(m_ours, m_theirs, atol=1e-6)


@pytest.mark.parametrize("name,mode", [("dubins3d", "avoid"), ("dubins3d", "reach"), ("air3d", "avoid")])
def test_dissipation_bounds_dominate_hamiltonian_partials(name, mode):
    system = make_system(name, mode)
    dyn = G.SystemDynamics(system)
    x = system.sample_test_box(jax.random.PRNGKey(2), 512)
    p = 3.0 * jax.random.normal(jax.random.PRNGKey(3), (512, 3))
    dh_dp, bound = jax.jit(jax.vmap(lambda p, x: (jax.grad(system.hamiltonian, argnums=1)(x, p),
                                                  dyn.partial_max_magnitudes(x, 0.0, 0.0, None))))(p, x)
    assert np.all(np.abs(np.asarray(dh_dp)) <= np.asarray(bound) + 1e-5)
    if name == "dubins3d":  # exactly (|v cos th|, |v sin th|, w)
        v, w, th = system.velocity, system.omega_max, np.asarray(x[:, 2])
        np.testing.assert_allclose(bound, np.stack([np.abs(v * np.cos(th)), np.abs(v * np.sin(th)),
                                                    np.full_like(th, w)], -1), atol=1e-6)


def test_equal_system_reuses_compiled_solver(avoid_tube):
    hj = G._hj()
    system, _, values = avoid_tube
    before = hj.solve._cache_size()
    equal = make_system("dubins3d", "avoid")
    assert equal is not system and equal == system
    _, again = G.solve_tube(equal, 31, TUBE_TIMES)
    assert hj.solve._cache_size() == before, "an equal system recompiled hj.solve"
    np.testing.assert_array_equal(again, values)


def test_sign_convention_at_hand_checked_states(avoid_gt31, reach_gt31):
    """Turning radius v / w = 0.545. Heading at the disc from x = -0.4 the car cannot turn away
    (closest approach of its turning circle 0.13 < R), from x = -0.73 it can (0.37 > R) while
    the disc is within reach (0.48 < v T); facing away from x = -0.93 it cannot turn round in time."""
    gt_a, gt_r = avoid_gt31, reach_gt31
    v, at = _value_at(gt_a.states, gt_a.values, (-0.4, 0.0, 0.0))
    assert v < 0, f"avoid: heading into the disc from {at} must be unsafe; V = {v}"
    v, at = _value_at(gt_a.states, gt_a.values, (-0.73, 0.0, 0.0))
    assert v > 0, f"avoid: {at} can turn away; V = {v}"
    v, at = _value_at(gt_r.states, gt_r.values, (-0.73, 0.0, 0.0))
    assert v < 0, f"reach: {at} can drive into the disc within T; V = {v}"
    v, at = _value_at(gt_r.states, gt_r.values, (-0.93, 0.0, -np.pi))
    assert v > 0, f"reach: {at} faces away and cannot turn round in T; V = {v}"


def test_tiny_horizon_brt_is_the_disc_and_tube_grows(avoid_tube):
    system, states, values = avoid_tube
    weights = G.cell_weights(system, values.shape[1:])
    fractions = [float(np.sum(weights * (v <= 0))) for v in values]
    disc = np.pi * system.radius ** 2 / 4.0  # disc area over the [-1, 1]^2 box
    # T = 0.02: the disc grows by at most v T = 0.012 (about 2 R v T / (pi R^2) = 10% area) and the
    # 31-point grid resolves a radius-0.25 disc to a few per cent.
    assert abs(fractions[0] - disc) < 0.12 * disc, (fractions[0], disc)
    target = np.asarray(jax.vmap(system.target)(jnp.asarray(states.reshape(-1, 3)))).reshape(values.shape[1:])
    assert np.all(values <= target + 1e-6), "the tube must lie below l"
    assert np.all(np.diff(fractions) > 0), f"BRT volume must grow with T: {fractions}"
    assert fractions[-1] > 1.3 * fractions[0]
    # Nested BRTs {V(t1) <= 0} in {V(t2) <= 0}. (V itself is non-increasing in t only up to the
    # scheme's smoothing of the cone tip of l deep inside the disc, where V rises by up to 0.01.)
    for earlier, later in itertools.pairwise(values):
        assert not np.any((earlier <= 0) & (later > 0))


@pytest.mark.slow
def test_brt_volume_stable_across_resolutions(avoid_gt31, avoid_gt41):
    f31, f41 = avoid_gt31.brt_fraction, avoid_gt41.brt_fraction
    # Measured (very_high): 21: 0.0760, 31: 0.0748, 41: 0.0741, 51: 0.0743, 61: 0.0745,
    # 101: 0.0744. 31 and 41 differ by 1.0% and sit within 0.6% of the 101 value, so 2% and
    # 1.5% leave a margin of 2-3x; the plain (unweighted) grid mean would be 5-6% low.
    assert abs(f31 - f41) < 0.02 * f41, (f31, f41)
    for f in (f31, f41):
        assert abs(f - DUBINS_AVOID_FRACTION_FINE) < 0.015 * DUBINS_AVOID_FRACTION_FINE, f


def test_reach_tube_contains_target_and_avoid_brt(avoid_gt31, reach_gt31):
    gt = reach_gt31
    target = np.linalg.norm(gt.states[..., :2], axis=-1) - gt.system.radius
    assert np.all(gt.values[target <= 0] <= 0), "the reach tube must contain the target"
    assert gt.brt_fraction > 2.0 * float(np.sum(gt.weights * (target <= 0))), "reach tube barely grew"
    # states that cannot avoid the disc can (and must) reach it
    assert np.all(reach_gt31.values[avoid_gt31.values <= 0] <= 0)


@pytest.mark.slow
def test_air3d_solves():
    system = dataclasses.replace(make_system("air3d"), t_max=0.5)
    gt = G.solve_ground_truth(system, 21, accuracy="high")
    disc = np.pi * system.radius ** 2 / 4.0
    assert gt.values.shape == (21, 21, 21) and gt.states.shape == (21, 21, 21, 3)
    assert np.all(np.isfinite(gt.values))
    assert 1.2 * disc < gt.brt_fraction < 0.5


def test_cell_weights_trapezoid_in_space_uniform_in_angle():
    system = make_system("dubins3d")
    w = G.cell_weights(system, (5, 5, 4))
    assert w.sum() == pytest.approx(1.0)
    assert w[0, 2, 1] == pytest.approx(w[2, 2, 1] / 2) and w[0, 0, 0] == pytest.approx(w[2, 2, 3] / 4)
    assert w[2, 2, 0] == pytest.approx(w[2, 2, 3])


def test_save_load_roundtrip(tmp_path):
    system = make_system("dubins3d", "reach", t_max=0.7)
    states = G.grid_states(system, (5, 6, 7))
    values = np.random.default_rng(0).normal(size=(5, 6, 7)).astype(np.float32)
    gt = G.GroundTruth(states=states, values=values, system=system, accuracy="high", solve_seconds=1.5)
    path = G.save_ground_truth(gt, tmp_path / "sub" / "gt.npz")
    assert sorted(p.name for p in path.parent.iterdir()) == ["gt.npz"], "temporary file left behind"
    with np.load(path, allow_pickle=False) as raw:
        assert json.loads(str(raw["system"])) == system_to_dict(system)
        assert raw["resolution"].tolist() == [5, 6, 7]
    back = G.load_ground_truth(path)
    assert back.system == system and back.accuracy == "high" and back.solve_seconds == 1.5
    np.testing.assert_array_equal(back.states, states)
    np.testing.assert_array_equal(back.values, values)
    assert back.values.dtype == np.float32
    np.savez(tmp_path / "bad.npz", states=states, values=values[:4],
             system=json.dumps(system_to_dict(system)), resolution=np.array([5, 6, 7]))
    with pytest.raises(ValueError, match="resolution"):
        G.load_ground_truth(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match=r"\.npz"):
        G.save_ground_truth(gt, tmp_path / "gt.txt")


def test_a_tiny_time_step_is_refused_with_an_estimate_before_solving():
    system = make_system("dubins3d", "avoid")
    with pytest.raises(ValueError, match=r"time_step=1e-07 over t_max=1 s gives 10,000,001 solved times x "
                                         r"132,651 grid points = 1.33e\+12 tube values \(about 5.31e\+03 GB as "
                                         r"float32\), more than max_values=500,000,000"):
        GV.grid_value_function(system, 51, time_step=1e-7)
    with pytest.raises(ValueError, match="more than max_values=1,000"):  # the limit is an argument
        GV.grid_value_function(system, 9, time_step=0.5, max_values=1_000)
    with pytest.raises(ValueError, match="more than max_values=1,000"):
        G.solve_tube(system, 9, [0.5, 1.0], max_values=1_000)


def _saved_grid(tmp_path, shift=0.0, values=None):
    from reachjax.grid import solve as G

    system = make_system("dubins3d", "avoid", t_max=0.5)
    states = G.lattice_states(system, (9, 9, 8)).astype(np.float32)
    np.testing.assert_allclose(states, G.grid_states(system, (9, 9, 8)), atol=1e-6)  # the solver's own lattice
    spacing = (system.state_test_range[0][1] - system.state_test_range[0][0]) / 8
    states[..., 0] += shift * spacing
    if values is None:
        values = np.linalg.norm(states[..., :2], axis=-1) - 0.5
    gt = G.GroundTruth(states=states, values=np.asarray(values, np.float32), system=system)
    return G.save_ground_truth(gt, tmp_path / f"gt{shift}.npz"), gt


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_a_ground_truth_with_non_finite_values_is_refused(tmp_path, bad):
    from reachjax.grid import solve as G

    values = np.zeros((9, 9, 8), np.float32)
    values[1, 2, 3] = bad
    path, _ = _saved_grid(tmp_path, values=values)
    with pytest.raises(ValueError, match="1 of 648 grid values are NaN or infinite"):
        G.load_ground_truth(path)
