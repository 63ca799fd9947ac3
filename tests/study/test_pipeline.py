"""The study pipeline (``reachjax.study.pipeline``): every study's whole pipeline with a tiny network
and tiny n; resume; fresh seeds."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import time

import numpy as np
import pytest

from experiments import dubins3d
from experiments.targets import STUDY_TARGETS
from reachjax.study.pipeline import StudyResult, policy_for, run_study
from reachjax.study.steps import refit_spread, slice_fields
from reachjax.zoo import pretrained_path

STUDIES = STUDY_TARGETS


PNG = b"\x89PNG\r\n\x1a\n"
#: the study's steps in the order they run: the keys of ``step_seconds`` and ``step_seconds_total``
STEP_NAMES = ["train", "labels", "verify_baseline", "falsify_baseline", "retrain", "verify_adjusted",
              "falsify_adjusted", "refit_spread", "pairwise_proofs", "figures"]


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(STUDIES))
def test_study_smoke_pipeline(name, tmp_path):
    study = STUDIES[name].build("smoke")
    out = tmp_path / name
    results = run_study(study, out, progress=False)
    for part in ("baseline", "adjusted"):
        verification = getattr(results, part)
        if verification.empty:  # a tiny net may learn an empty set: said, not hidden
            assert "estimated volume 0" in verification.certificate.note
            assert verification.certificate.volume.estimate == 0.0
            assert not (out / part / "results.json").exists()
            continue
        for fig in ("fig1_sweep.png", "fig2_sample_sizes.png", "fig3_beta_density.png"):
            assert (out / part / fig).read_bytes()[:8] == PNG
        on_disk = json.loads((out / part / "results.json").read_text())
        assert on_disk["certificate"] == json.loads(json.dumps(verification.certificate.to_json()))
    for fig in ("fig4_brt_slice.png", "fig5_volumes.png"):
        assert (out / fig).read_bytes()[:8] == PNG
    saved = json.loads((out / "results.json").read_text())
    s = saved["summary"]
    base_cert = saved["baseline"]["certificate"]
    assert s["baseline"]["volume"] == (base_cert["volume"]["estimate"] if base_cert["certified"] else 0.0)
    assert s["provenance"]["cpu"] and len(s["checksums"]["labels"]) == len(s["checksums"]["refit_parameters"]) == 64
    assert s["n"] == study.verify.n and s["epsilon"] == study.verify.epsilon
    assert list(s["step_seconds"]) == STEP_NAMES
    assert saved["refit_spread"] is None and s["adjusted_spread"] is None  # one refit seed: no spread
    for part in ("baseline", "adjusted"):  # the falsifier's section beside each certificate
        section = saved[part]["falsification"]
        if section is not None:
            with np.load(out / part / "counterexamples.npz") as found:
                assert section["counterexamples"] == len(found["states"])
            assert section["rollouts"] == study.falsify.budget and section["unconfirmed"] == 0
    assert "falsification" not in saved and s["falsification"] == {p: saved[p]["falsification"] for p in (
        "baseline", "adjusted")}  # stored once, in each tube's verification (the summary is its table)
    assert json.loads(json.dumps(StudyResult.from_json(saved).to_json())) == saved
    if saved["baseline"]["falsification"] and saved["baseline"]["falsification"]["counterexamples"]:
        assert (out / "fig7_counterexample.png").read_bytes()[:8] == PNG
    if name == "multivehicle":
        proofs = saved["pairwise_proofs"]
        assert proofs["check"]["learned_policy_unsafe"] == proofs["check"]["checked"]
        assert proofs["volumes"]["learned_set"]["box"]["total"] == study.verify.volume_samples
    assert 0 <= sum(s["step_seconds"].values()) <= s["wall_time_s"] + 0.5
    # the data behind the slice figure is the policy's value on the slice
    policy = policy_for(study, out, progress=False)
    _, _, (values,), _, _ = slice_fields([policy], study.slice)
    np.testing.assert_allclose(np.load(out / "figure_data.npz")["baseline_values"], values, atol=1e-6)


@pytest.mark.slow
def test_study_rerun_resumes_without_recomputing(tmp_path):
    study = dubins3d.build("smoke")
    out = tmp_path / "d"
    run_study(study, out, progress=False)
    stamps = {p: os.stat(out / p).st_mtime_ns for p in
              ("labels.npz", "baseline/summary.json", "adjusted/summary.json", "retrain/history.json")}
    steps = sorted(os.listdir(out / "train" / "checkpoints"))
    again = run_study(study, out, progress=False)
    assert {p: os.stat(out / p).st_mtime_ns for p in stamps} == stamps
    assert sorted(os.listdir(out / "train" / "checkpoints")) == steps
    assert json.loads(json.dumps(again.summary()["baseline"])) == json.loads(
        (out / "results.json").read_text())["summary"]["baseline"]
    # nothing recomputed: the rerun's labels, verifications and refit take no time
    cached = again.step_seconds
    assert max(cached[k] for k in ("labels", "verify_baseline", "retrain", "verify_adjusted")) < 5.0


@pytest.mark.parametrize("name", sorted(STUDIES))
def test_quick_sizes_can_certify_the_target(name):
    # each study's quick n can certify eps at beta (k = 0 needs min_samples), and its labels
    # are at least one whole-box round of the iterative baseline they double as
    from reachjax.certificates.scenario import iterative_sample_size, min_samples

    study = STUDIES[name].build("quick")
    v = study.verify
    assert (v.epsilon, v.beta) == (1e-3, 1e-16)
    assert v.n >= 1.1 * min_samples(v.epsilon, v.beta)
    assert study.retrain.num_labels >= iterative_sample_size(v.epsilon, v.beta)


def test_presets_reject_unknown_study():
    from experiments import presets

    with pytest.raises(ValueError, match="unknown study 'unicycle'"):
        presets.verify_settings("quick", "unicycle")
    with pytest.raises(ValueError, match="unknown preset"):
        presets.retrain_settings("fast", "dubins3d")


@pytest.mark.slow
def test_rerun_with_another_policy_gives_that_policys_fresh_results(tmp_path, caplog):
    """The same --out with a second checkpoint used to reuse the first one's labels and refit."""
    expert = str(pretrained_path("dubins3d_expert_avoid"))
    poor = str(pretrained_path("dubins3d_poor_avoid"))
    run_study(dubins3d.build("smoke", checkpoint=expert), tmp_path / "d", progress=False)
    with caplog.at_level(logging.INFO, logger="reachjax"):
        again = run_study(dubins3d.build("smoke", checkpoint=poor), tmp_path / "d", progress=False)
    assert "the policy differs from the one its results came from" in caplog.text
    fresh = run_study(dubins3d.build("smoke", checkpoint=poor), tmp_path / "e", progress=False)
    for part in ("baseline", "adjusted"):
        a, b = getattr(again, part).to_json(), getattr(fresh, part).to_json()
        for r in (a, b):  # wall times are not results
            r.pop("timings")
            if r.get("falsification"):
                r["falsification"].pop("wall_time_s")
        assert a == b
    assert again.retrain_history == fresh.retrain_history
    for name in ("labels.npz",):
        with np.load(tmp_path / "d" / name) as x, np.load(tmp_path / "e" / name) as y:
            for key in x.files:
                np.testing.assert_array_equal(x[key], y[key])


