"""Whole-tube certificates: per-row horizons in the early-exit slots, pooled and per-slice ``verify``."""

import dataclasses
import json
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.certificates.results import TubeCertificate, Verification
from reachjax.certificates.scenario import scenario_epsilon
from reachjax.simulate.early_exit import early_exit_rollout
from reachjax.simulate.rollouts import RolloutSettings, rollout
from reachjax.systems import make_system
from reachjax.systems.base import register_static_pytree
from reachjax.value.base import ValueFunction
from reachjax.verification import TubeTimes, VerifySettings, verify
from tests.user_system import Drift2D


@dataclasses.dataclass(frozen=True)
class Clock2D(Drift2D):
    """``c' = 1`` from ``c`` in ``[0, 0.01]``, avoid ``c >= 0.475``: a rollout violates iff it
    runs for time-to-go ``t >= 0.5`` (at ``dt = 0.05``), whatever its state."""

    t_max: float = 1.0
    name: ClassVar[str] = "clock2d"

    @property
    def state_test_range(self):
        return ((0.0, 0.01), (-1.0, 1.0))

    def drift(self, x):
        return jnp.stack([jnp.ones((), x.dtype), jnp.zeros((), x.dtype)])

    def control_matrix(self, x):
        return jnp.zeros((2, 2), x.dtype)

    def target(self, x):
        return 0.475 - x[0]


register_static_pytree(Clock2D)
CLOCK = ValueFunction(Clock2D(), lambda t, x: 1.0 + 0.0 * x[0], takes_params=False, name="all safe")
SETTINGS = VerifySettings(n=400, epsilon=0.3, beta=0.05, volume_samples=4096, iterative_rounds=0,
                          sample_size_fractions=(1.0,))
RS = RolloutSettings(dt=0.05, chunk_size=64)


def _round_trip(result):
    text = json.loads(json.dumps(result.to_json()))
    assert json.loads(json.dumps(Verification.from_json(text).to_json())) == text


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


def test_pooled_pairs_run_for_their_own_time_to_go_and_cover_the_range():
    result = verify(CLOCK, SETTINGS, rollout_settings=RS, progress=False, times=TubeTimes.pooled(0.05),
                    return_samples=True)
    t, violations = result.samples["time_to_go"], result.samples["violations"]
    # the clock violates iff it runs >= 0.5 s: any other horizon than the pair's own flips some flags
    np.testing.assert_array_equal(violations, t >= 0.475)
    grid, counts = np.unique(np.round(t, 6), return_counts=True)
    np.testing.assert_allclose(grid, 0.05 * np.arange(1, 21), atol=1e-6)  # every Euler-grid time, ends included
    assert counts.min() >= 5  # 400 draws over 20 times: each about 20
    tube = result.tube
    assert (tube.form, tube.times, tube.grid_times, tube.correction) == ("pooled", (0.05, 1.0), 20, "none")
    assert result.learned_set.k == int(violations.sum()) and result.learned_volume.estimate == 1.0
    assert "20 Euler-grid times-to-go 0.05" in result.certificate.details["guarantee"]
    _round_trip(result)


def test_pooled_t_min_snaps_up_to_the_euler_grid():
    result = verify(CLOCK, dataclasses.replace(SETTINGS, n=64), rollout_settings=RS, progress=False,
                    times=TubeTimes.pooled(0.52, 0.8), return_samples=True)
    assert result.tube.times == (0.55, 0.8) and result.tube.grid_times == 6
    assert result.samples["time_to_go"].min() >= np.float32(0.55) - 1e-6
    assert result.samples["violations"].all()  # every pair runs >= 0.55 s


def test_per_slice_certificates_each_at_beta_over_m():
    result = verify(CLOCK, SETTINGS, rollout_settings=RS, progress=False,
                    times=TubeTimes.per_slice([0.25, 0.5, 1.0]))
    tube = result.tube
    assert tube.correction == "bonferroni" and tube.beta == 0.05 and tube.beta_each == pytest.approx(0.05 / 3)
    assert [s.time for s in tube.slices] == [0.25, 0.5, 1.0]
    assert [s.learned_k for s in tube.slices] == [0, 400, 400]  # the clock violates iff t >= 0.5
    first = tube.slices[0].certificate
    assert first.certified and first.beta == pytest.approx(0.05 / 3)
    assert first.epsilon_level == pytest.approx(float(scenario_epsilon(0, first.n, 0.05 / 3)))
    assert first.epsilon_level > float(scenario_epsilon(0, first.n, 0.05))  # the correction costs something
    assert not tube.slices[1].certificate.certified
    assert result.certificate.beta == pytest.approx(0.05 / 3)  # the top level is the largest time-to-go
    assert "beta / 3" in first.details["guarantee"] and "{0.25, 0.5, 1}" in tube.guarantee
    _round_trip(result)


