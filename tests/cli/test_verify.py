"""``python -m reachjax verify`` as an adversarial user meets it: arguments checked before any work,
``--out``, ``--resume`` and ``--force``, bounded work, the plan of rollouts, one-line errors."""

from __future__ import annotations

import contextlib
import json
import sys

import numpy as np
import pytest

from reachjax.cli import main

DUBINS = ["--system", "dubins3d", "--mode", "avoid"]


def _ckpt(name="dubins3d_expert_avoid"):
    return f"pretrained:{name}"  # a shipped network (reachjax.zoo)


def _one_line_error(capsys, *fragments):
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1, err
    for fragment in fragments:
        assert fragment in err, err
    assert "Traceback" not in err and "allow_pickle" not in err
    return err


@pytest.mark.parametrize("extra,fragment", [
    (["--iterative-rounds", "-3"], "iterative_rounds must be a non-negative integer"),
    (["--iterative-min-volume", "1.5"], "--iterative-min-volume must be a fraction of the test box in [0, 1)"),
    (["--iterative-min-volume", "nan"], "--iterative-min-volume must be a fraction of the test box in [0, 1)"),
    (["--seed", str(2 ** 64)], "seed must be an integer in [0, 2**63)"),
    (["--n", "0"], "n must be a positive integer"),
    (["--n", "200000000"], "more than 100,000,000"),
    (["--angle-alpha-factor", "0"], "angle_alpha_factor must be a positive finite number"),
    (["--angle-alpha-factor", "nan"], "angle_alpha_factor must be a positive finite number"),
])
def test_verify_arguments_are_validated_before_any_work(tmp_path, capsys, extra, fragment):
    args = ["verify", *DUBINS, "--checkpoint", _ckpt(), "--n", "10", "--epsilon", "0.1", "--beta", "0.1",
            "--out", str(tmp_path / "v"), "--no-progress"]
    # later flags win: each case overrides one of the valid ones
    assert main([*args, *extra]) == 2
    _one_line_error(capsys, fragment)


def test_verify_refuses_a_non_empty_out_and_a_locked_one(tmp_path, capsys, lock_held_by_another_process):
    out = tmp_path / "v"
    out.mkdir()
    (out / "results.json").write_text("{}")
    args = ["verify", *DUBINS, "--checkpoint", _ckpt(), "--n", "10", "--epsilon", "0.1", "--beta", "0.1",
            "--out", str(out), "--no-progress"]
    assert main(args) == 2
    _one_line_error(capsys, "already holds results", "--resume", "--force")
    with lock_held_by_another_process(out) as holder:
        assert main([*args, "--resume"]) == 2
        _one_line_error(capsys, f"in use by another run (held by pid {holder.pid} on host")