def test_a_seed_derives_every_random_stream():
    study = dubins3d.build("smoke")
    fresh = study.with_seed(2)
    assert (fresh.verify.seed, fresh.retrain.seed, fresh.falsify.seed) == (2, 2, 2)
    assert (study.verify.seed, study.retrain.seed) == (0, 0)


@pytest.mark.slow
def test_seeds_0_and_2_give_different_cost_labels(tmp_path):
    from reachjax.training import refit as outlier_adjusted

    study = dubins3d.build("smoke")
    policy = policy_for(study, tmp_path / "train", progress=False)
    labels = [outlier_adjusted.cost_labels(policy, study.with_seed(seed).retrain, tmp_path / f"labels{seed}.npz",
                                           study.rollout) for seed in (0, 2)]
    assert not np.array_equal(labels[0].train_states, labels[1].train_states)
    assert labels[0].train_states.shape == labels[1].train_states.shape


@pytest.mark.slow
def test_two_smoke_studies_from_nothing_agree_and_refit_seeds_give_the_spread(tmp_path):
    """Two runs from nothing on one machine (the second on the sharded engine) give the same
    adjusted certificate and checksums; refit seeds 0, 1, 2 of the same labels give three
    refits and their volumes' mean and range."""
    study = dataclasses.replace(dubins3d.build("smoke"), refit_seeds=3)
    first = run_study(study, tmp_path / "a", progress=False)
    second = run_study(dataclasses.replace(study, devices=1), tmp_path / "b", progress=False)
    assert first.adjusted.certificate.to_json() == second.adjusted.certificate.to_json()
    assert first.checksums == second.checksums and first.refit_spread == second.refit_spread
    saved = json.loads((tmp_path / "a" / "results.json").read_text())
    assert saved["summary"]["provenance"]["cpu"] == first.provenance["cpu"] != ""
    spread = saved["refit_spread"]
    rows = spread["rows"]
    assert [row["refit_seed"] for row in rows] == spread["refit_seeds"] == [0, 1, 2]
    assert len({row["refit_parameters"] for row in rows}) == 3  # three different refits
    assert rows[0]["refit_parameters"] == saved["summary"]["checksums"]["refit_parameters"]
    assert rows[0]["volume"] == first.adjusted.certificate.volume.estimate
    volumes = [row["volume"] for row in rows]
    assert spread["volumes"] == volumes and spread["min"] == min(volumes) and spread["max"] == max(volumes)
    assert spread["mean"] == pytest.approx(sum(volumes) / 3, rel=1e-12)
    assert saved["summary"]["adjusted_spread"]["mean"] == spread["mean"]
    for r in (1, 2):  # each further refit certified as the study's own adjusted tube
        on_disk = json.loads((tmp_path / "a" / "refit_spread" / f"refit_seed{r}" / "summary.json").read_text())
        assert on_disk["certificate"]["k"] == rows[r]["k"] and on_disk["study_settings"]["retrain"]["refit_seed"] == r


