"""``docs/new_system.md`` at small sizes: a user's double integrator (``examples/double_integrator.py``),
defined as a plain frozen dataclass, checked, certified with its analytic value, trained and verified,
with the certified sets' truly unsafe fraction against the analytic truth at most epsilon."""

from __future__ import annotations

import importlib.util
import inspect
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reachjax as rj
from reachjax.training.losses import pointwise_residual

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "double_integrator.py"


def _load_example():
    if "double_integrator" not in sys.modules:  # a module of its own (dataclasses read its namespace)
        spec = importlib.util.spec_from_file_location("double_integrator", EXAMPLE)
        module = importlib.util.module_from_spec(spec)
        sys.modules["double_integrator"] = module
        spec.loader.exec_module(module)
    return sys.modules["double_integrator"]


di = _load_example()
EPSILON, BETA = 0.02, 1e-3


def test_the_system_is_a_plain_frozen_dataclass_of_at_most_25_lines():
    source = inspect.getsource(di.DoubleIntegrator)
    lines = source.splitlines()
    assert len(lines) <= 25 and lines[0] == "@dataclasses.dataclass(frozen=True)", source
    assert not any(word in source for word in ("register_static_pytree", "state_mean", "state_var", "normalis"))
    system = di.SYSTEM
    assert jax.tree_util.tree_leaves(system) == [] and system == di.DoubleIntegrator()
    errors = rj.check_system(system)
    assert max(errors.as_dict().values()) < 1e-6
    norm = rj.default_normalisation(system)  # from its test box: centre 0, half-width 1, no angle
    assert (norm.state_mean, norm.state_var, norm.angle_alpha_factor) == ((0.0, 0.0), (1.0, 1.0), None)
    assert di.DoubleIntegrator(u_max=2.0).control_bounds == ((-2.0,), (2.0,))  # u_max is a parameter


def test_the_analytic_value_solves_the_hjb_variational_inequality():
    system, value = di.SYSTEM, di.exact()
    x = system.sample_test_box(jax.random.PRNGKey(0), 2048)
    t = jax.random.uniform(jax.random.PRNGKey(1), (2048,), minval=0.05, maxval=1.0)
    residual = jax.vmap(lambda ti, xi: pointwise_residual(system, value, ti, xi))(t, x)
    assert float(jnp.max(jnp.abs(residual))) < 1e-5  # max(dV/dt - H, V - l) = 0 everywhere
    np.testing.assert_allclose(jax.vmap(lambda xi: value.value(0.0, xi))(x), jax.vmap(system.target)(x), atol=1e-7)
    # its optimal policy is the one derived from grad V wherever the cart moves towards the wall
    towards = np.asarray(x[:, 1] > 0.01)
    derived = jax.vmap(lambda xi: rj.ValueFunction(system, di.exact_value, takes_params=False).policy(1.0, xi)[0])(x)
    np.testing.assert_array_equal(np.asarray(derived)[towards], -system.u_max)


def test_the_certified_set_of_the_exact_value_is_truly_safe():
    value = di.exact()
    result = di.certify(value, 2000, EPSILON, BETA, volume_samples=40_000)
    row = di.report("exact", result, value)
    assert row["certified"] and row["k"] <= 5
    assert row["truly_unsafe_fraction"] <= EPSILON and row["truly_unsafe_fraction"] == 0.0
    volume = result.certificate.volume
    assert volume.low <= 17 / 24 <= volume.high  # the safe set holds 17/24 of the box


def test_violations_are_those_of_the_euler_closed_loop():
    k = di.euler_violations(num=10_000)
    # Euler overshoots the braking distance by about v dt / 2: expected k = n * 3 dt / 34 (8.8 and 1.8)
    assert 4 <= k[0.01] <= 16 and k[0.002] <= 5 and k[0.01] > k[0.002], k


@pytest.mark.slow
def test_the_whole_example_trains_and_certifies_a_network(tmp_path, capsys):
    out = di.main(["--quick", "--out", str(tmp_path / "run")])
    for name in ("exact", "trained"):
        row = out[name]
        assert row["certified"], row
        assert row["truly_unsafe_fraction"] <= EPSILON, row  # against the analytic truth
    assert out["trained"]["volume"] > 0.5  # a useful set (the truth holds 17/24 = 0.708)
    assert abs(out["grid"]["safe_fraction"] - 17 / 24) < 0.01  # the grid solution agrees with the analytic one
    assert out["grid"]["exact_iou"] > 0.97 and out["grid"]["trained_iou"] > 0.8
    assert out["falsifier"]["unconfirmed"] == 0  # every counterexample confirmed by a rollout
    assert "check_system" in capsys.readouterr().out


@pytest.mark.slow
def test_the_command_line_trains_and_verifies_the_user_system(tmp_path):
    import json
    import subprocess
    import sys

    from reachjax.training.loading import load_value_model

    root = Path(__file__).resolve().parents[1]
    spec = "examples.double_integrator:DoubleIntegrator"
    (tmp_path / "tiny.toml").write_text("numpoints = 2000\npretrain_iters = 200\ncounter_end = 1300\n"
                                        "num_steps = 1500\nnum_src_samples = 200\nhidden_features = 32\n"
                                        "num_hidden_layers = 2\nlr = 1e-3\nboundary = \"exact\"\n"
                                        "checkpoint_every = 1500\n")

    def cli(*args, check=True):
        return subprocess.run([sys.executable, "-m", "reachjax", *args], cwd=root, capture_output=True, text=True,
                              check=check, timeout=600)

    run = tmp_path / "run"
    cli("train", "--system", spec, "--config", str(tmp_path / "tiny.toml"), "--out", str(run), "--no-progress")
    common = ["--checkpoint", str(run), "--n", "2000", "--epsilon", str(EPSILON), "--beta", "1e-3",
              "--iterative-rounds", "0", "--volume-samples", "20000", "--dt", "0.01", "--no-figures", "--no-progress"]
    cli("verify", *common, "--trust-run", "--out", str(tmp_path / "v1"))       # the system read from the run
    cli("verify", "--system", spec, *common, "--out", str(tmp_path / "v2"))   # named by import path
    certs = [json.loads((tmp_path / v / "results.json").read_text())["certificate"] for v in ("v1", "v2")]
    assert certs[0] == certs[1] and certs[0]["certified"], certs[0]
    unsafe, inside = di.truly_unsafe_fraction(load_value_model(run, trust=True), certs[0]["level"])
    assert inside > 0 and unsafe <= EPSILON, (unsafe, certs[0])
    untrusted = cli("verify", *common, "--out", str(tmp_path / "v0"), check=False)  # a file's path: no consent
    assert untrusted.returncode == 2 and "--trust-run" in untrusted.stderr and not (tmp_path / "v0").exists()
    wrong = cli("verify", *common, "--trust-run", "--mode", "reach", "--out", str(tmp_path / "v3"), check=False)
    assert wrong.returncode == 2 and "--mode reach contradicts" in wrong.stderr
