"""The safety filter (reachjax.deploy): input box, pass-through, the box QP against a brute-force
grid, the filtered loop as a policy, and the exported artifact (round trip, a process without
reachjax, tampering refused)."""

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
    box_qp,
    export_filter,
    filter_policy,
    simulate_exported,
    simulate_filter,
)
from reachjax.simulate.rollouts import RolloutSettings, rollout
from reachjax.systems import make_system
from reachjax.value.base import ValueFunction, ValueModel

LOADER = Path(__file__).resolve().parents[1] / "reachjax" / "deploy" / "loader.py"
SYSTEM = make_system("multivehicle")


def _certificate(level=0.1) -> Certificate:
    return Certificate("fixed_sequence", True, level, 3, 20_000, 1e-2, 1e-6, Volume.of(10, 100))


@pytest.fixture(scope="module")
def siren():
    """A small random SIREN on multivehicle (fast, with every feature of a trained one)."""
    model = ValueModel(SYSTEM, 16, 1)
    return model.bind(model.init(jax.random.PRNGKey(0)))


@pytest.fixture(scope="module")
def distance():
    """``V = l(x)``: the pairwise clearance, for which "deep inside" is plain geometry."""
    return ValueFunction(SYSTEM, lambda t, x: SYSTEM.target(x), takes_params=False, name="clearance")


def _loader():
    spec = importlib.util.spec_from_file_location("deploy_loader_under_test", LOADER)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _states(n, seed=1):
    return SYSTEM.sample_test_box(jax.random.PRNGKey(seed), n)


@pytest.mark.parametrize("mode", ["switch", "qp"])
def test_the_filter_never_leaves_the_input_box(siren, mode):
    f = SafetyFilter(siren, _certificate(), mode=mode, margin=0.05)
    x = _states(128)
    u_nom = 3.0 * jax.random.normal(jax.random.PRNGKey(2), (128, 3))  # mostly outside [-1.1, 1.1]^3
    t = jax.random.uniform(jax.random.PRNGKey(3), (128,), maxval=1.0)
    out = jax.jit(f.batch())(t, x, u_nom)
    u = np.asarray(out.u)
    assert np.all(u >= -SYSTEM.omega_max - 1e-6) and np.all(u <= SYSTEM.omega_max + 1e-6)
    assert 0 < np.mean(np.asarray(out.active)) < 1  # both branches were exercised


def _far_apart(n):
    """States whose cars are at least 1.6 apart pairwise (clearance >= 1.35)."""
    base = np.array([[-0.9, -0.9], [0.9, -0.9], [0.0, 0.9]])
    rng = np.random.default_rng(0)
    pos = base[None] + rng.uniform(-0.05, 0.05, (n, 3, 2))
    th = rng.uniform(-np.pi, np.pi, (n, 3))
    return jnp.asarray(np.concatenate([pos.reshape(n, 6), th], axis=1), jnp.float32)


@pytest.mark.parametrize("mode", ["switch", "qp"])
def test_deep_inside_the_set_the_nominal_input_passes_unchanged(distance, mode):
    f = SafetyFilter(distance, _certificate(0.1), mode=mode, margin=0.2)
    x = _far_apart(64)
    u_nom = jax.random.uniform(jax.random.PRNGKey(4), (64, 3), minval=-1.1, maxval=1.1)
    out = jax.jit(f.batch())(jnp.full((64,), 0.7), x, u_nom)
    assert not np.any(np.asarray(out.active))
    np.testing.assert_array_equal(np.asarray(out.u), np.asarray(u_nom))


