"""The replication's endpoint (reachjax.study.replication) on synthetic run summaries."""

import json
import sys

import numpy as np
import pytest
from scipy import stats

from reachjax.study.replication import endpoint, read_summaries, seed_row


def _summary(seed, base, adjusted):
    spread = {"volumes": list(adjusted), "mean": float(np.mean(adjusted))} if len(adjusted) > 1 else None
    return {"seed": seed, "baseline": {"volume": base}, "adjusted": {"volume": adjusted[0]}, "adjusted_spread": spread}


def test_endpoint_is_the_paired_t_and_sign_test_of_the_differences():
    rng = np.random.default_rng(3)
    base = rng.uniform(0.6, 0.75, 8)
    adj = base[:, None] + 0.02 + rng.normal(0, 0.01, (8, 3))
    out = endpoint("multivehicle", [_summary(10 + i, base[i], adj[i]) for i in range(8)])
    d = adj.mean(axis=1) - base
    assert out.seeds == tuple(range(10, 18)) and [r.seed for r in out.rows] == list(out.seeds)
    np.testing.assert_allclose([r.difference for r in out.rows], d, rtol=1e-12)
    assert out.mean_difference == pytest.approx(d.mean(), rel=1e-12)
    ref = stats.ttest_1samp(d, 0.0, alternative="greater")
    assert out.t_p_value == pytest.approx(ref.pvalue, rel=1e-9)
    se = d.std(ddof=1) / np.sqrt(8)
    assert out.lower_bound == pytest.approx(d.mean() - stats.t.ppf(0.95, 7) * se, rel=1e-12)
    assert out.gain_shown and out.sign_positive == 8 and out.sign_p_value == pytest.approx(0.5 ** 8)


def test_no_gain_is_reported_as_none_shown_and_bad_input_is_refused(tmp_path):
    rng = np.random.default_rng(4)
    rows = [_summary(10 + i, 0.7, [0.7 + rng.normal(0, 0.02)]) for i in range(8)]
    out = endpoint("dubins3d", rows)
    assert not out.gain_shown or out.lower_bound > 0
    assert out.lower_bound < out.mean_difference and out.sign_positive + out.sign_negative == 8
    assert endpoint("x", [_summary(10 + i, 0.5, [0.5]) for i in range(8)]).gain_shown is False  # all ties
    with pytest.raises(ValueError, match="at least 8 seeds"):
        endpoint("x", rows[:7])
    with pytest.raises(ValueError, match="each seed once"):
        endpoint("x", rows[:7] + rows[:1])
    with pytest.raises(ValueError, match=r"results\.json summary"):
        seed_row({"seed": 1})
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"summary": rows[0]}))
    assert read_summaries([path]) == [rows[0]]
    path.write_text(json.dumps({"other": 1}))
    with pytest.raises(ValueError, match="no 'summary'"):
        read_summaries([path])


def _write_rocket_runs(runs):
    """Eight rocket summaries, seeds 10-17, in the Makefile's run folders under ``runs``."""
    for i in range(8):
        run = runs / f"rocket_seed{10 + i}"
        run.mkdir(parents=True)
        (run / "results.json").write_text(json.dumps({"summary": _summary(10 + i, 0.5, [0.52 + 0.001 * i])}))


def test_the_script_reads_the_makefile_run_directories(tmp_path):
    from benchmarks import replication

    _write_rocket_runs(tmp_path / "runs")
    report = replication.main(["--runs", str(tmp_path / "runs"), "--studies", "rocket_landing",
                               "--out", str(tmp_path / "r.json")])
    assert report["endpoints"]["rocket_landing"]["gain_shown"] is True
    assert report["command"].endswith("--studies rocket_landing --out " + str(tmp_path / "r.json"))
    assert json.loads((tmp_path / "r.json").read_text())["endpoints"]["rocket_landing"]["seeds"] == list(range(10, 18))
    with pytest.raises(SystemExit, match="missing run summaries"):
        replication.main(["--runs", str(tmp_path / "runs"), "--studies", "dubins3d", "--out", str(tmp_path / "s.json")])
    with pytest.raises(SystemExit, match="--studies: study must be one of"):
        replication.main(["--runs", str(tmp_path / "runs"), "--studies", "rocket", "--out", str(tmp_path / "t.json")])


def test_bad_studies_are_refused_before_any_endpoint_is_printed(tmp_path, capsys):
    from benchmarks import replication

    _write_rocket_runs(tmp_path / "runs")
    for studies, message in [("rocket_landing,rocket", "--studies: study must be one of"),
                             ("rocket_landing,dubins3d", "missing run summaries for dubins3d")]:
        with pytest.raises(SystemExit, match=message):
            replication.main(["--runs", str(tmp_path / "runs"), "--studies", studies,
                              "--out", str(tmp_path / "r.json")])
        assert capsys.readouterr().out == ""  # a valid study listed first is not computed and printed
        assert not (tmp_path / "r.json").exists()
    with pytest.raises(SystemExit, match="--studies: study must be one of"):
        replication.main(["--table", str(tmp_path), "--studies", "rocket"])


def test_the_table_rows_come_from_the_summaries_that_exist(tmp_path, capsys):
    from benchmarks import replication

    summary = {**_summary(12, 0.6, [0.70, 0.74, 0.72]), "study": "multivehicle",
               "baseline": {"volume": 0.6, "k": 3, "n": 49444},
               "reported": {"tube": "adjusted", "volume": 0.70}}
    (tmp_path / "multivehicle_seed12.json").write_text(json.dumps({"summary": summary}))
    out = replication.main(["--table", str(tmp_path), "--studies", "multivehicle,dubins3d"])
    assert out["rows"] == ["| multivehicle | 12 | 0.6000 (k 3 / n 49,444) | 0.7000, 0.7400, 0.7200 (mean 0.7200) | "
                           "+0.1200 | the refit tube, 0.7000 | [`runs/multivehicle_seed12.json`]"
                           "(runs/multivehicle_seed12.json) |"]
    assert capsys.readouterr().out.strip() == out["rows"][0]


def test_a_report_records_the_command_line_the_process_ran(monkeypatch):
    from benchmarks._machine import command_line

    monkeypatch.setattr(sys, "argv", ["replication.py", "--seeds", "10-17", "--runs", "my runs"])
    expected = "python -m benchmarks.replication --seeds 10-17 --runs 'my runs'"
    assert command_line("benchmarks.replication", None) == expected
    assert command_line("benchmarks.replication", []) == "python -m benchmarks.replication"
