"""``reachjax.cli.options``: counts written with an exponent, and a bad one as a one-line error."""

from __future__ import annotations

import pytest

from reachjax.cli import main

DUBINS = ["--system", "dubins3d", "--mode", "avoid"]


def _verify_args(out, *extra):
    return ["verify", *DUBINS, "--checkpoint", "pretrained:dubins3d_expert_avoid", "--n", "10", "--epsilon", "0.1",
            "--beta", "0.1", "--volume-samples", "2000", "--iterative-rounds", "0", "--no-figures",
            "--no-progress", "--out", str(out), *extra]


def test_a_count_written_with_an_exponent_is_accepted_and_a_bad_one_is_one_line(tmp_path, capsys):
    from reachjax import cli

    args = cli.build_parser().parse_args(_verify_args(tmp_path / "v", "--n", "1e5"))
    assert args.n == 100_000
    with pytest.raises(SystemExit) as exit_:
        main(_verify_args(tmp_path / "v", "--n", "1.5e0"))
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "usage:" not in err, err
    assert "--n must be an integer count; got '1.5e0'" in err and "--help" in err