def test_switch_applies_the_safety_policy_outside_the_margin(siren):
    f = SafetyFilter(siren, _certificate(), margin=0.05)
    x = _states(128)

    @jax.jit
    def run(f, x):
        margin = jax.vmap(f.monitor, (None, 0))(0.5, x)
        out = jax.vmap(f.filter, (None, 0, 0))(0.5, x, jnp.zeros((128, 3)))
        return margin, out, jax.vmap(lambda y: f.value.policy(0.5, y)[0])(x), jax.vmap(f.value.value, (None, 0))(0.5, x)

    margin, out, u_star, values = run(f, x)
    taken = np.asarray(margin) < 0.05
    assert taken.any() and (~taken).any()
    np.testing.assert_array_equal(np.asarray(out.active), taken)
    np.testing.assert_array_equal(np.asarray(out.u)[taken], np.asarray(u_star)[taken])
    np.testing.assert_array_equal(np.asarray(out.u)[~taken], 0.0)
    np.testing.assert_allclose(np.asarray(margin), np.asarray(values) - 0.1, atol=1e-6)


def test_the_box_qp_is_the_closest_admissible_input_on_a_brute_force_grid():
    lo, hi = jnp.array([-1.0, -0.5]), jnp.array([1.0, 2.0])
    g0, g1 = np.meshgrid(np.linspace(-1.0, 1.0, 401), np.linspace(-0.5, 2.0, 501), indexing="ij")
    grid = np.stack([g0.ravel(), g1.ravel()], axis=1)
    step = max(2.0 / 400, 2.5 / 500)
    rng = np.random.default_rng(0)
    solve = jax.jit(box_qp)
    checked = {"feasible": 0, "infeasible": 0, "binding": 0}
    for _ in range(40):
        u_nom = rng.uniform([-1.0, -0.5], [1.0, 2.0])
        b = rng.normal(size=2) * rng.choice([0.0, 1.0], size=2, p=[0.15, 0.85])
        r = rng.normal() * 1.5
        u, active = (np.asarray(a) for a in solve(jnp.asarray(u_nom, jnp.float32), jnp.asarray(b, jnp.float32),
                                                  jnp.float32(r), lo, hi))
        assert np.all(u >= np.asarray(lo)) and np.all(u <= np.asarray(hi))
        feasible = grid @ b >= r
        box_max = float(np.sum(np.where(b > 0, b * np.asarray(hi), b * np.asarray(lo))))  # max of b . u on the box
        if box_max >= r + 1e-3 and feasible.any():
            checked["feasible"] += 1
            assert u @ b >= r - 1e-5
            grid_best = np.min(np.linalg.norm(grid[feasible] - u_nom, axis=1))
            dist = np.linalg.norm(u - u_nom)
            assert dist <= grid_best + 1e-5  # no feasible grid point is closer
            assert dist >= grid_best - 2 * step  # and the grid's nearest is about as close
            checked["binding"] += bool(active)
            assert bool(active) == (u_nom @ b < r)
        elif box_max < r - 1e-3:  # nothing meets it: the input that comes closest
            checked["infeasible"] += 1
            assert bool(active)
            np.testing.assert_allclose(u @ b, box_max, atol=1e-5)
    assert checked["feasible"] >= 15 and checked["infeasible"] >= 2 and checked["binding"] >= 4


@pytest.mark.slow
def test_the_qp_filter_meets_its_constraint_where_it_can(siren):
    f = SafetyFilter(siren, _certificate(), mode="qp", alpha=2.0)
    x = _states(128, seed=5)
    u_nom = jax.random.uniform(jax.random.PRNGKey(6), (128, 3), minval=-1.1, maxval=1.1)
    out, (b, r) = jax.jit(lambda f, x, u: (jax.vmap(f.filter, (None, 0, 0))(0.4, x, u),
                                           jax.vmap(f._constraint, (None, 0))(0.4, x)[:2]))(f, x, u_nom)
    b, r, u = np.asarray(b), np.asarray(r), np.asarray(out.u)
    box_max = np.sum(np.abs(b), axis=1) * SYSTEM.omega_max
    feasible = box_max >= r + 1e-4
    assert feasible.sum() > 50 and np.asarray(out.active).any()
    assert np.all(np.sum(b * u, axis=1)[feasible] >= r[feasible] - 1e-4 * (1 + np.abs(r[feasible])))
    # the constraint is dm/dt >= -alpha m: check it against autodiff of the monitor along the dynamics
    i = int(np.argmax(np.asarray(out.active)))
    dm = jax.jvp(lambda s, y: f.monitor(s, y), (jnp.float32(0.4), x[i]),
                 (jnp.float32(-1.0), SYSTEM.dynamics(x[i], out.u[i], jnp.zeros(0))))[1]
    np.testing.assert_allclose(float(dm), float(np.sum(b[i] * u[i]) - r[i] - 2.0 * f.monitor(0.4, x[i])),
                               rtol=1e-3, atol=1e-3)


