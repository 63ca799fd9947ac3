"""``reachjax.grid.metrics``: IoU and false-safe metrics of learned tubes against the grid tube."""

from __future__ import annotations

import dataclasses
import json

import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.cli import main
from reachjax.grid import metrics as GM
from reachjax.grid import solve as G
from reachjax.simulate.rollouts import RolloutSettings
from reachjax.systems import make_system
from reachjax.training.loading import load_value_model
from reachjax.value.base import ValueFunction, ValueModel
from reachjax.verification import TubeTimes, VerifySettings, verify
from reachjax.zoo import pretrained_path
from tests.toys import CLOCK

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


LEARNED = np.array([-1.0, 0.0, 1, 1, -2, 1, 1, 1, 1, 1])  # L = {0, 1, 4} (V = 0 counts as inside)


GRID = np.array([-1.0, 1, -1, 1, 1, 1, 1, 1, 1, 2])       # G = {0, 2}


def test_brt_metrics_avoid_exact():
    m = GM.brt_metrics(LEARNED, GRID, "avoid")
    assert m.iou == pytest.approx(1 / 4)
    assert m.learned_brt_fraction == pytest.approx(0.3)
    assert m.grid_brt_fraction == pytest.approx(0.2)
    assert m.volume_error == pytest.approx(0.1)
    assert m.false_safe_fraction_of_box == pytest.approx(0.1)  # {2}
    assert m.false_safe_fraction_of_grid_brt == pytest.approx(0.5)
    assert m.false_safe_fraction_of_learned_safe_set == pytest.approx(1 / 7)
    assert m.conservative_fraction_of_box == pytest.approx(0.2)  # {1, 4}
    assert m.num_points == 10


def test_brt_metrics_reach_exact():
    m = GM.brt_metrics(LEARNED, GRID, "reach")
    assert m.iou == pytest.approx(1 / 4)
    assert m.volume_error == pytest.approx(0.1)
    assert m.false_safe_fraction_of_box == pytest.approx(0.2)  # {1, 4}: claimed reachable, are not
    assert m.false_safe_fraction_of_grid_brt == pytest.approx(1.0)
    assert m.false_safe_fraction_of_learned_safe_set == pytest.approx(2 / 3)
    assert m.conservative_fraction_of_box == pytest.approx(0.1)


def test_brt_metrics_weights_shapes_and_empty_sets():
    w = np.array([2.0, 1, 1, 1, 1, 1, 1, 1, 1, 0])  # total 10
    m = GM.brt_metrics(LEARNED.reshape(2, 5), GRID.reshape(2, 5), "avoid", weights=w.reshape(2, 5))
    assert m.iou == pytest.approx(2 / 5)
    assert m.grid_brt_fraction == pytest.approx(0.3)
    assert m.false_safe_fraction_of_grid_brt == pytest.approx(1 / 3)
    empty = GM.brt_metrics(np.ones(4), np.ones(4), "avoid")
    assert np.isnan(empty.iou) and np.isnan(empty.false_safe_fraction_of_grid_brt)
    assert empty.false_safe_fraction_of_box == 0.0
    with pytest.raises(ValueError, match="shape"):
        GM.brt_metrics(np.ones(4), np.ones(5), "avoid")
    with pytest.raises(ValueError, match="mode"):
        GM.brt_metrics(np.ones(4), np.ones(4), "reach_avoid")


def test_expert_avoid_checkpoint_matches_grid(avoid_gt31):
    path = pretrained_path("dubins3d_expert_avoid")
    value = load_value_model(path, avoid_gt31.system)
    m = GM.compare(value, avoid_gt31, chunk_size=8192)
    # Measured: IoU 0.936 (41^3), 0.948 (51^3), 0.955 (101^3); false-safe <= 0.06% of the grid BRT.
    # The grid of the opposite game (reach: control minimising) has IoU 0.37 with this one.
    assert m.iou > 0.88, m
    assert m.false_safe_fraction_of_grid_brt < 0.02, m
    assert abs(m.volume_error) < 0.015, m


def test_compare_refuses_a_model_of_another_problem(avoid_gt31):
    # refused before the network is evaluated, so no parameters are needed
    with pytest.raises(ValueError, match="mode"):
        GM.compare(ValueModel(make_system("dubins3d", "reach")).bind(None), avoid_gt31)
    with pytest.raises(ValueError, match="velocity"):
        GM.compare(ValueModel(make_system("dubins3d", "avoid", velocity=0.8)).bind(None), avoid_gt31)
    GM._check_compatible(make_system("dubins3d", "avoid"), avoid_gt31.system)  # the normalisation is the model's


def _single_error_line(capsys, *fragments):
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1, err
    for fragment in fragments:
        assert fragment in err, err
    return err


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


