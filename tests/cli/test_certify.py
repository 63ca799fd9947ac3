"""``python -m reachjax certify``: exact counts, one-line errors, the JSON it prints."""

from __future__ import annotations

import json

import pytest

from reachjax.cli import main
from reachjax.cli import main as cli_main


def _one_line_error(capsys, *fragments):
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1, err
    for fragment in fragments:
        assert fragment in err, err
    assert "Traceback" not in err and "allow_pickle" not in err
    return err


def test_certify_needs_at_least_one_rollout(capsys):
    assert main(["certify", "--n", "0", "--k", "0", "--beta", "0.1"]) == 2
    _one_line_error(capsys, "--n must be at least 1")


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
