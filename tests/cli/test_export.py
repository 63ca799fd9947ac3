"""``python -m reachjax export``: the artifact of a verified checkpoint."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import jax
import numpy as np
import pytest

import reachjax as rj
from reachjax.certificates.results import Certificate, Volume
from reachjax.systems import make_system

LOADER = Path(__file__).resolve().parents[2] / "reachjax" / "deploy" / "loader.py"


SYSTEM = make_system("multivehicle")


def _certificate(level=0.1) -> Certificate:
    return Certificate("fixed_sequence", True, level, 3, 20_000, 1e-2, 1e-6, Volume.of(10, 100))


def _loader():
    spec = importlib.util.spec_from_file_location("deploy_loader_under_test", LOADER)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _states(n, seed=1):
    return SYSTEM.sample_test_box(jax.random.PRNGKey(seed), n)


@pytest.mark.slow
def test_the_export_command_builds_the_artifact_of_a_verified_checkpoint(tmp_path, capsys):
    from reachjax.certificates.files import save_verification
    from reachjax.certificates.results import Verification
    from reachjax.cli import main

    value = rj.pretrained("multivehicle_avoid")
    def results(fingerprint):
        return Verification("multivehicle", SYSTEM.mode, {}, Volume.of(10, 100), None, (), _certificate(), None, {},
                            None, {}, None, {"policy_fingerprint": fingerprint}, {})
    save_verification(results("f" * 64), tmp_path / "other")
    argv = ["export", "--checkpoint", "pretrained:multivehicle_avoid", "--out", str(tmp_path / "art")]
    assert main([*argv, "--results", str(tmp_path / "other" / "results.json")]) == 2
    assert "pass the checkpoint that was verified" in capsys.readouterr().err
    save_verification(results(value.fingerprint()), tmp_path / "run")
    assert main([*argv, "--results", str(tmp_path / "run"), "--margin", "0.05"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["certificate"]["level"] == 0.1
    loaded = _loader().load_filter(tmp_path / "art")
    assert loaded.certificate["filter"]["margin"] == 0.05
    assert loaded.certificate["provenance"]["checkpoint"] == "pretrained:multivehicle_avoid"
    x = np.asarray(_states(16, seed=12))
    np.testing.assert_allclose(loaded.monitor(0.5, x), np.asarray(jax.vmap(value.value, (None, 0))(0.5, x)) - 0.1,
                               atol=1e-4)
