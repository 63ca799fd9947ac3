"""``reachjax.deploy.export``: the exported artifact round trips."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import jax
import numpy as np
import pytest

from reachjax.certificates.results import Certificate, Volume
from reachjax.deploy import (
    SafetyFilter,
    export_filter,
)
from reachjax.systems import make_system
from reachjax.value.base import ValueModel

LOADER = Path(__file__).resolve().parents[2] / "reachjax" / "deploy" / "loader.py"


SYSTEM = make_system("multivehicle")


def _certificate(level=0.1) -> Certificate:
    return Certificate("fixed_sequence", True, level, 3, 20_000, 1e-2, 1e-6, Volume.of(10, 100))


@pytest.fixture(scope="module")
def siren():
    """A small random SIREN on multivehicle (fast, with every feature of a trained one)."""
    model = ValueModel(SYSTEM, 16, 1)
    return model.bind(model.init(jax.random.PRNGKey(0)))


def _loader():
    spec = importlib.util.spec_from_file_location("deploy_loader_under_test", LOADER)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _states(n, seed=1):
    return SYSTEM.sample_test_box(jax.random.PRNGKey(seed), n)


@pytest.fixture(scope="module")
def artifact(siren, tmp_path_factory):
    f = SafetyFilter(siren, _certificate(), mode="qp", margin=0.05, alpha=2.0)
    return f, export_filter(f, tmp_path_factory.mktemp("artifact"), extra={"note": "test"})


def _library(f, t, x, u_nom):
    with jax.default_matmul_precision("highest"):
        out = jax.jit(f.batch())(t, x, u_nom)
        margin = jax.jit(jax.vmap(f.monitor))(t, x)
    return np.asarray(out.u), np.asarray(out.active), np.asarray(margin)


def _inputs(n):
    x = np.asarray(_states(n, seed=8))
    u_nom = np.asarray(jax.random.uniform(jax.random.PRNGKey(9), (n, 3), minval=-2, maxval=2))
    t = np.asarray(jax.random.uniform(jax.random.PRNGKey(10), (n,), maxval=1.0))
    return t, x, u_nom


@pytest.mark.slow
def test_the_exported_artifact_round_trips(artifact):
    f, art = artifact
    cert = art.certificate
    assert cert["certificate"]["level"] == 0.1 and cert["certificate"]["n"] == 20_000
    assert cert["filter"] == {**cert["filter"], "mode": "qp", "margin": 0.05, "alpha": 2.0}
    assert cert["policy_fingerprint"] == f.value.fingerprint()
    assert cert["control"]["low"] == [-1.1] * 3 and cert["versions"]["jax"] == jax.__version__
    assert "no disturbance" in cert["disturbance_model"]
    loaded = _loader().load_filter(art.directory)
    for n in (1, 300):  # the batch dimension is symbolic
        t, x, u_nom = _inputs(n)
        u, active = loaded.filter(t, x, u_nom)
        lib_u, lib_active, lib_margin = _library(f, t, x, u_nom)
        np.testing.assert_allclose(u, lib_u, atol=1e-5)
        assert np.mean(active == lib_active) >= 0.99
        np.testing.assert_allclose(loaded.monitor(t, x), lib_margin, atol=1e-5)
