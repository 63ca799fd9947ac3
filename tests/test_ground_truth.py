"""Grid ground truth (hj_reachability) and the metrics of learned tubes against it.

Needs the optional ``hj-reachability`` package (``pip install -e .[groundtruth]``): without
it the solver tests fail with an ImportError naming it. Grids are coarse (31^3, 41^3) so the
module runs in about a minute on two cores; each distinct (system, grid shape, number of
output times) compiles once (~10 s), so the solves are shared through module-scoped fixtures.
The DeepReach checkpoints are the shipped ones (``reachjax.zoo``).
"""

from __future__ import annotations

import dataclasses
import itertools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.grid import metrics as GM
from reachjax.grid import solve as G
from reachjax.grid import value as GV
from reachjax.systems import make_system, system_to_dict
from reachjax.training.loading import load_value_model
from reachjax.value.base import ValueModel
from reachjax.zoo import pretrained_path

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


# ---- adapter and sign convention ------------------------------------------------------------------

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


# ---- sanity of the tubes ---------------------------------------------------------------------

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


# ---- the grid tube as a value function ----------------------------------------------------------------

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


# ---- metrics ------------------------------------------------------------------------------------------

LEARNED = np.array([-1.0, 0.0, 1, 1, -2, 1, 1, 1, 1, 1])  # L = {0, 1, 4} (V = 0 counts as inside)
GRID = np.array([-1.0, 1, -1, 1, 1, 1, 1, 1, 1, 2])       # G = {0, 2}


def test_brt_metrics_avoid_exact():
    m = GM.brt_metrics(LEARNED, GRID, "avoid")
    assert m["iou"] == pytest.approx(1 / 4)
    assert m["learned_brt_fraction"] == pytest.approx(0.3)
    assert m["grid_brt_fraction"] == pytest.approx(0.2)
    assert m["volume_error"] == pytest.approx(0.1)
    assert m["false_safe_fraction_of_box"] == pytest.approx(0.1)  # {2}
    assert m["false_safe_fraction_of_grid_brt"] == pytest.approx(0.5)
    assert m["false_safe_fraction_of_learned_safe_set"] == pytest.approx(1 / 7)
    assert m["conservative_fraction_of_box"] == pytest.approx(0.2)  # {1, 4}
    assert m["num_points"] == 10


def test_brt_metrics_reach_exact():
    m = GM.brt_metrics(LEARNED, GRID, "reach")
    assert m["iou"] == pytest.approx(1 / 4)
    assert m["volume_error"] == pytest.approx(0.1)
    assert m["false_safe_fraction_of_box"] == pytest.approx(0.2)  # {1, 4}: claimed reachable, are not
    assert m["false_safe_fraction_of_grid_brt"] == pytest.approx(1.0)
    assert m["false_safe_fraction_of_learned_safe_set"] == pytest.approx(2 / 3)
    assert m["conservative_fraction_of_box"] == pytest.approx(0.1)


def test_brt_metrics_weights_shapes_and_empty_sets():
    w = np.array([2.0, 1, 1, 1, 1, 1, 1, 1, 1, 0])  # total 10
    m = GM.brt_metrics(LEARNED.reshape(2, 5), GRID.reshape(2, 5), "avoid", weights=w.reshape(2, 5))
    assert m["iou"] == pytest.approx(2 / 5)
    assert m["grid_brt_fraction"] == pytest.approx(0.3)
    assert m["false_safe_fraction_of_grid_brt"] == pytest.approx(1 / 3)
    empty = GM.brt_metrics(np.ones(4), np.ones(4), "avoid")
    assert np.isnan(empty["iou"]) and np.isnan(empty["false_safe_fraction_of_grid_brt"])
    assert empty["false_safe_fraction_of_box"] == 0.0
    with pytest.raises(ValueError, match="shape"):
        GM.brt_metrics(np.ones(4), np.ones(5), "avoid")
    with pytest.raises(ValueError, match="mode"):
        GM.brt_metrics(np.ones(4), np.ones(4), "reach_avoid")


def test_cell_weights_trapezoid_in_space_uniform_in_angle():
    system = make_system("dubins3d")
    w = G.cell_weights(system, (5, 5, 4))
    assert w.sum() == pytest.approx(1.0)
    assert w[0, 2, 1] == pytest.approx(w[2, 2, 1] / 2) and w[0, 0, 0] == pytest.approx(w[2, 2, 3] / 4)
    assert w[2, 2, 0] == pytest.approx(w[2, 2, 3])


# ---- shipped DeepReach checkpoint -------------------------------------------------------------------

def test_expert_avoid_checkpoint_matches_grid(avoid_gt31):
    path = pretrained_path("dubins3d_expert_avoid")
    value = load_value_model(path, avoid_gt31.system)
    m = GM.compare(value, avoid_gt31, chunk_size=8192)
    # Measured: IoU 0.936 (41^3), 0.948 (51^3), 0.955 (101^3); false-safe <= 0.06% of the grid BRT.
    # The grid of the opposite game (reach: control minimising) has IoU 0.37 with this one.
    assert m["iou"] > 0.88, m
    assert m["false_safe_fraction_of_grid_brt"] < 0.02, m
    assert abs(m["volume_error"]) < 0.015, m


