"""``python -m reachjax train``: an ``--out`` that is a file is a one-line error."""

from __future__ import annotations

from reachjax.cli import main


def _one_line_error(capsys, *fragments):
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1, err
    for fragment in fragments:
        assert fragment in err, err
    assert "Traceback" not in err and "allow_pickle" not in err
    return err


def test_train_into_an_existing_file_is_a_one_line_error(tmp_path, capsys):
    (tmp_path / "run").write_text("notes")
    assert main(["train", "--system", "dubins3d", "--out", str(tmp_path / "run"), "--steps", "1",
                 "--no-progress"]) == 2
    _one_line_error(capsys, f"--out {tmp_path / 'run'} exists and is not a directory")
    assert (tmp_path / "run").read_text() == "notes"