@pytest.mark.slow
def test_verify_without_matplotlib_saves_the_results_and_names_the_extra(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)          # as if the plots extra were absent
    monkeypatch.setitem(sys.modules, "matplotlib.pyplot", None)
    out = tmp_path / "v"
    assert main(["verify", *DUBINS, "--checkpoint", _ckpt(), "--n", "40", "--epsilon", "0.2", "--beta", "0.1",
                 "--volume-samples", "4000", "--iterative-rounds", "0", "--dt", "0.05", "--chunk-size", "64",
                 "--out", str(out), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "no figures drawn" in err and "reachjax[plots]" in err
    results = json.loads((out / "results.json").read_text())
    assert results["learned_set"]["n"] == 40 and not list(out.glob("*.png"))
    with np.load(out / "samples.npz") as samples:
        assert samples["states"].shape == (40, 3) and samples["violations"].sum() == results["learned_set"]["k"]


@pytest.mark.parametrize("extra,fragments", [
    (["--volume-samples", "1e11"], ["--volume-samples 100,000,000,000", "about 400 GB", "more than 100,000,000",
                                    "--force"]),
    (["--dt", "1e-9"], ["--dt 1e-09 over a horizon of 1 s plans 1,000,000,000 Euler steps per rollout",
                        "the limits are 1,000,000 per rollout", "--force"]),
])
def test_verify_refuses_unbounded_work_with_an_estimate(tmp_path, capsys, extra, fragments):
    args = ["verify", *DUBINS, "--checkpoint", _ckpt(), "--n", "10", "--epsilon", "0.1", "--beta", "0.1",
            "--out", str(tmp_path / "v"), "--no-progress", "--iterative-rounds", "0"]
    assert main([*args, *extra]) == 2
    _one_line_error(capsys, *fragments)
    assert not (tmp_path / "v").exists() or not any((tmp_path / "v").iterdir())


def test_force_removes_exactly_what_reachjax_wrote(tmp_path, capsys):
    out = tmp_path / "v"
    args = ["verify", *DUBINS, "--checkpoint", _ckpt(), "--n", "40", "--epsilon", "0.3", "--beta", "0.1",
            "--volume-samples", "2048", "--iterative-rounds", "0", "--dt", "0.05", "--chunk-size", "64",
            "--falsify-budget", "64", "--falsify-method", "uniform", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    capsys.readouterr()
    assert (out / "counterexamples.npz").is_file() and (out / "fig1_sweep.png").is_file()
    (out / "fig_thesis.png").write_bytes(b"a user's figure")
    (out / "notes.txt").write_text("mine")
    at = args.index("--falsify-budget")
    no_falsify = args[:at] + args[at + 4:]
    assert main([*no_falsify, "--force", "--no-figures"]) == 0
    assert (out / "fig_thesis.png").read_bytes() == b"a user's figure" and (out / "notes.txt").read_text() == "mine"
    assert not (out / "counterexamples.npz").exists() and not (out / "falsification.json").exists()
    assert not (out / "fig1_sweep.png").exists()  # this run drew no figures: none of the old ones remain
    assert (out / "results.json").is_file() and json.loads((out / "results.json").read_text())["falsification"] is None


def test_verify_says_why_nothing_was_certified(tmp_path, capsys):
    # the system is read from the shipped network's settings; 20 rollouts cannot certify epsilon = 1e-4
    assert main(["verify", "--checkpoint", _ckpt(), "--n", "20", "--epsilon", "1e-4", "--beta", "1e-6",
                 "--iterative-rounds", "0", "--volume-samples", "1000", "--dt", "0.05", "--no-figures",
                 "--no-progress", "--out", str(tmp_path / "v")]) == 0
    captured = capsys.readouterr()
    printed = json.loads(captured.out)
    note = printed["certificate"]["note"]
    assert not printed["certificate"]["certified"] and "needs at least 138,149 samples" in note, note
    assert f"verify: nothing certified: {note}" in captured.err.splitlines()


def _single_error_line(capsys, *fragments):
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1, err
    for fragment in fragments:
        assert fragment in err, err
    return err


def _verify_args(out, *extra):
    return ["verify", *DUBINS, "--checkpoint", "pretrained:dubins3d_expert_avoid", "--n", "10", "--epsilon", "0.1",
            "--beta", "0.1", "--volume-samples", "2000", "--iterative-rounds", "0", "--no-figures",
            "--no-progress", "--out", str(out), *extra]


def test_verify_checks_the_output_directory_again_under_the_lock(tmp_path, capsys, monkeypatch):
    """A run that ended between the emptiness check and the lock is never overwritten."""
    from reachjax.util import files

    out = tmp_path / "v"
    real = files.directory_lock

    @contextlib.contextmanager
    def another_run_finished_first(path):
        (out / "results.json").write_text('{"first": true}')  # the other run, done before we got the lock
        with real(path) as held:
            yield held

    monkeypatch.setattr(files, "directory_lock", another_run_finished_first)
    assert main(_verify_args(out)) == 2
    _single_error_line(capsys, "already holds results")
    assert json.loads((out / "results.json").read_text()) == {"first": True}
    assert sorted(p.name for p in out.iterdir()) == ["results.json"]


@pytest.mark.slow
def test_iterative_sizes_are_not_computed_without_rounds(tmp_path, capsys):
    assert main(_verify_args(tmp_path / "v", "--epsilon", "1e-320")) == 2
    err = capsys.readouterr().err  # planned without the baseline's size; the certificate then says why
    assert "verify: up to 10 rollouts (10 from the learned set, no iterative rounds)" in err, err
    assert "OverflowError" not in err and "Traceback" not in err and "error: min_samples" in err, err


PRE_JAX = """
import contextlib, io, json, sys
from reachjax.cli import main
runs = []
for extra in {cases!r}:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main({base!r} + extra)
    runs.append([code, err.getvalue()])
print(json.dumps({{"runs": runs, "jax": any(m == "jax" or m.startswith("jax.") for m in sys.modules)}}))
"""


def test_verify_range_errors_come_before_jax_is_imported(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    cases = [["--epsilon", "1.5"], ["--beta", "0"], ["--n", "0"], ["--iterative-rounds", "-1"], ["--dt", "-0.1"],
             ["--seed", "-3"], ["--resume", "--force"]]
    base = ["verify", "--checkpoint", "pretrained:dubins3d_expert_avoid", "--n", "20", "--epsilon", "0.1",
            "--beta", "0.1", "--out", str(tmp_path / "never")]
    done = subprocess.run([sys.executable, "-c", PRE_JAX.format(cases=cases, base=base)], capture_output=True,
                          text=True, timeout=120, cwd=Path(__file__).resolve().parents[2])
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert not report["jax"]
    errors = [err.strip() for code, err in report["runs"] if code == 2]
    assert len(errors) == len(cases), report
    for fragment, err in zip(["--epsilon must be a number in (0, 1); got 1.5", "--beta must be a number in (0, 1)",
                              "--n: n must be a positive integer",
                              "--iterative-rounds: iterative_rounds must be a non-negative",
                              "--dt must be a positive finite number", "--seed: seed must be an integer in [0, 2**63)",
                              "--resume and --force contradict each other"], errors, strict=True):
        assert err.startswith("error: ") and fragment in err, (fragment, err)
    assert not (tmp_path / "never").exists()


def test_default_iterative_rounds_are_sized_from_n():
    from argparse import Namespace

    from reachjax.certificates.scenario import iterative_sample_size
    from reachjax.cli import plan_verify

    def args(**kw):
        return Namespace(**{"n": 20, "epsilon": 1e-5, "beta": 1e-3, "iterative_rounds": None, "falsify_budget": 0,
                            "force": False, **kw})

    per_round = int(iterative_sample_size(1e-5, 1e-3))
    assert per_round > 100_000
    plan = plan_verify(args())  # 5 rounds would be ~170,000 times --n: none, and it says so
    assert (plan.rounds, plan.total) == (0, 20)
    assert plan.describe() == (f"up to 20 rollouts (20 from the learned set, no iterative rounds); the default 5 "
                               f"iterative-baseline rounds of {per_round:,} would plan {5 * per_round:,} rollouts, "
                               f"{5 * per_round / 20:,.0f} times --n; reduced to 0 (at most 100,000 rollouts), pass "
                               "--iterative-rounds 5 to run them all")
    plan = plan_verify(args(n=300_000))  # bound 3,000,000: four rounds fit
    assert plan.rounds == 3_000_000 // per_round == 4 and "reduced to" in plan.note
    plan = plan_verify(args(iterative_rounds=5))  # asked for explicitly: run as asked
    assert (plan.rounds, plan.per_round, plan.total, plan.note) == (5, per_round, 20 + 5 * per_round, "")
    assert plan.describe() == f"up to {20 + 5 * per_round:,} rollouts (20 from the learned set, 5 iterative rounds " \
                              f"of {per_round:,})"
    small = plan_verify(args(epsilon=0.1, beta=0.1))  # the baseline is small: the default stays
    assert small.rounds == 5 and small.per_round == int(iterative_sample_size(0.1, 0.1)) and not small.note


@pytest.mark.slow
def test_resume_of_a_finished_run_with_other_settings_is_refused(tmp_path, capsys):
    out = tmp_path / "v"
    assert main(_verify_args(out, "--iterative-min-volume", "0.25")) == 0
    before = (out / "results.json").read_text()
    capsys.readouterr()
    assert main(_verify_args(out, "--resume", "--epsilon", "0.2")) == 2
    _single_error_line(capsys, "holds the finished results of a run with other settings (epsilon 0.1 -> 0.2)",
                    "--force")
    assert (out / "results.json").read_text() == before
    # the same settings: resumes (recertifies from the cache)
    assert main(_verify_args(out, "--resume", "--iterative-min-volume", "0.25")) == 0
    recorded = json.loads((out / "results.json").read_text())["settings"]
    assert recorded["epsilon"] == 0.1 and recorded["iterative_min_volume"] == 0.25


@pytest.mark.slow
def test_verify_command_times_flag_records_the_tube(tmp_path, capsys):
    from reachjax.cli import main as cli_main
    from reachjax.cli.options import tube_times_arg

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
