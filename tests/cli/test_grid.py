"""``python -m reachjax ground-truth`` and ``compare``: the round trip and one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from reachjax.cli import main
from reachjax.grid import solve as G
from reachjax.systems import make_system
from reachjax.zoo import pretrained_path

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