def test_refit_seeds_are_checked():
    with pytest.raises(ValueError, match="refit_seeds must be an integer >= 1"):
        dataclasses.replace(dubins3d.build("smoke"), refit_seeds=0)


def test_refit_spread_is_the_mean_and_range_of_the_rows():
    rows = [{"refit_seed": r, "volume": v} for r, v in enumerate((0.75, 0.70, 0.80))]
    spread = refit_spread(rows)
    assert (spread["min"], spread["max"]) == (0.70, 0.80) and spread["mean"] == pytest.approx(0.75)
    assert spread["refit_seeds"] == [0, 1, 2] and "sampling of uniform points" in spread["note"]
    with pytest.raises(ValueError, match="rows must hold at least one"):
        refit_spread([])


def _comparable(summary: dict) -> dict:
    """A study summary without what depends on the invocation (timings, machine load)."""
    drop = ("step_seconds", "wall_time_s", "provenance", "step_seconds_total", "invocations")
    return json.loads(json.dumps({k: v for k, v in summary.items() if k not in drop}))


@pytest.mark.slow
def test_a_study_interrupted_after_each_step_resumes_to_the_same_result(tmp_path, monkeypatch):
    """Interrupted right after labels, the baseline verification and the refit (each time
    resumed from the step before), the study ends with the uninterrupted run's summary; the
    long ``paper-eps`` preset runs the same steps."""
    from reachjax.study import pipeline

    study = dataclasses.replace(dubins3d.build("smoke"), falsify=None)
    whole = run_study(study, tmp_path / "whole", progress=False)
    real_step = pipeline._Pipeline.step
    for stop in ("labels", "verify_baseline", "retrain"):
        @contextlib.contextmanager
        def step(self, name, stop=stop):  # interrupted right after the step ``stop`` finished
            with real_step(self, name):
                yield
            if name == stop:
                raise KeyboardInterrupt(name)

        monkeypatch.setattr(pipeline._Pipeline, "step", step)
        with pytest.raises(KeyboardInterrupt, match=stop):
            run_study(study, tmp_path / "cut", progress=False)
    monkeypatch.setattr(pipeline._Pipeline, "step", real_step)
    real_verified = pipeline._Pipeline.verified

    def verified(self, name, *args, **kwargs):  # stopped inside a step, 0.3 s into it
        if name == "adjusted":
            time.sleep(0.3)
            raise KeyboardInterrupt("inside verify_adjusted")
        return real_verified(self, name, *args, **kwargs)

    monkeypatch.setattr(pipeline._Pipeline, "verified", verified)
    with pytest.raises(KeyboardInterrupt, match="inside"):
        run_study(study, tmp_path / "cut", progress=False)
    monkeypatch.setattr(pipeline._Pipeline, "verified", real_verified)
    resumed = run_study(study, tmp_path / "cut", progress=False)
    assert _comparable(resumed.summary()) == _comparable(whole.summary())
    assert resumed.step_seconds["retrain"] < 5.0  # the refit was not run again
    # the step times of all five invocations add up, the unfinished step's 0.3 s included
    total = resumed.summary()["step_seconds_total"]
    assert resumed.invocations == 5 and list(total) == STEP_NAMES
    assert total["retrain"] > resumed.step_seconds["retrain"]  # it ran in the third invocation
    # (``step_seconds`` is rounded to 0.1 s, hence the 0.05 s)
    assert total["verify_adjusted"] >= resumed.step_seconds["verify_adjusted"] - 0.05 + 0.3
    assert whole.invocations == 1 and whole.step_seconds_total == pytest.approx(whole.step_seconds, abs=0.11)