def test_a_filter_needs_a_certified_set_and_valid_settings(siren):
    nothing = Certificate.nothing("fixed_sequence", 1e-6, 100, note="too many violations")
    with pytest.raises(ValueError, match="too many violations"):
        SafetyFilter(siren, nothing)
    with pytest.raises(ValueError, match="mode must be one of"):
        SafetyFilter(siren, _certificate(), mode="cbf")
    with pytest.raises(ValueError, match="margin must be"):
        SafetyFilter(siren, _certificate(), margin=-1.0)
    with pytest.raises(ValueError, match="control-affine"):
        rocket = make_system("rocket_landing")
        SafetyFilter(ValueFunction(rocket, lambda t, x: rocket.target(x), takes_params=False), _certificate(),
                     mode="qp")


def _toward_origin(t, x):
    """Each car turns toward the origin (a nominal controller that collides)."""
    pos, th = x[:6].reshape(3, 2), x[6:9]
    heading = jnp.arctan2(-pos[:, 1], -pos[:, 0])
    return jnp.clip(4.0 * rj.systems.wrap_angle(heading - th), -1.1, 1.1)


@pytest.mark.slow
def test_the_filtered_loop_is_a_policy_rollouts_and_verify_take(siren):
    f = SafetyFilter(siren, _certificate(), margin=0.05)
    policy = filter_policy(f, _toward_origin)
    other = filter_policy(f, lambda t, x: jnp.zeros(3))
    assert policy.fingerprint() != other.fingerprint() != siren.fingerprint()
    settings = RolloutSettings(dt=0.05, chunk_size=64)
    x = np.asarray(_states(64, seed=7))
    filtered, pure = rollout(policy, x, settings), rollout(siren, x, settings)
    values, costs, unsafe = np.asarray(filtered.values), np.asarray(filtered.costs), np.asarray(filtered.unsafe)
    pure_values, pure_costs = np.asarray(pure.values), np.asarray(pure.costs)
    np.testing.assert_array_equal(values, pure_values)  # the set's value, at the horizon
    assert not np.array_equal(costs, pure_costs)  # a different closed loop
    loop = simulate_filter(policy, x, settings, keep=2)  # the demo's simulator: the same loop
    np.testing.assert_allclose(loop.costs, costs, atol=1e-5)  # float32: fused differently, same steps
    assert np.mean(loop.unsafe == unsafe) >= 0.95
    assert loop.trajectories.shape == (2, 21, 9) and 0 < loop.intervention_rate()["steps"] < 1
    alone = simulate_filter(filter_policy(f, _toward_origin, enabled=False), x, settings)
    assert alone.intervention_rate() == {"steps": 0.0, "trajectories": 0.0}
    assert alone.collision_rate().k > loop.collision_rate().k
    result = rj.verify(policy, rj.VerifySettings(n=64, epsilon=0.5, beta=1e-2, volume_samples=2000,
                                                 iterative_rounds=0), set_value=siren,
                       rollout_settings=settings, progress=False)
    assert result.provenance["policy_fingerprint"] == policy.fingerprint()
    assert result.learned_set.n == 64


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