def test_a_ground_truth_shifted_by_half_a_cell_is_refused(tmp_path, capsys):
    from reachjax.grid import solve as G
    from reachjax.grid.metrics import compare

    good, _ = _saved_grid(tmp_path)
    assert G.load_ground_truth(good).shape == (9, 9, 8)
    shifted, raw = _saved_grid(tmp_path, shift=0.5)
    with pytest.raises(ValueError, match=r"not the 9x9x8 grid of the test box of dubins3d \(dim 0 is off by up to "
                                         r"0\.5 cells"):
        G.load_ground_truth(shifted)
    with pytest.raises(ValueError, match=r"dim 0 is off by up to 0\.5 cells"):
        compare(load_trained_free_value(), raw)  # the API checks a ground truth it is handed, too
    assert main(["compare", "--checkpoint", "pretrained:dubins3d_expert_avoid", "--ground-truth", str(shifted)]) == 2
    _single_error_line(capsys, "off by up to 0.5 cells", "solve it again with 'ground-truth'")


def load_trained_free_value():
    from reachjax.value.base import ValueFunction

    return ValueFunction(make_system("dubins3d", "avoid", t_max=0.5), lambda p, t, x: jnp.linalg.norm(x[:2]) - 0.5)


def test_compare_reports_the_tube_and_the_safe_set_iou_by_name():
    from reachjax.grid.metrics import brt_metrics

    learned = np.array([-1.0, -1.0, 1.0, 1.0, 1.0, -1.0])
    grid = np.array([-1.0, 1.0, 1.0, 1.0, -1.0, -1.0])  # tubes: {0,1,5} vs {0,4,5}; safe: {2,3,4} vs {1,2,3}
    m = brt_metrics(learned, grid, "avoid")
    assert m.tube_iou == m.iou == pytest.approx(2 / 4)
    assert m.complement_iou == pytest.approx(2 / 4)
    m = brt_metrics(np.array([-1.0, 1.0, 1.0, 1.0]), np.array([-1.0, -1.0, 1.0, 1.0]), "avoid")
    assert m.tube_iou == pytest.approx(1 / 2) and m.complement_iou == pytest.approx(2 / 3)
    assert m.sets == {"tube_iou": "unsafe tube (BRT, V <= 0)", "complement_iou": "safe set (V > 0)"}


SETTINGS_CLOCK = VerifySettings(n=400, epsilon=0.3, beta=0.05, volume_samples=4096, iterative_rounds=0,
                                sample_size_fractions=(1.0,))
RS_CLOCK = RolloutSettings(dt=0.05, chunk_size=64)


def test_tube_truth_check_counts_the_grid_unsafe_states_of_each_certified_slice():
    from reachjax.grid.metrics import tube_truth_check

    result = verify(CLOCK, SETTINGS_CLOCK, rollout_settings=RS_CLOCK, progress=False,
                    times=TubeTimes.per_slice([0.25, 0.5]))
    half = ValueFunction(CLOCK.system, lambda t, x: x[1], takes_params=False, name="unsafe below y = 0")
    (truth,) = tube_truth_check(CLOCK, half, result, num=2000)  # only the slice at 0.25 is certified
    assert truth.time == 0.25 and truth.states == 2000 and truth.epsilon == result.tube.slices[0].certificate.epsilon
    assert 0.45 < truth.fraction < 0.55 and truth.low <= truth.fraction <= truth.high and not truth.within
    (clean,) = tube_truth_check(CLOCK, CLOCK, result, num=500)
    assert clean.unsafe == 0 and clean.within
    pooled = verify(CLOCK, SETTINGS_CLOCK, rollout_settings=RS_CLOCK, progress=False,
                    times=TubeTimes.pooled(0.05, 0.25))
    with pytest.raises(ValueError, match="needs the times"):
        tube_truth_check(CLOCK, half, pooled)
    assert [t.time for t in tube_truth_check(CLOCK, CLOCK, pooled, num=100, times=[0.1, 0.2])] == [0.1, 0.2]
    with pytest.raises(ValueError, match="whole-tube verification"):
        tube_truth_check(CLOCK, half, verify(CLOCK, SETTINGS_CLOCK, rollout_settings=RS_CLOCK, progress=False))


def test_tube_metrics_is_typed_and_its_json_keeps_the_old_keys():
    m = GM.brt_metrics(LEARNED, GRID, "avoid")
    assert isinstance(m, GM.TubeMetrics) and m.resolution is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.tube_iou = 1.0  # type: ignore[misc]
    out = m.to_json()
    assert list(out) == ["mode", "iou", "tube_iou", "complement_iou", "sets", "learned_brt_fraction",
                         "grid_brt_fraction", "volume_error", "false_safe_fraction_of_box",
                         "false_safe_fraction_of_grid_brt", "false_safe_fraction_of_learned_safe_set",
                         "conservative_fraction_of_box", "num_points"]
    assert out["iou"] == out["tube_iou"] == pytest.approx(1 / 4) and out["num_points"] == 10
    assert dataclasses.replace(m, resolution=(2, 5)).to_json()["resolution"] == [2, 5]
    assert GM.brt_metrics(LEARNED, GRID, "reach").sets["tube_iou"] == "reach tube (V <= 0)"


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
