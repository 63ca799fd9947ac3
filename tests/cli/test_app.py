"""``reachjax.cli.app``: ``--version``, and a full disk or a refused write as a one-line error."""

from __future__ import annotations

import errno
import os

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


def test_version(capsys):
    import reachjax

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0 and capsys.readouterr().out.strip() == f"reachjax {reachjax.__version__}"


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
