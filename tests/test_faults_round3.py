"""Round three of "nothing silently wrong": steps, locks, bounds and one-line errors (docs/reliability.md)."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.cli import checkpoint_provenance, main
from reachjax.systems import make_system
from reachjax.training.deepreach import TrainSettings, load_trained, restored_step, train
from reachjax.util.limits import WorkLimitExceeded

DUBINS = ["--system", "dubins3d", "--mode", "avoid"]
SYSTEM = make_system("dubins3d", "avoid")
TINY = TrainSettings(numpoints=64, pretrain_iters=3, counter_end=4, num_steps=8, num_src_samples=8, lr=1e-3,
                     hidden_features=16, num_hidden_layers=1, checkpoint_every=3, log_every=2, seed=1)


def _one_line_error(capsys, *fragments):
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1, err
    for fragment in fragments:
        assert fragment in err, err
    return err


def _verify_args(out, *extra):
    return ["verify", *DUBINS, "--checkpoint", "pretrained:dubins3d_expert_avoid", "--n", "10", "--epsilon", "0.1",
            "--beta", "0.1", "--volume-samples", "2000", "--iterative-rounds", "0", "--no-figures",
            "--no-progress", "--out", str(out), *extra]


# ---------------------------------------------------------------------------- provenance.training_step


@pytest.mark.slow
def test_training_step_names_the_step_actually_loaded_past_a_damaged_newest(tmp_path):
    run = tmp_path / "run"
    train(SYSTEM, TINY, run, progress=False)  # checkpoints 3, 6, 8
    assert checkpoint_provenance(str(run))["training_step"] == 8
    for data in (run / "checkpoints" / "8").glob("default/**/d/*"):
        data.write_bytes(b"bit rot")
    with pytest.warns(RuntimeWarning, match="using the previous good one, step 6"):
        loaded = load_trained(run)
    assert restored_step(run) == 6
    assert checkpoint_provenance(str(run))["training_step"] == 6  # the certified weights, not the damaged step
    assert checkpoint_provenance(str(run / "checkpoints" / "3"))["training_step"] == 3
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert loaded.fingerprint() == load_trained(run / "checkpoints" / "6").fingerprint()


# ---------------------------------------------------------------------------- the lock and the emptiness check


def test_verify_checks_the_output_directory_again_under_the_lock(tmp_path, capsys, monkeypatch):
    """A run that ended between the emptiness check and the lock is never overwritten."""
    from reachjax.util import files

    out = tmp_path / "v"
    real = files.directory_lock

    @contextlib.contextmanager
    def another_run_finished_first(path):
        (out / "results.json").write_text('{"first": true}')  # the other run, done before we got the lock
        with real(path) as held:
            yield held

    monkeypatch.setattr(files, "directory_lock", another_run_finished_first)
    assert main(_verify_args(out)) == 2
    _one_line_error(capsys, "already holds results")
    assert json.loads((out / "results.json").read_text()) == {"first": True}
    assert sorted(p.name for p in out.iterdir()) == ["results.json"]


# ---------------------------------------------------------------------------- bounds and one-line errors


@pytest.mark.slow
def test_iterative_sizes_are_not_computed_without_rounds(tmp_path, capsys):
    assert main(_verify_args(tmp_path / "v", "--epsilon", "1e-320")) == 2
    err = capsys.readouterr().err  # planned without the baseline's size; the certificate then says why
    assert "verify: up to 10 rollouts (10 from the learned set, no iterative rounds)" in err, err
    assert "OverflowError" not in err and "Traceback" not in err and "error: min_samples" in err, err


def test_a_value_function_with_mixed_params_serialises(tmp_path):
    from reachjax.certificates.files import save_verification
    from reachjax.util.files import to_json
    from reachjax.value.base import ValueFunction
    from reachjax.verification import VerifySettings, verify

    def fn(p, t, x):
        return jnp.linalg.norm(x[:2]) * p["w"][0] - p["g"] * 0.3

    value = ValueFunction(SYSTEM, fn, params={"w": jnp.array([1.0]), "g": 1.0})
    other = ValueFunction(SYSTEM, fn, params={"w": jnp.array([2.0]), "g": 1.0})
    assert value.fingerprint() != other.fingerprint()
    assert to_json({"a": jnp.array([1.0, 2.0])}) == {"a": [1.0, 2.0]}
    result = verify(value, VerifySettings(n=20, epsilon=0.2, beta=0.1, volume_samples=1000, iterative_rounds=0),
                    progress=False)
    path = save_verification(result, tmp_path / "out")
    assert json.loads(path.read_text())["provenance"]["policy_fingerprint"] == value.fingerprint()


@pytest.mark.parametrize("field", ["counter_end", "pretrain_iters", "num_steps"])
@pytest.mark.parametrize("size", [2 ** 70, 2 ** 31])
def test_step_counts_past_int32_are_refused_by_name(field, size):
    with pytest.raises(ValueError, match=f"{field} must be at most 2\\*\\*31 - 1"):
        dataclasses.replace(TINY, **{field: size})


def test_train_config_with_a_huge_counter_end_is_one_line(tmp_path, capsys):
    config = tmp_path / "c.json"
    config.write_text(json.dumps({"counter_end": 2 ** 70}))
    assert main(["train", "--system", "dubins3d", "--config", str(config), "--out", str(tmp_path / "r")]) == 2
    _one_line_error(capsys, "counter_end must be at most 2**31 - 1")


def test_falsify_seed_and_budget_are_bounded():
    import reachjax as rj
    from reachjax.search.falsifier import FalsifySettings
    from reachjax.value.base import ValueFunction

    with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 2\*\*63\)"):
        FalsifySettings(seed=2 ** 64)
    with pytest.raises(ValueError, match="budget must be a positive integer"):
        FalsifySettings(budget=True)
    value = ValueFunction(SYSTEM, lambda p, t, x: jnp.linalg.norm(x[:2]) - 0.3)
    with pytest.raises(WorkLimitExceeded, match=r"falsify budget=10,000,000,000 trajectories of 400 Euler steps "
                                                r"plans 4e\+12 Euler steps"):
        rj.falsify(value, FalsifySettings(budget=10 ** 10, method="uniform"))


@pytest.mark.parametrize("given", ["1e9", "True", str(2 ** 31 + 1), "0", "2.5"])
def test_refit_seeds_are_bounded(given, capsys):
    from experiments.common import study_main

    with pytest.raises(SystemExit) as exit_:
        study_main(lambda preset, checkpoint=None: pytest.fail("built the study"), ["--refit-seeds", given])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "--refit-seeds" in err and ("at most 100" in err or "integer" in err), err


def test_study_refuses_refit_seeds_that_are_not_counts():
    from reachjax.study.pipeline import Study
    from reachjax.util.limits import check_refit_seeds

    assert check_refit_seeds(3) == 3
    for bad in (True, 0, 2.0):
        with pytest.raises(ValueError, match="refit_seeds must be an integer >= 1"):
            check_refit_seeds(bad)
    with pytest.raises(WorkLimitExceeded, match="refit_seeds=1,000,000,000 plans 1,000,000,000 outlier-adjusted"):
        check_refit_seeds(10 ** 9)
    fields = {f.name for f in dataclasses.fields(Study)}
    assert "refit_seeds" in fields


# ---------------------------------------------------------------------------- compare trusts no grid


def _saved_grid(tmp_path, shift=0.0, values=None):
    from reachjax.grid import solve as G

    system = make_system("dubins3d", "avoid", t_max=0.5)
    states = G.lattice_states(system, (9, 9, 8)).astype(np.float32)
    np.testing.assert_allclose(states, G.grid_states(system, (9, 9, 8)), atol=1e-6)  # the solver's own lattice
    spacing = (system.state_test_range[0][1] - system.state_test_range[0][0]) / 8
    states[..., 0] += shift * spacing
    if values is None:
        values = np.linalg.norm(states[..., :2], axis=-1) - 0.5
    gt = G.GroundTruth(states=states, values=np.asarray(values, np.float32), system=system)
    return G.save_ground_truth(gt, tmp_path / f"gt{shift}.npz"), gt


def test_a_ground_truth_shifted_by_half_a_cell_is_refused(tmp_path, capsys):
    from reachjax.grid import solve as G
    from reachjax.grid.metrics import compare

    good, _ = _saved_grid(tmp_path)
    assert G.load_ground_truth(good).shape == (9, 9, 8)
    shifted, raw = _saved_grid(tmp_path, shift=0.5)
    with pytest.raises(ValueError, match=r"not the 9x9x8 grid of the test box of dubins3d \(dim 0 is off by up to "
                                         r"0\.5 cells"):
        G.load_ground_truth(shifted)
    with pytest.raises(ValueError, match=r"dim 0 is off by up to 0\.5 cells"):
        compare(load_trained_free_value(), raw)  # the API checks a ground truth it is handed, too
    assert main(["compare", "--checkpoint", "pretrained:dubins3d_expert_avoid", "--ground-truth", str(shifted)]) == 2
    _one_line_error(capsys, "off by up to 0.5 cells", "solve it again with 'ground-truth'")


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_a_ground_truth_with_non_finite_values_is_refused(tmp_path, bad):
    from reachjax.grid import solve as G

    values = np.zeros((9, 9, 8), np.float32)
    values[1, 2, 3] = bad
    path, _ = _saved_grid(tmp_path, values=values)
    with pytest.raises(ValueError, match="1 of 648 grid values are NaN or infinite"):
        G.load_ground_truth(path)


def load_trained_free_value():
    from reachjax.value.base import ValueFunction

    return ValueFunction(make_system("dubins3d", "avoid", t_max=0.5), lambda p, t, x: jnp.linalg.norm(x[:2]) - 0.5)


def test_compare_reports_the_tube_and_the_safe_set_iou_by_name():
    from reachjax.grid.metrics import brt_metrics

    learned = np.array([-1.0, -1.0, 1.0, 1.0, 1.0, -1.0])
    grid = np.array([-1.0, 1.0, 1.0, 1.0, -1.0, -1.0])  # tubes: {0,1,5} vs {0,4,5}; safe: {2,3,4} vs {1,2,3}
    m = brt_metrics(learned, grid, "avoid")
    assert m.tube_iou == m.iou == pytest.approx(2 / 4)
    assert m.complement_iou == pytest.approx(2 / 4)
    m = brt_metrics(np.array([-1.0, 1.0, 1.0, 1.0]), np.array([-1.0, -1.0, 1.0, 1.0]), "avoid")
    assert m.tube_iou == pytest.approx(1 / 2) and m.complement_iou == pytest.approx(2 / 3)
    assert m.sets == {"tube_iou": "unsafe tube (BRT, V <= 0)", "complement_iou": "safe set (V > 0)"}


# ---------------------------------------------------------------------------- command-line frictions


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


PRE_JAX = """
import contextlib, io, json, sys
from reachjax.cli import main
runs = []
for extra in {cases!r}:
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main({base!r} + extra)
    runs.append([code, err.getvalue()])