def test_compare_refuses_a_model_of_another_problem(avoid_gt31):
    # refused before the network is evaluated, so no parameters are needed
    with pytest.raises(ValueError, match="mode"):
        GM.compare(ValueModel(make_system("dubins3d", "reach")).bind(None), avoid_gt31)
    with pytest.raises(ValueError, match="velocity"):
        GM.compare(ValueModel(make_system("dubins3d", "avoid", velocity=0.8)).bind(None), avoid_gt31)
    GM._check_compatible(make_system("dubins3d", "avoid"), avoid_gt31.system)  # the normalisation is the model's


# ---- persistence and command line ---------------------------------------------------------------------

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


def test_command_line_ground_truth_then_compare(tmp_path, capsys):
    from reachjax.cli import main

    out = tmp_path / "gt.npz"
    assert main(["ground-truth", "--system", "dubins3d", "--mode", "avoid", "--angle-alpha-factor", "1.0",
                 "--t-max", "0.2", "--resolution", "15,15,12", "--accuracy", "low", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["resolution"] == [15, 15, 12] and 0 < summary["grid_brt_fraction"] < 1
    gt = G.load_ground_truth(out)
    assert gt.system == make_system("dubins3d", "avoid", t_max=0.2)
    assert gt.brt_fraction == pytest.approx(summary["grid_brt_fraction"])

    # the grid knows no normalisation: the expert network's comes from its settings, and the flag must agree
    ckpt = str(pretrained_path("dubins3d_expert_avoid"))
    assert main(["compare", "--checkpoint", ckpt, "--ground-truth", str(out), "--angle-alpha-factor", "1.2"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["normalisation"]["angle_alpha_factor"] == 1.2 and printed["resolution"] == [15, 15, 12]
    assert 0.5 < printed["iou"] <= 1.0, printed
    assert main(["compare", "--checkpoint", str(tmp_path / "missing.pth"), "--ground-truth", str(out)]) == 2


@pytest.mark.parametrize("resolution", [51.0, (51.0, 51, 51), True, "51", None])
def test_a_resolution_that_is_not_integers_is_a_clear_error(resolution):
    with pytest.raises(ValueError, match=r"resolution must be an integer \(points per dimension\) or 3 integers; "
                                         r"got "):
        G.grid_states(make_system("dubins3d", "avoid"), resolution)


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


def _affine_ground_truth(mode):
    """A synthetic grid 'solution' ``V(x, T) = x_0 - 0.2`` (multilinear interpolation is exact on it)."""
    system = make_system("dubins3d", mode)
    states = G.lattice_states(system, (5, 7, 6))
    return G.GroundTruth(states=states, values=(states[..., 0] - 0.2).astype(np.float32), system=system)


def test_truly_unsafe_fraction_counts_the_grid_brt_by_hand():
    gt = _affine_ground_truth("avoid")
    # x_0 = -0.9, 0.05, 0.19 (unsafe: V <= 0), 0.21, 0.9 (safe); y and th off the lattice
    states = np.array([[-0.9, 0.13, 0.4], [0.05, -0.71, 3.0], [0.19, 0.33, -2.9], [0.21, 0.0, 0.0],
                       [0.9, 0.5, 1.0]], np.float32)
    np.testing.assert_allclose(GM.grid_values_at(gt, states), states[:, 0] - 0.2, atol=1e-6)
    got = GM.truly_unsafe_fraction(gt, states, confidence=0.9)
    assert (got.count, got.n, got.fraction, got.confidence) == (3, 5, 0.6, 0.9)
    assert 0 < got.lower < 0.6 < got.upper < 1
    # closed forms of the exact interval at the extremes: 0 of n -> (0, 1 - (a/2)^(1/n)); n of n -> ((a/2)^(1/n), 1)
    none = GM.truly_unsafe_fraction(gt, states[3:], confidence=0.9)
    assert (none.count, none.lower) == (0, 0.0)
    np.testing.assert_allclose(none.upper, 1 - 0.05 ** (1 / 2), rtol=1e-9)
    every = GM.truly_unsafe_fraction(gt, states[:3], confidence=0.9)
    assert (every.count, every.upper) == (3, 1.0)
    np.testing.assert_allclose(every.lower, 0.05 ** (1 / 3), rtol=1e-9)
    assert json.loads(json.dumps(got.as_dict()))["count"] == 3
    # reach: unsafe is outside the reach tube {V <= 0}, i.e. V >= 0
    reach = GM.truly_unsafe_fraction(_affine_ground_truth("reach"), states)
    assert reach.count == 2  # x_0 = 0.21, 0.9


def test_truly_unsafe_fraction_refuses_bad_states():
    gt = _affine_ground_truth("avoid")
    with pytest.raises(ValueError, match=r"states must be an \(m, 3\) array"):
        GM.truly_unsafe_fraction(gt, np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"m >= 1"):
        GM.truly_unsafe_fraction(gt, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="finite"):
        GM.truly_unsafe_fraction(gt, np.full((2, 3), np.nan))
