"""The command line as an adversarial user meets it: one-line errors, outputs that cannot destroy inputs."""

from __future__ import annotations

import errno
import json
import os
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


def test_out_equal_to_the_states_is_refused_and_the_input_is_intact(tmp_path, capsys):
    states = tmp_path / "x.npz"
    np.savez(states, states=np.zeros((4, 3), np.float32) + 0.5)
    before = states.read_bytes()
    args = ["rollout", *DUBINS, "--checkpoint", _ckpt(), "--states", str(states), "--no-progress"]
    assert main([*args, "--out", str(states)]) == 2
    _one_line_error(capsys, "is also an input")
    assert states.read_bytes() == before
    (tmp_path / "adir").mkdir()
    assert main([*args, "--out", str(tmp_path / "adir")]) == 2
    _one_line_error(capsys, "is not a regular file")
    os.symlink(tmp_path / "target.npz", tmp_path / "link.npz")
    assert main([*args, "--out", str(tmp_path / "link.npz")]) == 2
    _one_line_error(capsys, "symbolic link")
    assert not (tmp_path / "target.npz").exists()


@pytest.mark.parametrize("content,fragment", [
    (b"", "not a readable .npz file"),
    (b"garbage, not a zip", "not a readable .npz file"),
    ("npy", "single array (.npy)"),
    ("pickle", "pickled objects are refused"),
    ("nostates", "has no ['states'] array"),
])
def test_bad_states_files_are_one_line_errors(tmp_path, capsys, content, fragment):
    path = tmp_path / "in.npz"
    if content == "npy":
        with open(path, "wb") as f:
            np.save(f, np.zeros((3, 3)))
    elif content == "pickle":
        np.savez(path, states=np.array([{"a": 1}], dtype=object))
    elif content == "nostates":
        np.savez(path, other=np.zeros(3))
    else:
        path.write_bytes(content)
    assert main(["rollout", *DUBINS, "--checkpoint", _ckpt(), "--states", str(path),
                 "--out", str(tmp_path / "o.npz"), "--no-progress"]) == 2
    _one_line_error(capsys, fragment)


def test_states_outside_the_test_box_are_counted_and_warned(tmp_path, capsys):
    np.savez(tmp_path / "in.npz", states=np.array([[0.5, 0.5, 0.0], [3.0, 0.0, 0.0]], np.float32))
    assert main(["rollout", *DUBINS, "--checkpoint", _ckpt(), "--states", str(tmp_path / "in.npz"),
                 "--out", str(tmp_path / "o.npz"), "--no-progress", "--dt", "0.05"]) == 0
    captured = capsys.readouterr()
    assert "1 of 2 states lie outside the test box" in captured.err
    assert json.loads(captured.out.strip().splitlines()[-1])["outside_test_box"] == 1


@pytest.mark.parametrize("extra,fragment", [
    (["--iterative-rounds", "-3"], "iterative_rounds must be a non-negative integer"),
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


def test_certify_needs_at_least_one_rollout(capsys):
    assert main(["certify", "--n", "0", "--k", "0", "--beta", "0.1"]) == 2
    _one_line_error(capsys, "--n must be at least 1")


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


def test_crafted_ground_truth_and_run_config_are_one_line_errors(tmp_path, capsys):
    np.savez(tmp_path / "gt.npz", states=np.zeros((2, 2, 2, 3)), values=np.zeros((2, 2, 2)),
             system=np.asarray(json.dumps({"name": "dubins3d", "wings": 2})), resolution=np.array([2, 2, 2]))
    assert main(["compare", "--checkpoint", _ckpt(), "--ground-truth", str(tmp_path / "gt.npz")]) == 2
    _one_line_error(capsys, "does not fit the system")
    run = tmp_path / "run"
    (run / "checkpoints" / "3").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"system": {"name": "dubins3d"}, "settings": {"warp": 9}}))
    np.savez(tmp_path / "in.npz", states=np.zeros((2, 3), np.float32))
    assert main(["rollout", *DUBINS, "--checkpoint", str(run), "--states", str(tmp_path / "in.npz"),
                 "--out", str(tmp_path / "o.npz")]) == 2
    _one_line_error(capsys, "is not a reachjax training config")


def test_infinite_horizon_is_refused(tmp_path):
    with pytest.raises(SystemExit) as info:
        main(["ground-truth", *DUBINS, "--t-max", "inf", "--resolution", "9", "--out", str(tmp_path / "g.npz")])
    assert info.value.code == 2


def test_version(capsys):
    import reachjax

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0 and capsys.readouterr().out.strip() == f"reachjax {reachjax.__version__}"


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


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES])
def test_a_full_disk_or_a_refused_write_is_a_one_line_error(tmp_path, capsys, monkeypatch, code):
    np.savez(tmp_path / "in.npz", states=np.full((2, 3), 0.5, np.float32))

    def fail(fd):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(os, "fsync", fail)  # the moment the result is made durable
    out = tmp_path / "o.npz"
    assert main(["rollout", *DUBINS, "--checkpoint", _ckpt(), "--states", str(tmp_path / "in.npz"),
                 "--out", str(out), "--no-progress", "--dt", "0.05"]) == 2
    _one_line_error(capsys, os.strerror(code), str(out), errno.errorcode[code])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.npz"]  # no partial output, no temporary


def test_train_into_an_existing_file_is_a_one_line_error(tmp_path, capsys):
    (tmp_path / "run").write_text("notes")
    assert main(["train", "--system", "dubins3d", "--out", str(tmp_path / "run"), "--steps", "1",
                 "--no-progress"]) == 2
    _one_line_error(capsys, f"--out {tmp_path / 'run'} exists and is not a directory")
    assert (tmp_path / "run").read_text() == "notes"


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


def test_rollout_refuses_unbounded_work_unless_forced(tmp_path, capsys):
    from reachjax.util import limits

    np.savez(tmp_path / "in.npz", states=np.full((3, 3), 0.5, np.float32))
    args = ["rollout", *DUBINS, "--checkpoint", _ckpt(), "--states", str(tmp_path / "in.npz"),
            "--out", str(tmp_path / "o.npz"), "--no-progress"]
    assert main([*args, "--dt", "1e-9"]) == 2
    _one_line_error(capsys, "1,000,000,000 Euler steps per rollout, 3e+09 for the 3 rollouts")
    with pytest.raises(limits.WorkLimitExceeded):
        limits.check_rollout_work(limits.MAX_EULER_STEPS // 400 + 1, 1.0, 0.0025)  # in all, at the usual dt
    assert limits.check_rollout_work(10 ** 9, 1.0, 0.0025, force=True) == 4 * 10 ** 11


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