print(json.dumps({{"runs": runs, "jax": any(m == "jax" or m.startswith("jax.") for m in sys.modules)}}))
"""


def test_verify_range_errors_come_before_jax_is_imported(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    cases = [["--epsilon", "1.5"], ["--beta", "0"], ["--n", "0"], ["--iterative-rounds", "-1"], ["--dt", "-0.1"],
             ["--seed", "-3"], ["--resume", "--force"]]
    base = ["verify", "--checkpoint", "pretrained:dubins3d_expert_avoid", "--n", "20", "--epsilon", "0.1",
            "--beta", "0.1", "--out", str(tmp_path / "never")]
    done = subprocess.run([sys.executable, "-c", PRE_JAX.format(cases=cases, base=base)], capture_output=True,
                          text=True, timeout=120, cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert not report["jax"]
    errors = [err.strip() for code, err in report["runs"] if code == 2]
    assert len(errors) == len(cases), report
    for fragment, err in zip(["--epsilon must be a number in (0, 1); got 1.5", "--beta must be a number in (0, 1)",
                              "--n: n must be a positive integer",
                              "--iterative-rounds: iterative_rounds must be a non-negative",
                              "--dt must be a positive finite number", "--seed: seed must be an integer in [0, 2**63)",
                              "--resume and --force contradict each other"], errors, strict=True):
        assert err.startswith("error: ") and fragment in err, (fragment, err)
    assert not (tmp_path / "never").exists()


def test_default_iterative_rounds_are_sized_from_n():
    from argparse import Namespace

    from reachjax.certificates.scenario import iterative_sample_size
    from reachjax.cli import plan_verify

    def args(**kw):
        return Namespace(**{"n": 20, "epsilon": 1e-5, "beta": 1e-3, "iterative_rounds": None, "falsify_budget": 0,
                            "force": False, **kw})

    per_round = int(iterative_sample_size(1e-5, 1e-3))
    assert per_round > 100_000
    plan = plan_verify(args())  # 5 rounds would be ~170,000 times --n: none, and it says so
    assert (plan.rounds, plan.total) == (0, 20)
    assert plan.describe() == (f"up to 20 rollouts (20 from the learned set, no iterative rounds); the default 5 "
                               f"iterative-baseline rounds of {per_round:,} would plan {5 * per_round:,} rollouts, "
                               f"{5 * per_round / 20:,.0f} times --n; reduced to 0 (at most 100,000 rollouts), pass "
                               "--iterative-rounds 5 to run them all")
    plan = plan_verify(args(n=300_000))  # bound 3,000,000: four rounds fit
    assert plan.rounds == 3_000_000 // per_round == 4 and "reduced to" in plan.note
    plan = plan_verify(args(iterative_rounds=5))  # asked for explicitly: run as asked
    assert (plan.rounds, plan.per_round, plan.total, plan.note) == (5, per_round, 20 + 5 * per_round, "")
    assert plan.describe() == f"up to {20 + 5 * per_round:,} rollouts (20 from the learned set, 5 iterative rounds " \
                              f"of {per_round:,})"
    small = plan_verify(args(epsilon=0.1, beta=0.1))  # the baseline is small: the default stays
    assert small.rounds == 5 and small.per_round == int(iterative_sample_size(0.1, 0.1)) and not small.note


def test_devices_past_the_cpu_count_name_the_xla_flag():
    import jax

    from reachjax.simulate.engine import Engine

    n = len(jax.devices()) + 1
    with pytest.raises(ValueError, match=f"XLA_FLAGS=--xla_force_host_platform_device_count={n}"):
        Engine.on(n)


@pytest.mark.slow
def test_resume_of_a_finished_run_with_other_settings_is_refused(tmp_path, capsys):
    out = tmp_path / "v"
    assert main(_verify_args(out)) == 0
    before = (out / "results.json").read_text()
    capsys.readouterr()
    assert main(_verify_args(out, "--resume", "--epsilon", "0.2")) == 2
    _one_line_error(capsys, "holds the finished results of a run with other settings (epsilon 0.1 -> 0.2)",
                    "--force")
    assert (out / "results.json").read_text() == before
    assert main(_verify_args(out, "--resume")) == 0  # the same settings: resumes (recertifies from the cache)
    assert json.loads((out / "results.json").read_text())["settings"]["epsilon"] == 0.1


# ---------------------------------------------------------------------------- System subclasses


def test_a_system_subclass_without_a_frozen_dataclass_is_a_clear_error():
    from reachjax.systems.dubins3d import Dubins3D

    class NoDataclass(Dubins3D):
        gain: float = 2.0

    with pytest.raises(TypeError, match=r"NoDataclass declares the field gain but is not a dataclass: write "
                                        r"@dataclasses.dataclass\(frozen=True\) above class NoDataclass"):
        NoDataclass()

    class Constants(Dubins3D):  # ClassVars only: nothing to declare, fine
        from typing import ClassVar
        gain: ClassVar[float] = 2.0

    assert Constants().gain == 2.0

    @dataclasses.dataclass(frozen=True)
    class Fine(Dubins3D):
        gain: float = 2.0

    assert Fine(gain=3.0).gain == 3.0


# ---------------------------------------------------------------------------- training


@pytest.mark.slow
def test_a_short_curriculum_warns_and_the_horizon_reached_is_recorded(tmp_path):
    from reachjax.training.deepreach import final_horizon, trained_horizon

    short = dataclasses.replace(TINY, pretrain_iters=3, counter_end=10, num_steps=8)
    assert final_horizon(short, 1.0) == pytest.approx(0.4)  # step 7: 4 of 10 curriculum steps
    with pytest.warns(UserWarning, match=r"below pretrain_iters \+ counter_end \(3 \+ 10\): the curriculum stops "
                                         r"at a horizon of 0.4 s of t_max = 1 s"):
        result = train(SYSTEM, short, tmp_path / "run", progress=False)
    assert trained_horizon(tmp_path / "run") == pytest.approx(0.4)
    m = result.last_metrics
    assert m["horizon"] == pytest.approx(0.4)
    assert m["residual_mean"] == pytest.approx(m["loss_pde"] / short.numpoints)
    assert m["boundary_error_mean"] == pytest.approx(m["loss_bc"] / short.num_src_samples)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the full curriculum: no warning
        train(SYSTEM, dataclasses.replace(short, num_steps=13), tmp_path / "full", progress=False)


# ---------------------------------------------------------------------------- a run's user system


@pytest.mark.slow
def test_a_run_records_where_its_user_system_comes_from(tmp_path, monkeypatch):
    import importlib
    import sys

    folder = tmp_path / "mods"
    folder.mkdir()
    module = folder / "pend_source_probe.py"
    module.write_text("import dataclasses\nfrom reachjax.systems.dubins3d import Dubins3D\n\n\n"
                      "@dataclasses.dataclass(frozen=True)\nclass Pend(Dubins3D):\n    pass\n")
    monkeypatch.syspath_prepend(str(folder))
    pend = importlib.import_module("pend_source_probe")
    run = tmp_path / "run"
    train(pend.Pend(), dataclasses.replace(TINY, num_steps=4, pretrain_iters=1, counter_end=3), run, progress=False)
    source = json.loads((run / "config.json").read_text())["system_source"]
    import hashlib

    assert source == {"import_path": "pend_source_probe:Pend", "module_file": str(module.resolve()),
                      "module_sha256": hashlib.sha256(module.read_bytes()).hexdigest(),
                      "pythonpath": str(folder.resolve())}
    assert type(load_trained(run).system) is pend.Pend
    # elsewhere: the module is not importable; the error says what to put on PYTHONPATH
    monkeypatch.delitem(sys.modules, "pend_source_probe")
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p != str(folder)])
    with pytest.raises(ValueError, match=rf"trained with pend_source_probe:Pend from {module.resolve()} \(sha256 "
                                         rf"[0-9a-f]{{12}}\.\.\.\); to load it here, put {folder.resolve()} on "
                                         "PYTHONPATH or install that module"):
        load_trained(run)
    from reachjax.training.loading import run_system  # what verify and rollout read: the same hint

    with pytest.raises(ValueError, match=rf"to load it here, put {folder.resolve()} on PYTHONPATH"):
        run_system(run, trust=True)
    # the module edited since: loads, with a warning that the network was trained for other code
    module.write_text(module.read_text() + "\n# edited\n")
    monkeypatch.syspath_prepend(str(folder))
    from reachjax.systems import allow_recorded_imports

    with allow_recorded_imports(trust=True), pytest.warns(  # the user consents to the recorded import path
            UserWarning, match="that file has changed since; the value function was not trained for"):
        load_trained(run)


def test_a_system_defined_in_a_script_warns_that_no_other_process_can_import_it():
    from reachjax.training.checkpoints import system_source

    assert system_source(type(SYSTEM)) is None  # shipped: the name is enough
    main_class = type("Scripted", (type(SYSTEM),), {"__module__": "__main__"})
    with pytest.warns(UserWarning, match="which no other process can import"):
        assert system_source(main_class)["module_file"] is None


# ---------------------------------------------------------------------------- the sharded engine's pool


@pytest.mark.slow
def test_the_sharded_engine_shrinks_its_pool_to_a_small_job(monkeypatch):
    from reachjax.simulate import parallel
    from reachjax.simulate.rollouts import RolloutSettings, rollout
    from reachjax.value.base import ValueFunction

    value = ValueFunction(SYSTEM, lambda p, t, x: jnp.linalg.norm(x[:2]) - 0.3)
    states = np.asarray(SYSTEM.sample_test_box(__import__("jax").random.PRNGKey(3), 5))
    settings = RolloutSettings(dt=0.05, chunk_size=65536)
    mesh = parallel.device_mesh(__import__("jax").devices()[:1])
    sizes = []
    real = parallel.chunked_map
    monkeypatch.setattr(parallel, "chunked_map",
                        lambda fn, x, size, **kw: sizes.append(size) or real(fn, x, size, **kw))
    full = parallel.sharded_rollout(value, states, settings, mesh=mesh)
    assert sizes == [8]  # 5 states: a batch of 8, not of 65,536
    early = parallel.sharded_early_exit_rollout(value, states, settings, mesh=mesh)
    steps = settings.num_steps(settings.resolve_horizon(SYSTEM.t_max))
    assert early.slot_steps <= 16 * steps  # 8 slots (blocks of steps round up), not 65,536
    reference = rollout(value, states, RolloutSettings(dt=0.05))
    np.testing.assert_array_equal(full.unsafe, reference.unsafe)
    np.testing.assert_array_equal(early.unsafe, reference.unsafe)


# ---------------------------------------------------------------------------- --distributed without a coordinator


def _closed_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # closed again when the block ends: nothing listens there


def test_a_process_without_its_coordinator_says_what_it_waits_for_and_times_out(tmp_path, capsys, monkeypatch):
    import time

    port = _closed_port()
    monkeypatch.setenv("REACHJAX_COORDINATOR", f"127.0.0.1:{port}")
    monkeypatch.setenv("REACHJAX_NUM_PROCESSES", "2")
    monkeypatch.setenv("REACHJAX_PROCESS_ID", "1")
    started = time.monotonic()
    assert main(_verify_args(tmp_path / "v", "--distributed", "--distributed-timeout", "1")) == 2
    assert time.monotonic() - started < 30
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0] == (f"verify: process 1 of 2: waiting up to 1 s for the coordinator (process 0) to listen at "
                      f"127.0.0.1:{port}")
    assert err[1] == (f"error: process 1 of 2: no coordinator listened at 127.0.0.1:{port} within 1 s; start "
                      "process 0 (the coordinator) first, or check REACHJAX_COORDINATOR"), err
    assert len(err) == 2 and not (tmp_path / "v").exists()
