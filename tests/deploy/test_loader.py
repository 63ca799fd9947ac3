"""``reachjax/deploy/loader.py``: the artifact runs where reachjax cannot be imported, gives the
library's loop, and a tampered artifact is refused."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reachjax as rj
from reachjax.certificates.results import Certificate, Volume
from reachjax.deploy import (
    SafetyFilter,
    export_filter,
    filter_policy,
    simulate_exported,
    simulate_filter,
)
from reachjax.simulate.rollouts import RolloutSettings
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


def _toward_origin(t, x):
    """Each car turns toward the origin (a nominal controller that collides)."""
    pos, th = x[:6].reshape(3, 2), x[6:9]
    heading = jnp.arctan2(-pos[:, 1], -pos[:, 0])
    return jnp.clip(4.0 * rj.systems.wrap_angle(heading - th), -1.1, 1.1)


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
def test_the_artifact_runs_where_reachjax_cannot_be_imported(artifact, tmp_path):
    f, art = artifact
    t, x, u_nom = _inputs(200)
    np.savez(tmp_path / "inputs.npz", t=t, x=x, u_nom=u_nom)
    path = [p for p in sys.path if p and Path(p).is_dir() and not (Path(p) / "reachjax").exists()]
    script = """
import importlib.util, json, sys
sys.path[:] = json.loads(sys.argv[1])
sys.meta_path[:] = [m for m in sys.meta_path if not getattr(m, "__module__", "").startswith("__editable__")]
try:
    import reachjax
    raise SystemExit("reachjax was importable at " + str(reachjax.__file__))
except ModuleNotFoundError:
    pass
import numpy as np
spec = importlib.util.spec_from_file_location("loader", sys.argv[2])
loader = importlib.util.module_from_spec(spec)
spec.loader.exec_module(loader)
f = loader.load_filter(sys.argv[3])
data = np.load(sys.argv[4])
u, active = f.filter(data["t"], data["x"], data["u_nom"])
np.savez(sys.argv[5], u=u, active=active, margin=f.monitor(data["t"], data["x"]))
print("ok", "reachjax" in sys.modules)
"""
    done = subprocess.run([sys.executable, "-I", "-c", script, json.dumps(path), str(LOADER), str(art.directory),
                           str(tmp_path / "inputs.npz"), str(tmp_path / "out.npz")],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split() == ["ok", "False"]
    out = np.load(tmp_path / "out.npz")
    lib_u, lib_active, lib_margin = _library(f, t, x, u_nom)
    np.testing.assert_allclose(out["u"], lib_u, atol=1e-5)
    assert np.mean(out["active"] == lib_active) >= 0.99
    np.testing.assert_allclose(out["margin"], lib_margin, atol=1e-5)


def _copy(art, tmp_path):
    target = tmp_path / "copy"
    target.mkdir()
    for p in Path(art.directory).iterdir():
        (target / p.name).write_bytes(p.read_bytes())
    return target


@pytest.mark.slow
@pytest.mark.slow
def test_the_loop_from_the_artifact_is_the_librarys(artifact):
    f, art = artifact
    loaded = _loader().load_filter(art.directory)
    x = np.asarray(_states(32, seed=11))
    settings = RolloutSettings(dt=0.05)
    lib = simulate_filter(filter_policy(f, _toward_origin), x, settings)
    exported = simulate_exported(loaded.filter, SYSTEM, _toward_origin, x, settings)
    np.testing.assert_allclose(exported.costs, lib.costs, atol=1e-4)
    assert np.mean(exported.unsafe == lib.unsafe) >= 0.95


@pytest.mark.slow
def test_a_tampered_artifact_is_refused(artifact, tmp_path):
    _, art = artifact
    loader = _loader()
    edited = _copy(art, tmp_path)
    cert = json.loads((edited / "certificate.json").read_text())
    cert["certificate"]["epsilon"] = 1e-4  # a stronger claim than was shown
    (edited / "certificate.json").write_text(json.dumps(cert))
    with pytest.raises(loader.ArtifactError, match="modified after export"):
        loader.load_filter(edited)
    cert.pop("artifact_sha256")  # a consistent edit: the file's own hash recomputed
    cert["artifact_sha256"] = loader.canonical_sha256(cert)
    (edited / "certificate.json").write_text(json.dumps(cert))
    with pytest.raises(loader.ArtifactError, match="does not describe these modules"):
        loader.load_filter(edited)
    cert = json.loads((Path(art.directory) / "certificate.json").read_text())
    cert["policy_fingerprint"] = "0" * 64
    cert.pop("artifact_sha256")
    cert["artifact_sha256"] = loader.canonical_sha256(cert)
    (edited / "certificate.json").write_text(json.dumps(cert))
    with pytest.raises(loader.ArtifactError, match="does not describe these modules"):
        loader.load_filter(edited)
    (tmp_path / "b").mkdir()
    swapped = _copy(art, tmp_path / "b")
    (swapped / "monitor.stablehlo").write_bytes((swapped / "filter.stablehlo").read_bytes())
    with pytest.raises(loader.ArtifactError, match=r"monitor\.stablehlo: SHA-256"):
        loader.load_filter(swapped)
    (swapped / "monitor.stablehlo").unlink()
    with pytest.raises(loader.ArtifactError, match="the monitor module is missing"):
        loader.load_filter(swapped)
    loader.load_filter(art.directory)  # the original still loads
