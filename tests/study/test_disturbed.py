"""The disturbed-system study (``reachjax.study.disturbed``, ``experiments/air3d.py``) on its smoke preset."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from experiments import air3d
from reachjax.study.disturbed import DisturbedStudy, run_disturbed_study
from reachjax.systems import make_system
from reachjax.verification import VerifySettings

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_smoke_study_trains_solves_certifies_checks_and_draws(tmp_path):
    study = air3d.build("smoke", "air3d")
    assert study.tube_times == (0.56, 1.1)  # 0.55 s snapped to the 0.02 s Euler grid and study.system.name == "air3d"
    result = run_disturbed_study(study, tmp_path, progress=False)
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["study"] == "air3d" and [r["disturbance"] for r in saved["rows"]] == ["learned", "adversarial"]
    assert 0 < saved["grid"]["brt_fraction"] < 1 and saved["grid"]["resolution"] == 21
    for i, row in enumerate(result.rows):
        assert row.learned_set_truly_unsafe is not None and row.learned_set_truly_unsafe.n == study.truth_states
        if row.certificate.certified:
            u = row.truly_unsafe
            assert u is not None and u.n == study.truth_states and u.fraction == u.count / u.n
            assert u.lower <= u.fraction <= u.upper
            assert saved["rows"][i]["truly_unsafe"] == dataclasses.asdict(u)
        else:
            assert row.truly_unsafe is None
    learned, adversarial = result.rows
    # the adversarial flags are the learned rollout's or the search's: never fewer violations
    assert adversarial.learned_k >= learned.learned_k and adversarial.learned_n == learned.learned_n
    row = learned
    assert [t["time"] for t in saved["tube"]] == [0.56, 1.1]
    assert all(0 <= t["grid_safe_fraction"] <= 1 for t in saved["tube"])
    assert saved["tube"][-1]["grid_safe_fraction"] == pytest.approx(1 - saved["grid"]["brt_fraction"], abs=1e-9)
    assert "Bonferroni" in saved["tube_guarantee"]
    assert (tmp_path / saved["figures"]["certified_sets"]).read_bytes()[:8] == PNG
    assert list(saved["step_seconds"]) == ["train", "grid", "verify_learned", "verify_adversarial", "tube",
                                         "figures"]
    # a rerun reuses the training run and the grid tube
    again = run_disturbed_study(study, tmp_path, progress=False)
    assert again.step_seconds["grid"] < result.step_seconds["grid"]
    assert again.rows[0].certificate.to_json() == row.certificate.to_json()


def test_a_study_refuses_a_system_without_disturbance_and_unknown_models():
    settings = VerifySettings(n=10, epsilon=0.1, beta=0.1)
    with pytest.raises(ValueError, match="avoid system with a disturbance"):
        DisturbedStudy("d", make_system("dubins3d"), settings)
    with pytest.raises(ValueError, match="disturbances must be one or more of"):
        DisturbedStudy("d", make_system("air3d"), settings, disturbances=("worst",))
    with pytest.raises(ValueError, match="tube_fractions"):
        DisturbedStudy("d", make_system("air3d"), settings, tube_fractions=(1.0, 0.5))
    with pytest.raises(ValueError, match="unknown disturbed study"):
        air3d.build("smoke", "dubins3d")
    assert np.isclose(air3d.build("quick", "dubins3d_wind").tube_times, (0.25, 0.5, 0.75, 1.0)).all()


def test_the_named_presets_hold_the_values_the_committed_runs_used():
    quick = DisturbedStudy.preset("quick", "dubins3d_wind")
    assert (quick.verify.n, quick.verify.epsilon, quick.verify.beta, quick.verify.volume_samples) == (
        3000, 1e-2, 1e-6, 100_000)
    assert quick.verify.iterative_rounds == 0 and quick.verify.sample_size_fractions == (1.0,)
    assert quick.tube_verify is not None and quick.tube_verify.volume_samples == 50_000
    assert (quick.grid_resolution, quick.grid_accuracy, quick.truth_states) == (51, "high", 20_000)
    assert quick.tube_fractions == (0.25, 0.5, 0.75, 1.0) and quick.rollout.dt == 0.005
    assert (quick.adversary.segments, quick.adversary.restarts, quick.adversary.iterations) == (4, 2, 8)
    assert dict(quick.train_overrides)["hidden_features"] == 64 and dict(quick.train_overrides)["num_steps"] == 1600
    assert quick.slice.state == (0.0, 0.0, 0.0) and DisturbedStudy.preset("smoke").slice.state == (0.0, 0.0, 2.0)
    smoke = DisturbedStudy.preset("smoke", "air3d", disturbances=("learned",))
    assert (smoke.verify.n, smoke.grid_resolution, smoke.truth_states, smoke.disturbances) == (
        300, 21, 500, ("learned",))
    assert air3d.build("quick", "air3d") == DisturbedStudy.preset("quick", "air3d")
    with pytest.raises(ValueError, match="unknown preset 'paper'"):
        DisturbedStudy.preset("paper")
    with pytest.raises(ValueError, match="unknown disturbed study 'dubins3d'"):
        DisturbedStudy.preset("quick", "dubins3d")