def test_times_none_is_todays_verification():
    a = verify(CLOCK, SETTINGS, rollout_settings=RS, progress=False)
    b = verify(CLOCK, SETTINGS, rollout_settings=RS, progress=False, times=None)
    assert a.tube is None and "tube" not in a.to_json() and "times" not in a.to_json()["settings"]
    a_json, b_json = a.to_json(), b.to_json()
    a_json.pop("timings"), b_json.pop("timings")
    assert a_json == b_json


@pytest.mark.parametrize("times,match", [
    (lambda: TubeTimes.per_slice([0.5, 0.25]), "increasing"),
    (lambda: TubeTimes("pooled", (0.1, 0.5, 1.0)), "t_min"),
    (lambda: TubeTimes("sliced", (0.5,)), "form must be one of"),
])
def test_bad_tube_times_are_refused(times, match):
    with pytest.raises(ValueError, match=match):
        times()


def test_tube_times_that_do_not_fit_the_rollouts_are_refused():
    with pytest.raises(ValueError, match="does not divide"):
        verify(CLOCK, SETTINGS, rollout_settings=RS, progress=False, times=TubeTimes.per_slice([0.33]))
    with pytest.raises(TypeError, match=r"rj\.TubeTimes"):
        verify(CLOCK, SETTINGS, rollout_settings=RS, progress=False, times=(0.1, 1.0))
    with pytest.raises(ValueError, match="exceeds the system's t_max"):
        verify(CLOCK, SETTINGS, rollout_settings=RS, progress=False, times=TubeTimes.pooled(0.1, 2.0))
    assert TubeCertificate("pooled", (0.1, 1.0), 0.05, 19, "none", 0.1, 0.1).guarantee.startswith("with confidence")


@pytest.mark.slow
def test_verify_command_times_flag_records_the_tube(tmp_path, capsys):
    from reachjax.cli import main as cli_main
    from reachjax.cli import tube_times_arg

    assert tube_times_arg("0.2:1") == ("pooled", (0.2, 1.0))
    assert tube_times_arg("0.5,1") == ("per_slice", (0.5, 1.0))
    args = ["verify", "--system", "dubins3d", "--mode", "avoid", "--checkpoint", "pretrained:dubins3d_expert_avoid",
            "--n", "24", "--epsilon", "0.3", "--beta", "0.05", "--volume-samples", "2048", "--dt", "0.1",
            "--chunk-size", "32", "--no-progress", "--no-figures", "--times", "0.5,1.0", "--out", str(tmp_path)]
    assert cli_main(args) == 0
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["tube"]["form"] == "per_slice" and saved["tube"]["times"] == [0.5, 1.0]
    assert saved["tube"]["beta_each"] == 0.025 and saved["baseline"] is None
    assert "beta / 2 = 0.025" in saved["certificate"]["details"]["guarantee"]
    assert "for all 2 slices together" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli_main([*args[:-2], "--out", str(tmp_path / "b"), "--times", "soon"])
    assert cli_main([*args[:-2], "--out", str(tmp_path / "c"), "--falsify-budget", "8"]) != 0


def test_tube_truth_check_counts_the_grid_unsafe_states_of_each_certified_slice():
    from reachjax.grid.metrics import tube_truth_check

    result = verify(CLOCK, SETTINGS, rollout_settings=RS, progress=False, times=TubeTimes.per_slice([0.25, 0.5]))
    half = ValueFunction(CLOCK.system, lambda t, x: x[1], takes_params=False, name="unsafe below y = 0")
    (truth,) = tube_truth_check(CLOCK, half, result, num=2000)  # only the slice at 0.25 is certified
    assert truth.time == 0.25 and truth.states == 2000 and truth.epsilon == result.tube.slices[0].certificate.epsilon
    assert 0.45 < truth.fraction < 0.55 and truth.low <= truth.fraction <= truth.high and not truth.within
    (clean,) = tube_truth_check(CLOCK, CLOCK, result, num=500)
    assert clean.unsafe == 0 and clean.within
    pooled = verify(CLOCK, SETTINGS, rollout_settings=RS, progress=False, times=TubeTimes.pooled(0.05, 0.25))
    with pytest.raises(ValueError, match="needs the times"):
        tube_truth_check(CLOCK, half, pooled)
    assert [t.time for t in tube_truth_check(CLOCK, CLOCK, pooled, num=100, times=[0.1, 0.2])] == [0.1, 0.2]
    with pytest.raises(ValueError, match="whole-tube verification"):
        tube_truth_check(CLOCK, half, verify(CLOCK, SETTINGS, rollout_settings=RS, progress=False))