def test_the_paper_eps_preset_is_the_papers_epsilon_on_a_cpu():
    from experiments import presets
    from experiments.common import default_out_name
    from reachjax.certificates.scenario import iterative_sample_size, max_violations

    for name, module in sorted(STUDIES.items()):
        study = module.build("paper-eps")
        v = study.verify
        assert (v.epsilon, v.beta, v.n, v.early_exit) == (1e-4, 1e-16, 1_000_000, True)
        assert max_violations(v.n, v.epsilon, v.beta / 2) >= 25  # the two-tube rule's beta / 2 still allows k ~ 29
        assert study.retrain.num_labels >= iterative_sample_size(v.epsilon, v.beta / 2)
        assert study.retrain.selection == "certified_fraction" and study.retrain.patience is not None
        assert study.train_preset == "quick"  # trained on the CPU like quick (or the shipped network)
        assert default_out_name(name, "paper-eps") == f"{name}_paper-eps"
    assert max_violations(1_000_000, 1e-4, 1e-16) == 29 and max_violations(600_000, 1e-4, 1e-16) == 8
    assert "paper-eps" in presets.STUDY_PRESETS


def test_the_step_ledger_starts_afresh_when_the_settings_change_or_the_file_is_damaged(tmp_path, caplog):
    from reachjax.study.pipeline import _settings_key, _StepLedger
    from reachjax.systems import system_identity

    study = dubins3d.build("smoke")
    key = _settings_key(study)
    assert key == _settings_key(dataclasses.replace(study, devices=1))  # where it runs changes no result
    assert key != _settings_key(study.with_seed(5)) and key != _settings_key(dataclasses.replace(study, refit_seeds=2))
    assert key == _settings_key(study, system_identity(study.system))  # the identity passed in is the same
    path = tmp_path / "step_seconds.json"
    first = _StepLedger(path, key)
    first.add("train", 1.25)
    first.add("train", 0.5)
    again = _StepLedger(path, key)
    assert (again.invocations, again.steps) == (2, {"train": 1.75})
    assert (_StepLedger(path, "other").invocations, _StepLedger(path, "other").steps) == (1, {})
    path.write_text("{not json")
    with caplog.at_level(logging.WARNING, logger="reachjax"):
        damaged = _StepLedger(path, key)
    assert (damaged.invocations, damaged.steps) == (1, {})
    assert "step times before this invocation are lost" in caplog.text


