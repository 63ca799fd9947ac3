"""``python -m reachjax rollout``: the round trip, states files, the test box, bounded work, outputs that
cannot destroy inputs."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from reachjax.cli import main
from reachjax.cli import main as cli_main
from reachjax.zoo import pretrained_path
from tests.conftest import reference_path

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


def test_cli_rollout_roundtrip_and_errors(tmp_path, capsys):
    ref = np.load(reference_path("dubins3d_expert_avoid"))
    np.savez(tmp_path / "in.npz", states=ref["states"][:8])
    ckpt = str(pretrained_path("dubins3d_expert_avoid"))
    base = ["rollout", "--system", "dubins3d", "--mode", "avoid", "--angle-alpha-factor", "1.2",
            "--checkpoint", ckpt, "--no-progress", "--chunk-size", "8"]
    args = [*base, "--states", str(tmp_path / "in.npz"), "--out", str(tmp_path / "out.npz")]
    assert cli_main(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    out = np.load(tmp_path / "out.npz")
    assert set(out.files) == {"states", "values", "costs", "unsafe"}
    assert out["unsafe"].dtype == bool and summary["n"] == 8
    np.testing.assert_allclose(out["values"], ref["values"][:8], atol=1e-5)
    # wrong dimension: multivehicle states into dubins3d
    np.savez(tmp_path / "bad.npz", states=np.zeros((4, 9)))
    assert cli_main([*base, "--states", str(tmp_path / "bad.npz"), "--out", str(tmp_path / "o.npz")]) == 2
    assert "shape (n, 3)" in capsys.readouterr().err
    # a checkpoint whose settings record another system
    mv = str(pretrained_path("multivehicle_avoid"))
    bad_ckpt = [a if a != ckpt else mv for a in args]
    assert cli_main(bad_ckpt) == 2
    assert "--system dubins3d contradicts" in capsys.readouterr().err
    # a checkpoint without settings whose layer shapes do not fit the system
    shutil.copy(mv, tmp_path / "bare.pth")
    assert cli_main([a if a != ckpt else str(tmp_path / "bare.pth") for a in args]) == 2
    assert "expects 10 inputs" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli_main([*args, "--dt", "-1"])
