"""Verification pipeline and the verify command on the shipped DeepReach checkpoints."""

import json
import re
from pathlib import Path

import jax
import numpy as np
import pytest

from reachjax.cli import main as cli_main
from reachjax.simulate.rollouts import RolloutSettings
from reachjax.systems import make_system
from reachjax.value.base import chunked_values
from reachjax.value.deepreach_io import load_deepreach_model
from reachjax.verification import VerifySettings, verify
from reachjax.zoo import pretrained_path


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


def test_certify_command(capsys):
    assert cli_main(["certify", "--n", "3684118", "--k", "731", "--beta", "1e-16"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["epsilon"] == pytest.approx(2.65221987e-4, rel=1e-8)
    assert out["safety"] == pytest.approx(1 - 2.65221987e-4, rel=1e-12)
    assert out["conformal_alpha"] == 3684118 - 731 and out["conformal_beta"] == 732
    for bad in (["--n", "10", "--k", "11", "--beta", "0.1"], ["--n", "10", "--k", "2.5", "--beta", "0.1"],
                ["--n", "10", "--k", "1", "--beta", "1.5"], ["--n", "-3", "--k", "0", "--beta", "0.1"]):
        assert cli_main(["certify", *bad]) == 2
        assert "error:" in capsys.readouterr().err


def test_certify_counts_parse_exactly_above_two_to_the_53(capsys):
    n = 2 ** 53 + 1  # read through a float it became 2**53, which the certificates accept
    assert cli_main(["certify", "--n", str(n), "--k", "1", "--beta", "1e-9"]) == 2
    assert str(n) in capsys.readouterr().err  # parsed exactly, then refused by name
    assert cli_main(["certify", "--n", str(2 ** 53 - 1), "--k", "1", "--beta", "1e-9"]) == 0
    assert json.loads(capsys.readouterr().out)["n"] == 2 ** 53 - 1
    assert cli_main(["certify", "--n", "1e7", "--k", "7.0", "--beta", "1e-9"]) == 0
    assert json.loads(capsys.readouterr().out)["n"] == 10 ** 7
    for bad in ("nan", "inf", "1e400.5", "9007199254740993.5"):
        assert cli_main(["certify", "--n", bad, "--k", "0", "--beta", "0.1"]) == 2
        assert "--n must be an integer count" in capsys.readouterr().err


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


@pytest.mark.slow
def test_verification_result_saves_and_loads_with_its_samples(tmp_path):
    import reachjax as rj

    system = make_system("dubins3d", "avoid")
    policy = rj.load_value_model(pretrained_path("dubins3d_expert_avoid"), system)
    settings = VerifySettings(n=64, epsilon=0.3, beta=0.05, volume_samples=4096, iterative_rounds=0,
                              sample_size_fractions=(1.0,))
    result = verify(policy, settings, rollout_settings=RolloutSettings(dt=0.05, chunk_size=64), progress=False,
                    return_samples=True)
    assert isinstance(result, rj.Verification) and result.samples["states"].shape == (64, 3)
    assert result.samples["violations"].sum() == result.learned_set.k
    assert np.all(result.samples["values"] >= 0)  # every sweep sample lies in {V >= 0}
    rj.save_verification(result, tmp_path)
    back = rj.load_verification(tmp_path)
    assert back.certificate == result.certificate and back.to_json() == json.loads(json.dumps(result.to_json()))
    for key, value in result.samples.items():
        np.testing.assert_array_equal(back.samples[key], value)
    with pytest.raises(FileNotFoundError):
        rj.load_verification(tmp_path / "nothing")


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


SCHEMA1 = Path(__file__).parent / "data" / "schema1"


def test_a_results_file_of_schema_1_loads_as_a_verification():
    import reachjax as rj

    old = json.loads((SCHEMA1 / "results.json").read_text())
    back = rj.load_verification(SCHEMA1)
    cert = old["certified"]
    assert back.certificate.certified == cert["certified"] and back.certificate.level == cert["level"]
    assert (back.certificate.k, back.certificate.n, back.certificate.epsilon) == (cert["k"], cert["n"],
                                                                                cert["epsilon"])
    assert back.certificate.volume.estimate == cert["volume_interval"]["estimate"] == cert["volume"]
    assert back.learned_set.k == old["learned_set"]["k"] and back.learned_volume.count == old["learned_volume"]["count"]
    assert set(back.diagnostics) == set(old["procedures"])
    assert back.baseline.k_per_round == tuple(old["iterative_baseline"]["k_per_round"])
    assert back.per_level_selection is not None and not back.per_level_selection.valid
    assert len(back.sweep) == len(old["sweep"]) and back.sweep[0].k == old["sweep"][0]["k"]
    # and it writes as schema 2, which reads back to the same object
    again = rj.Verification.from_json(json.loads(json.dumps(back.to_json())))
    assert again.certificate == back.certificate and again.to_json() == json.loads(json.dumps(back.to_json()))


@pytest.mark.parametrize("edit,match", [
    (lambda d: d.update(schema_version=-1), "schema_version -1; expected an integer from 1 to 2"),
    (lambda d: d.update(schema_version=3), "schema_version 3; this reachjax reads up to 2"),
    (lambda d: d.update(schema_version="2"), "schema_version '2'"),
    (lambda d: d.pop("certified"), "not a schema-1 results file"),
])
def test_tampered_results_files_are_refused_naming_the_file(tmp_path, edit, match):
    import reachjax as rj

    data = json.loads((SCHEMA1 / "results.json").read_text())
    edit(data)
    (tmp_path / "results.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=match) as err:
        rj.load_verification(tmp_path)
    assert str(tmp_path) in str(err.value)


def test_non_standard_json_and_deep_nesting_are_refused(tmp_path):
    import reachjax as rj

    text = (SCHEMA1 / "results.json").read_text().replace('"epsilon": 0.05', '"epsilon": NaN', 1)
    (tmp_path / "results.json").write_text(text)
    with pytest.raises(ValueError, match="holds the token NaN"):
        rj.load_verification(tmp_path)
    (tmp_path / "results.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match=r"results\.json"):
        rj.load_verification(tmp_path)
    (tmp_path / "results.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="JSON object"):
        rj.load_verification(tmp_path)
def _cached_flags(directory, states, calls):
    from reachjax.simulate.cache import RolloutCache

    def compute(block):
        calls.append(len(block))
        return block[:, 0] > 0.5, block[:, 1] > 0.9

    return RolloutCache(directory, block=4).flags(compute, "policy|settings", states, progress=False)


@pytest.mark.parametrize("damage", ["truncated", "empty", "garbage", "wrong_length", "wrong_dtype", "no_array"])
def test_resume_over_a_damaged_block_recomputes_it(tmp_path, damage):
    import re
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


@pytest.mark.parametrize("text,fragment", [
    ('{"schema_version": 1, "certified": NaN}', "holds the token NaN"),
    ('{"schema_version": 1, "epsilon": -Infinity}', "holds the token -Infinity"),
    ('{"schema_version": -1}', "schema_version -1; expected an integer from 1 to 2"),
    ('{"schema_version": "1"}', "schema_version '1'; expected an integer from 1 to 2"),
    ('{"schema_version": 1.5}', "schema_version 1.5; expected an integer from 1 to 2"),
    ('{"schema_version": true}', "schema_version True; expected an integer from 1 to 2"),
    ('{"schema_version": 7}', "schema_version 7; this reachjax reads up to 2"),
    ('[["schema_version", 1]]', "must hold a JSON object at the top level, not a list"),
    ("[" * 100_000 + "]" * 100_000, "nests too deeply"),
    ('{"schema_version": 1', "is not valid JSON"),
    (b"\xff\xfe{}", "is not UTF-8 text"),
])
def test_tampered_results_files_are_clear_errors_naming_the_file(tmp_path, text, fragment):
    from reachjax.certificates.files import load_verification

    path = tmp_path / "results.json"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(ValueError) as info:
        load_verification(tmp_path)
    message = str(info.value)
    assert message.startswith(f"results file {path} ") and fragment in message and "\n" not in message, message


def _schema2():
    import reachjax as rj

    return json.loads(json.dumps(rj.load_verification(SCHEMA1).to_json()))


def _set(path, value):
    def edit(d):
        *head, last = path
        for key in head:
            d = d[key]
        d[last] = value
    return edit


def _drop(path):
    def edit(d):
        *head, last = path
        for key in head:
            d = d[key]
        del d[last]
    return edit


@pytest.mark.parametrize("edit,field", [
    (_set(("certificate", "certified"), "false"), "certificate.certified"),
    (_set(("certificate", "certified"), 1), "certificate.certified"),
    (_drop(("certificate", "certified")), "certificate.certified"),
    (_drop(("certificate", "valid")), "certificate.valid"),
    (_set(("certificate", "k"), 7.9), "certificate.k"),
    (_set(("certificate", "n"), True), "certificate.n"),
    (_set(("certificate", "epsilon"), "inf"), "certificate.epsilon"),
    (_set(("certificate", "epsilon"), "BIG"), "certificate.epsilon"),
    (_set(("certificate", "epsilon"), 5.0), "certificate.epsilon"),
    (_set(("certificate", "k"), -3), "certificate.k"),
    (_set(("certificate", "k"), 301), "certificate.k"),
    (_set(("certificate", "k"), "BIG"), "certificate.k"),
    (_set(("certificate", "volume", "estimate"), 1.7), "certificate.volume.estimate"),
    (_drop(("certificate", "volume", "low")), "certificate.volume.low"),
    (_set(("certificate", "volume", "low"), 0.95), "certificate.volume"),
    (_set(("certificate",), "x"), "certificate"),
    (_set(("certificate", "surprise"), 1), "certificate.surprise"),
    (_set(("surprise",), 1), "surprise"),
    (_set(("procedures",), {}), "procedures"),
    (_set(("certificate", "volume_interval"), {}), "certificate.volume_interval"),
    (_set(("learned_set", "k"), 400), "learned_set.k"),
    (_set(("learned_volume", "count"), 4097), "learned_volume.count"),
    (_set(("sweep", 0, "epsilon"), -0.1), "sweep[0].epsilon"),
    (_set(("baseline", "rounds"), False), "baseline.rounds"),
    (_set(("timings", "total_s"), "fast"), "timings.total_s"),
    (_set(("mode",), "sideways"), "mode"),
    (_drop(("system",)), "system"),
])
def test_a_results_field_that_does_not_fit_is_refused_by_file_and_field(tmp_path, edit, field):
    import reachjax as rj

    data = _schema2()
    edit(data)
    (tmp_path / "results.json").write_text(json.dumps(data).replace('"BIG"', "1e400"))  # JSON's overflow to inf
    with pytest.raises(ValueError) as err:
        rj.load_verification(tmp_path)
    assert str(tmp_path / "results.json") in str(err.value) and f"field {field}" in str(err.value)


@pytest.mark.parametrize("edit,field", [
    (_drop(("certified", "certified")), "certified.certified"),
    (_set(("certified", "certified"), "false"), "certified.certified"),
    (_set(("procedures", "split", "k"), 7.5), "procedures.split.k"),
    (_set(("certificate",), {}), "certificate"),
])
def test_a_schema_1_field_that_does_not_fit_is_refused(tmp_path, edit, field):
    import reachjax as rj

    data = json.loads((SCHEMA1 / "results.json").read_text())
    edit(data)
    (tmp_path / "results.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=rf"results\.json.*field {re.escape(field)}"):
        rj.load_verification(tmp_path)


def test_a_whole_number_written_as_a_float_still_reads():
    import reachjax as rj

    data = _schema2()
    data["certificate"]["k"], data["certificate"]["n"] = 0.0, 300.0
    cert = rj.Verification.from_json(data).certificate
    assert (cert.k, cert.n) == (0, 300) and type(cert.k) is int


SCHEMA2 = Path(__file__).parent / "data" / "schema2"


def test_the_settings_record_gives_back_the_typed_settings_and_keeps_unknown_entries():
    import reachjax as rj
    from reachjax.certificates.results import SettingsRecord

    for directory in (SCHEMA1, SCHEMA2):
        back = rj.load_verification(directory)
        assert isinstance(back.settings, SettingsRecord)
        assert rj.VerifySettings.from_record(back.settings) == rj.VerifySettings(
            n=300, epsilon=0.05, beta=0.01, volume_samples=4096, iterative_rounds=1, sample_size_fractions=(
                0.0625, 0.25, 1.0))
        assert rj.RolloutSettings.from_record(back.settings) == rj.RolloutSettings(dt=0.02, horizon=1.0, chunk_size=64)
        assert (back.settings.epsilon, back.settings.beta, back.settings.n, back.settings.dt) == (0.05, 0.01, 300, 0.02)
        assert back.settings["checkpoint"] == "checkpoints/dubins3d_expert_avoid.pth"  # an entry of no settings class
    data = json.loads((SCHEMA2 / "results.json").read_text())
    assert rj.Verification.from_json(data).to_json() == data  # a schema-2 file writes back byte for byte the same
    # entries a newer reachjax adds (a disturbance, a time grid) survive the round trip untouched
    data["settings"].update(disturbance={"kind": "box", "bound": [0.1, 0.2]}, times=[0.0, 0.5, 1.0])
    again = rj.Verification.from_json(json.loads(json.dumps(rj.Verification.from_json(data).to_json())))
    assert again.settings["disturbance"] == {"kind": "box", "bound": [0.1, 0.2]} and again.settings["times"] == [
        0.0, 0.5, 1.0]
    assert again.settings == data["settings"] and rj.VerifySettings.from_record(again.settings).n == 300
    record = again.settings.with_entries(n=7)
    assert record.n == 7 and again.settings.n == 300 and isinstance(record, SettingsRecord)
    record.to_json()["disturbance"]["kind"] = "edited"
    assert record["disturbance"]["kind"] == "box"  # to_json is a copy
    with pytest.raises(ValueError, match=r"settings\.epsilon"):
        rj.Verification.from_json({**data, "settings": {**data["settings"], "epsilon": "0.05"}})
    with pytest.raises(KeyError, match="no 'epsilon' entry"):
        _ = SettingsRecord({"n": 3}).epsilon
    with pytest.raises(TypeError, match="SettingsRecord or a mapping"):
        rj.VerifySettings.from_record([("n", 3)])
