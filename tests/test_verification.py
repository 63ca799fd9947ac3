"""``reachjax.verification``: the verification pipeline on the shipped DeepReach checkpoints."""

import dataclasses
import json
import re

import jax
import numpy as np
import pytest

from reachjax.certificates.results import TubeCertificate, Verification
from reachjax.certificates.scenario import scenario_epsilon
from reachjax.cli import main as cli_main
from reachjax.simulate.rollouts import RolloutSettings
from reachjax.systems import make_system
from reachjax.value.base import chunked_values
from reachjax.value.deepreach_io import load_deepreach_model
from reachjax.verification import TubeTimes, VerifySettings, verify
from reachjax.zoo import pretrained_path
from tests.toys import CLOCK


@pytest.mark.slow
def test_verify_end_to_end_on_multivehicle(tmp_path, capsys):
    ckpt = str(pretrained_path("multivehicle_avoid"))
    args = ["verify", "--system", "multivehicle", "--checkpoint", ckpt, "--n", "64",
            "--epsilon", "0.2", "--beta", "0.01", "--out", str(tmp_path), "--seed", "3",
            "--volume-samples", "40000", "--iterative-rounds", "1", "--dt", "0.02",
            "--chunk-size", "64", "--no-progress"]
    assert cli_main(args) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["schema_version"] == 2
    # the paper's learned set {V >= 0} has volume 0.81
    vol = results["learned_volume"]
    assert abs(vol["estimate"] - 0.81) < 0.02 and vol["low"] < vol["estimate"] < vol["high"]
    for key in ("level", "k", "n", "epsilon", "volume"):
        assert all(key in row for row in results["sweep"])
    for key in ("level", "k", "n", "epsilon", "beta", "volume", "method"):
        assert key in results["certificate"]
    for key in ("level", "volume", "epsilon", "rounds", "final_round_clean"):
        assert key in results["baseline"]
    assert results["settings"]["seed"] == 3 and results["provenance"]["versions"]["jax"]
    assert results["provenance"]["checkpoint"] == ckpt and len(results["provenance"]["checkpoint_sha256"]) == 64
    assert results["provenance"]["cpu"] and results["provenance"]["backend"] == "cpu"
    for fig in ("fig1_sweep.png", "fig2_sample_sizes.png", "fig3_beta_density.png"):
        assert (tmp_path / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # sweep: fewer violators inside as the set shrinks, exact per-level epsilon
    ks = [row["k"] for row in results["sweep"]]
    vols = [row["volume"] for row in results["sweep"]]
    assert ks == sorted(ks) and vols == sorted(vols)
    assert results["sweep"][-1]["n"] == 64 and results["sweep"][-1]["k"] == results["learned_set"]["k"]
    assert set(results["diagnostics"]) == {"sequence_or_bonferroni", "fixed_sequence", "adaptive_sequence", "split",
                                           "bonferroni"}


def test_verify_samples_lie_in_set_and_violations_match_rollouts():
    system = make_system("dubins3d", "reach")
    policy = load_deepreach_model(pretrained_path("dubins3d_expert_reach"), system)
    settings = VerifySettings(n=48, epsilon=0.3, beta=0.05, volume_samples=8192, iterative_rounds=2,
                              sample_size_fractions=(1.0,), seed=1)
    results = verify(policy, settings, rollout_settings=RolloutSettings(dt=0.02, chunk_size=48),
                     progress=False)
    learned = results.learned_volume.estimate
    assert 0.15 < learned < 0.26  # grid ground truth of the reach BRT: 0.198
    top = results.sweep[-1]
    assert top.level == 0.0 and top.n == 48
    base = results.baseline
    assert base.rounds <= 2 and isinstance(base.final_round_clean, bool)
    if not base.final_round_clean:
        assert base.epsilon is None  # never re-tested, no certificate


def _dubins_reach():
    system = make_system("dubins3d", "reach")
    return load_deepreach_model(pretrained_path("dubins3d_expert_reach"), system)


@pytest.mark.slow
def test_verify_early_exit_gives_identical_results():
    policy = _dubins_reach()
    settings = VerifySettings(n=96, epsilon=0.3, beta=0.05, volume_samples=4096, iterative_rounds=1,
                              sample_size_fractions=(1.0,), seed=2)
    rs = RolloutSettings(dt=0.02, chunk_size=32)
    fast = verify(policy, settings, rollout_settings=rs, progress=False)
    full = verify(policy, VerifySettings(**{**settings.__dict__, "early_exit": False}), rollout_settings=rs,
                  progress=False)
    assert fast.sweep == full.sweep and fast.certificate == full.certificate
    assert fast.baseline == full.baseline
    assert fast.learned_set.k == full.learned_set.k


def test_verify_reuses_given_box_rollouts_for_the_iterative_first_round():
    policy = _dubins_reach()
    system = policy.system
    settings = VerifySettings(n=16, epsilon=0.3, beta=0.05, volume_samples=4096, iterative_rounds=1,
                              sample_size_fractions=(1.0,))
    rs = RolloutSettings(dt=0.02, chunk_size=16)
    m = 40  # the round needs iterative_sample_size(0.3, 0.05) = 9
    states = np.asarray(system.sample_test_box(jax.random.PRNGKey(9), m))
    # flags deliberately not the rollouts' own: every state "unsafe" -> round 0 counts all of them
    out = verify(policy, settings, rollout_settings=rs, progress=False,
                 box_rollouts=(states, np.ones(m, bool)))
    base = out.baseline
    assert base.n == 9 and base.k_per_round == (9,)
    # the level moves just beyond the most extreme of the first 9 states' values (reach: min V)
    values = chunked_values(policy, 1.0, states[:9])
    assert base.level == np.nextafter(float(np.min(values)), -np.inf)
    # a second round is not drawn from a set below iterative_min_volume (here: any set but the box)
    small = verify(policy, dataclasses.replace(settings, iterative_rounds=2, iterative_min_volume=0.999),
                   rollout_settings=rs, progress=False, box_rollouts=(states, np.ones(m, bool)))
    assert small.baseline.k_per_round == (9,) and "below min_volume 0.999" in small.baseline.note
    # too few given states: the round is drawn and rolled out afresh
    fresh = verify(policy, settings, rollout_settings=rs, progress=False,
                   box_rollouts=(states[:5], np.ones(5, bool)))
    assert fresh.baseline.k_per_round[0] < 9


def test_verify_takes_sweep_samples_from_given_box_rollouts_inside_the_set(monkeypatch):
    policy = _dubins_reach()
    system = policy.system
    settings = VerifySettings(n=16, epsilon=0.3, beta=0.05, volume_samples=4096, iterative_rounds=0,
                              sample_size_fractions=(1.0,))
    rs = RolloutSettings(dt=0.02, chunk_size=16)
    states = np.asarray(system.sample_test_box(jax.random.PRNGKey(9), 400))
    inside = np.flatnonzero(chunked_values(policy, 1.0, states) <= 0.0)
    assert inside.size >= 16  # reach set: about a fifth of the box

    def no_rollouts(*args, **kwargs):
        raise AssertionError("enough given rollouts lie inside S_0: none may be drawn afresh")

    with monkeypatch.context() as m:
        m.setattr("reachjax.verification._rollout_violations", no_rollouts)
        out = verify(policy, settings, rollout_settings=rs, progress=False,
                     box_rollouts=(states, np.ones(400, bool)))
    # flags deliberately all "unsafe": the sweep counts exactly the given ones
    assert out.learned_set.samples_from_box_rollouts == 16 and out.learned_set.k == 16
    # too few inside: the given ones first, fresh draws fill up; the fresh part is the same
    # draws whatever the given flags say, so the counts differ by exactly the reused ones
    few = inside[5] + 1
    runs = [verify(policy, settings, rollout_settings=rs, progress=False,
                   box_rollouts=(states[:few], np.full(few, flag))) for flag in (True, False)]
    assert [r.learned_set.samples_from_box_rollouts for r in runs] == [6, 6]
    assert runs[0].learned_set.k - runs[1].learned_set.k == 6
    assert runs[0].learned_set.n == runs[1].learned_set.n == 16
    with pytest.raises(ValueError, match="box_rollouts unsafe flags must be a bool array"):
        verify(policy, settings, rollout_settings=rs, progress=False,
               box_rollouts=(states, np.ones(399, bool)))


@pytest.mark.parametrize("field,value,match", [
    ("epsilon", 1.5, "epsilon must be a float in"), ("beta", 0.0, "beta must be a float in"),
    ("n", 0, "n must be a positive integer"), ("selection", "best", "selection must be one of")])
def test_bad_verify_settings(field, value, match):
    kwargs = dict(n=10, epsilon=0.1, beta=0.1)
    kwargs[field] = value
    with pytest.raises(ValueError, match=match):
        VerifySettings(**kwargs)


@pytest.mark.slow
def test_verify_killed_at_three_points_resumes_to_the_uninterrupted_results(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    ckpt = str(pretrained_path("dubins3d_expert_avoid"))

    def command(out, *extra):
        return [sys.executable, "-m", "reachjax", "verify", "--system", "dubins3d", "--mode", "avoid",
                "--checkpoint", ckpt, "--n", "1200", "--epsilon", "0.05", "--beta", "0.01", "--seed", "4",
                "--volume-samples", "20000", "--iterative-rounds", "1", "--dt", "0.02", "--chunk-size", "64",
                "--save-every", "100", "--no-progress", "--out", str(out), *extra]

    def killed_when(out, ready):
        proc = subprocess.Popen(command(out, "--resume"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 300
        while not ready() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        return proc.returncode

    def load(out):
        results = json.loads((out / "results.json").read_text())
        results.pop("timings")
        return results

    reference = tmp_path / "ref"
    subprocess.run(command(reference), check=True, capture_output=True, timeout=600)
    out = tmp_path / "run"
    blocks = lambda: len(list((out / ".rollouts").glob("*.npz"))) if (out / ".rollouts").is_dir() else 0
    assert killed_when(out, lambda: blocks() >= 1) == -signal.SIGKILL
    first = blocks()
    assert killed_when(out, lambda: blocks() >= first + 4) == -signal.SIGKILL
    assert not (out / "results.json").exists()
    assert killed_when(out, lambda: (out / "results.json").exists()) == -signal.SIGKILL  # during the figures
    subprocess.run(command(out, "--resume"), check=True, capture_output=True, timeout=600)
    assert load(out) == load(reference)
    assert not list(out.glob("*.tmp")) and not list(out.glob(".*.tmp"))


def test_verify_refuses_inputs_that_do_not_belong_together():
    reach = _dubins_reach()
    avoid = load_deepreach_model(pretrained_path("dubins3d_expert_avoid"),
                                 make_system("dubins3d", "avoid"))
    air = rj_value_function(make_system("air3d"))
    settings = VerifySettings(n=16, epsilon=0.3, beta=0.05, volume_samples=1024, iterative_rounds=0)
    for policy, set_value in ((avoid, reach), (avoid, air)):
        with pytest.raises(ValueError, match="must belong to one problem"):
            verify(policy, settings, set_value=set_value, progress=False)
    with pytest.raises(ValueError, match=r"rj\.Value"):
        verify((reach.model, reach.params), settings, progress=False)
    outside = np.full((4, 3), 5.0, np.float32)
    with pytest.raises(ValueError, match="must lie in the test box"):
        verify(reach, settings, progress=False, box_rollouts=(outside, np.zeros(4, bool)))
    with pytest.raises(TypeError, match=r"engine must be an rj\.Engine"):  # where work runs: an Engine, not a count
        verify(reach, settings, progress=False, engine=4)


def rj_value_function(system):
    from reachjax.value.base import ValueFunction

    return ValueFunction(system, lambda t, x: x[0], takes_params=False, name="plane")


def test_an_empty_learned_set_is_a_verification_with_nothing_certified():
    from reachjax.value.base import ValueFunction

    system = make_system("dubins3d", "avoid")
    never = ValueFunction(system, lambda t, x: -1.0 - x[0] ** 2, takes_params=False, name="never safe")
    result = verify(never, VerifySettings(n=16, epsilon=0.3, beta=0.05, volume_samples=512, iterative_rounds=0),
                    progress=False)
    assert result.empty and "estimated volume 0" in result.empty_note
    assert not result.certificate.certified and result.certificate.volume.estimate == 0.0
    assert result.learned_set is None and result.certificate.note == result.empty_note


def _cached_flags(directory, states, calls):
    from reachjax.simulate.cache import RolloutCache

    def compute(block):
        calls.append(len(block))
        return block[:, 0] > 0.5, block[:, 1] > 0.9

    return RolloutCache(directory, block=4).flags(compute, "policy|settings", states, progress=False)


@pytest.mark.parametrize("damage", ["truncated", "empty", "garbage", "wrong_length", "wrong_dtype", "no_array"])
def test_resume_over_a_damaged_block_recomputes_it(tmp_path, damage):
    import warnings

    from reachjax.util.files import atomic_save_npz
    from reachjax.util.fingerprint import fingerprint
    from reachjax.util.safe_load import load_npz

    states = np.random.default_rng(0).random((10, 3)).astype(np.float32)
    reference = _cached_flags(tmp_path / "ref", states, [])
    _cached_flags(tmp_path / "run", states, [])  # blocks of 4, 4 and 2 states saved
    path = tmp_path / "run" / f"{fingerprint('policy|settings', states[4:8])}.npz"
    good = load_npz(path)
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[:path.stat().st_size // 2])
    elif damage == "empty":
        path.write_bytes(b"")
    elif damage == "garbage":
        path.write_bytes(b"\x00garbage" * 50)
    elif damage == "wrong_length":
        atomic_save_npz(path, unsafe=np.zeros(3, bool), nonfinite=np.zeros(3, bool))
    elif damage == "wrong_dtype":
        atomic_save_npz(path, unsafe=np.zeros(4, np.float32), nonfinite=np.zeros(4, bool))
    else:
        atomic_save_npz(path, unsafe=np.zeros(4, bool))
    calls = []
    with pytest.warns(RuntimeWarning, match=f"rollout cache block {re.escape(str(path))} is damaged"):
        resumed = _cached_flags(tmp_path / "run", states, calls)
    assert calls == [4]  # only the damaged block is rolled out again
    for got, want in zip(resumed, reference, strict=True):
        np.testing.assert_array_equal(got, want)
    assert {k: v.tolist() for k, v in load_npz(path).items()} == {k: v.tolist() for k, v in good.items()}
    calls = []
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = _cached_flags(tmp_path / "run", states, calls)
    assert calls == [] and all(np.array_equal(a, b) for a, b in zip(again, reference, strict=True))


TUBE_SETTINGS = VerifySettings(n=400, epsilon=0.3, beta=0.05, volume_samples=4096, iterative_rounds=0,
                               sample_size_fractions=(1.0,))
CLOCK_RS = RolloutSettings(dt=0.05, chunk_size=64)


def _round_trip(result):
    text = json.loads(json.dumps(result.to_json()))
    assert json.loads(json.dumps(Verification.from_json(text).to_json())) == text


def test_pooled_pairs_run_for_their_own_time_to_go_and_cover_the_range():
    result = verify(CLOCK, TUBE_SETTINGS, rollout_settings=CLOCK_RS, progress=False, times=TubeTimes.pooled(0.05),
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
    result = verify(CLOCK, dataclasses.replace(TUBE_SETTINGS, n=64), rollout_settings=CLOCK_RS, progress=False,
                    times=TubeTimes.pooled(0.52, 0.8), return_samples=True)
    assert result.tube.times == (0.55, 0.8) and result.tube.grid_times == 6
    assert result.samples["time_to_go"].min() >= np.float32(0.55) - 1e-6
    assert result.samples["violations"].all()  # every pair runs >= 0.55 s


def test_per_slice_certificates_each_at_beta_over_m():
    result = verify(CLOCK, TUBE_SETTINGS, rollout_settings=CLOCK_RS, progress=False,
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
    a = verify(CLOCK, TUBE_SETTINGS, rollout_settings=CLOCK_RS, progress=False)
    b = verify(CLOCK, TUBE_SETTINGS, rollout_settings=CLOCK_RS, progress=False, times=None)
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
        verify(CLOCK, TUBE_SETTINGS, rollout_settings=CLOCK_RS, progress=False, times=TubeTimes.per_slice([0.33]))
    with pytest.raises(TypeError, match=r"rj\.TubeTimes"):
        verify(CLOCK, TUBE_SETTINGS, rollout_settings=CLOCK_RS, progress=False, times=(0.1, 1.0))
    with pytest.raises(ValueError, match="exceeds the system's t_max"):
        verify(CLOCK, TUBE_SETTINGS, rollout_settings=CLOCK_RS, progress=False, times=TubeTimes.pooled(0.1, 2.0))
    assert TubeCertificate("pooled", (0.1, 1.0), 0.05, 19, "none", 0.1, 0.1).guarantee.startswith("with confidence")