def test_a_study_script_records_its_command_line():
    from experiments.common import _command_line

    assert _command_line(dubins3d.build, ["--seed", "3", "--out", "runs/a b"]) == \
        "python -m experiments.dubins3d --seed 3 --out 'runs/a b'"


def test_the_no_go_study_records_its_own_module_and_a_cli_run_records_what_ran(monkeypatch):
    import functools
    import sys
    import types

    from experiments import rocket_landing_nogo
    from experiments.common import _command_line

    assert _command_line(rocket_landing_nogo.build, ["--seed", "11"]) == \
        "python -m experiments.rocket_landing_nogo --seed 11"
    # a partial names no module of its own: nothing is recorded rather than "python -m functools"
    assert _command_line(functools.partial(dubins3d.build), ["--seed", "1"]) is None
    main = types.ModuleType("__main__")
    main.__spec__ = types.SimpleNamespace(name="experiments.rocket_landing_nogo")
    monkeypatch.setitem(sys.modules, "__main__", main)
    monkeypatch.setattr(sys, "argv", ["/x/rocket_landing_nogo.py", "--preset", "quick"])
    assert _command_line(functools.partial(dubins3d.build), None) == \
        "python -m experiments.rocket_landing_nogo --preset quick"
    main.__spec__ = None
    assert _command_line(dubins3d.build, None) == "python /x/rocket_landing_nogo.py --preset quick"


@pytest.mark.parametrize("given", ["1e9", "True", str(2 ** 31 + 1), "0", "2.5"])
def test_refit_seeds_are_bounded(given, capsys):
    from experiments.common import study_main

    with pytest.raises(SystemExit) as exit_:
        study_main(lambda preset, checkpoint=None: pytest.fail("built the study"), ["--refit-seeds", given])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "--refit-seeds" in err and ("at most 100" in err or "integer" in err), err


def test_a_study_result_reads_back_what_it_saved_and_the_older_layout():
    from pathlib import Path

    from reachjax.certificates.results import Verification

    data = json.loads((Path(__file__).parent.parent / "data" / "schema2" / "results.json").read_text())
    section = data.pop("falsification")
    base = Verification.from_json({**data, "falsification": None})
    adjusted = base.replace(falsification=section)
    result = StudyResult(
        study="dubins3d", baseline=base, adjusted=adjusted, adjusted_minus_baseline={"estimate": 0.0},
        retrain_history=[{"step": 5, "loss": 1.0}], pairwise_proofs=None, refit_spread=None,
        figures={"figure_4": "fig4_brt_slice.png"}, checksums={"labels": "ab", "refit_parameters": "cd"},
        settings={"beta": 0.02, "verify": {"epsilon": 0.05, "beta": 0.01, "n": 300, "seed": 0, "selection": "auto"}},
        provenance={"cpu": "x"}, step_seconds={"train": 1.5}, wall_time_s=3.0)
    saved = json.loads(json.dumps(result.to_json()))
    assert "falsification" not in saved and saved["adjusted"]["falsification"] == section  # stored once
    assert saved["summary"]["falsification"] == {"baseline": None, "adjusted": section}
    back = StudyResult.from_json(saved)
    assert json.loads(json.dumps(back.to_json())) == saved
    assert back.adjusted.certificate == adjusted.certificate and back.checksums == result.checksums
    assert (back.wall_time_s, back.step_seconds, back.retrain_history) == (3.0, {"train": 1.5}, result.retrain_history)
    # a file of the layout before: the sections at the top level, each verification's null
    older = {**saved, "falsification": {"baseline": None, "adjusted": section},
             "adjusted": {**saved["adjusted"], "falsification": None}}
    assert StudyResult.from_json(older).falsification == {"baseline": None, "adjusted": section}
    with pytest.raises(ValueError, match=r"lacks \['summary'\]"):
        StudyResult.from_json({k: v for k, v in saved.items() if k != "summary"})
