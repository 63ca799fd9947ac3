"""``train --config``: TOML or JSON settings over the preset, the flags over the file, one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import reachjax as rj
from reachjax import cli
from reachjax.cli import main
from reachjax.systems import registry

REPO_ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def importable(monkeypatch):
    """``tests.user_system`` importable as from the repository root (``python -m reachjax`` there)."""
    monkeypatch.syspath_prepend(str(REPO_ROOT))
    monkeypatch.setattr(registry, "SYSTEMS", dict(registry.SYSTEMS))  # registrations stay in the test


def _one_line_error(capsys, *fragments):
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1, err
    for fragment in fragments:
        assert fragment in err, err
    assert "Traceback" not in err
    return err


def _train_args(tmp_path, config, *extra):
    parser = cli.build_parser()
    return parser.parse_args(["train", "--system", "dubins3d", "--config", str(config),
                              "--out", str(tmp_path / "run"), *extra])


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_train_config_sets_every_setting_and_flags_override_it(tmp_path, suffix):
    values = {"numpoints": 512, "pretrain_iters": 3, "counter_end": 7, "num_steps": 20, "num_src_samples": 16,
              "lr": 1e-3, "adj_rel_grads": False, "hidden_features": 24, "num_hidden_layers": 2,
              "boundary": "soft", "checkpoint_every": 5, "log_every": 2, "keep_checkpoints": 1, "seed": 4}
    assert set(values) == {f.name for f in __import__("dataclasses").fields(rj.TrainSettings)}
    config = tmp_path / f"settings{suffix}"
    if suffix == ".json":
        config.write_text(json.dumps(values))
    else:
        config.write_text("".join(f"{k} = {json.dumps(v)}\n" for k, v in values.items()))
    system = rj.make_system("dubins3d")
    settings = cli.train_settings_from_args(_train_args(tmp_path, config), system)
    assert settings == rj.TrainSettings(**values)
    flagged = cli.train_settings_from_args(_train_args(tmp_path, config, "--steps", "30", "--seed", "9",
                                                       "--boundary", "exact"), system)
    assert (flagged.num_steps, flagged.seed, flagged.boundary, flagged.numpoints) == (30, 9, "exact", 512)


@pytest.mark.parametrize("content,fragments", [
    ("numpoints = 512\nwidht = 64\n", ["--config", "unknown setting 'widht'", "TrainSettings fields: numpoints"]),
    ("numpoints = 1.5\n", ["numpoints must be an integer; got 1.5"]),
    ("adj_rel_grads = 1\n", ["adj_rel_grads must be true or false; got 1"]),
    ("numpoints = \n", ["is not valid TOML"]),
    ("numpoints = 16\nnum_src_samples = 32\n", ["num_src_samples (32) exceeds numpoints (16)"]),
])
def test_a_bad_train_config_is_a_one_line_error_before_training(tmp_path, capsys, content, fragments):
    config = tmp_path / "bad.toml"
    config.write_text(content)
    assert main(["train", "--system", "dubins3d", "--config", str(config), "--out", str(tmp_path / "run"),
                 "--no-progress"]) == 2
    _one_line_error(capsys, *fragments)
    assert not (tmp_path / "run").exists()


def test_train_config_must_be_toml_or_json(tmp_path, capsys):
    (tmp_path / "s.yaml").write_text("numpoints: 3\n")
    assert main(["train", "--system", "dubins3d", "--config", str(tmp_path / "s.yaml"),
                 "--out", str(tmp_path / "run")]) == 2
    _one_line_error(capsys, "a settings file ends in .toml or .json")


def _single_error_line(capsys, *fragments):
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1, err
    for fragment in fragments:
        assert fragment in err, err
    return err


def test_train_config_with_a_huge_counter_end_is_one_line(tmp_path, capsys):
    config = tmp_path / "c.json"
    config.write_text(json.dumps({"counter_end": 2 ** 70}))
    assert main(["train", "--system", "dubins3d", "--config", str(config), "--out", str(tmp_path / "r")]) == 2
    _single_error_line(capsys, "counter_end must be at most 2**31 - 1")
