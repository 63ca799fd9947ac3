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
    assert "verify: up to 10 rollouts (10 from the learned set, 0 iterative rounds)" in err, err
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
    assert m["tube_iou"] == m["iou"] == pytest.approx(2 / 4)
    assert m["complement_iou"] == pytest.approx(2 / 4)
    m = brt_metrics(np.array([-1.0, 1.0, 1.0, 1.0]), np.array([-1.0, -1.0, 1.0, 1.0]), "avoid")
    assert m["tube_iou"] == pytest.approx(1 / 2) and m["complement_iou"] == pytest.approx(2 / 3)
    assert m["sets"] == {"tube_iou": "unsafe tube (BRT, V <= 0)", "complement_iou": "safe set (V > 0)"}
