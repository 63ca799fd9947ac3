"""``python -m reachjax pretrained``: the shipped names, listed and accepted as ``pretrained:NAME``."""

from __future__ import annotations

import numpy as np
import pytest

import reachjax as rj
from reachjax.cli import main

NAMES = ("multivehicle_avoid", "dubins3d_expert_avoid", "dubins3d_expert_reach", "dubins3d_poor_avoid")


def test_command_line_lists_and_accepts_pretrained_names(tmp_path, capsys):
    assert main(["pretrained"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split("\t") for line in lines] == [[n, str(rj.pretrained_path(n))] for n in NAMES]
    with pytest.raises(SystemExit) as info:  # an argument error, before any work
        main(["verify", "--system", "dubins3d", "--checkpoint", "pretrained:nope", "--n", "10", "--epsilon", "0.1",
              "--beta", "0.1", "--out", str(tmp_path / "v")])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--checkpoint: unknown pretrained network 'nope'" in err and "multivehicle_avoid" in err
    assert not (tmp_path / "v").exists()
    shipped = rj.pretrained_path("dubins3d_expert_avoid")  # never an output, under either spelling
    before = shipped.read_bytes()
    np.savez(tmp_path / "in.npz", states=np.zeros((2, 3), np.float32))
    assert main(["rollout", "--system", "dubins3d", "--checkpoint", "pretrained:dubins3d_expert_avoid",
                 "--states", str(tmp_path / "in.npz"), "--out", str(shipped)]) == 2
    assert "is also an input" in capsys.readouterr().err and shipped.read_bytes() == before
