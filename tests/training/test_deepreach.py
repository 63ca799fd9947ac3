"""``reachjax.training.deepreach``: the curriculum sampler, presets, resumable runs, exact boundaries,
the horizon reached."""

from __future__ import annotations

import dataclasses
import json
import warnings

import jax
import numpy as np
import pytest

from reachjax.cli import main as cli_main
from reachjax.systems import Dubins3D, make_system
from reachjax.training import deepreach as training
from reachjax.training.deepreach import (
    TrainSettings,
    curriculum_horizon,
    load_trained,
    preset_settings,
    sample_batch,
    train,
)
from reachjax.util.safe_load import read_jsonl
from reachjax.value.base import batched_values
from reachjax.value.normalisation import default_normalisation

TINY = TrainSettings(numpoints=64, pretrain_iters=3, counter_end=4, num_steps=8, num_src_samples=8, lr=1e-3,
                     hidden_features=16, num_hidden_layers=1, checkpoint_every=3, log_every=2, seed=1)


SYSTEM = make_system("dubins3d", "avoid")


def leaves_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True))


def test_curriculum_horizon_schedule():
    st = dataclasses.replace(TINY, pretrain_iters=5, counter_end=10, num_steps=30)
    h = np.array([float(curriculum_horizon(k, st, 2.0)) for k in range(30)])
    np.testing.assert_array_equal(h[:6], 0.0)  # pretraining, then c = 0 at the first curriculum step
    np.testing.assert_allclose(h[5:16], 2.0 * np.arange(11) / 10, rtol=1e-6)  # linear ramp
    np.testing.assert_array_equal(h[15:], 2.0)  # flat at T


def test_sampler_is_pure_and_follows_the_curriculum():
    system = make_system("rocket_landing")  # non-zero state mean: the training box, not the test box
    st = dataclasses.replace(TINY, numpoints=2000, num_src_samples=300, pretrain_iters=2, counter_end=4)
    sample = jax.jit(lambda key, step: sample_batch(system, st, key, step))
    key = jax.random.PRNGKey(7)
    t, x = (np.asarray(a) for a in sample(key, 3))  # horizon T / 4
    t_again, x_again = (np.asarray(a) for a in sample(key, 3))
    np.testing.assert_array_equal(t, t_again)
    np.testing.assert_array_equal(x, x_again)
    t_next, x_next = (np.asarray(a) for a in sample(key, 4))
    assert not np.allclose(x, x_next) and not np.allclose(t[:1700], t_next[:1700])
    assert t.shape == (2000,) and x.shape == (2000, system.state_dim)
    np.testing.assert_array_equal(t[-300:], 0.0)  # src rows
    assert np.all(t[:-300] > 0) and np.all(t[:-300] <= system.t_max / 4) and t[:-300].max() > 0.2
    norm = default_normalisation(system)
    mean, var = np.asarray(norm.state_mean), np.asarray(norm.state_var)
    assert np.all(np.abs(x - mean) <= var * (1 + 1e-6))
    # uniform over the whole training box: angles reach beyond +-pi (alpha = 1.2); py centred on 80
    assert np.abs(x[:, 2]).max() > 1.1 * np.pi and abs(x[:, 1].mean() - 80.0) < 5.0
    t_pre, _ = sample(key, 1)
    np.testing.assert_array_equal(np.asarray(t_pre), 0.0)  # pretraining: all t = 0


def test_presets_and_errors():
    for name in ("dubins3d", "air3d", "multivehicle", "rocket_landing", "rocket_landing_nogo"):
        for preset in ("quick", "paper"):
            st = preset_settings(name, None, preset)
            assert st.num_steps >= st.pretrain_iters and st.numpoints > st.num_src_samples
    paper = preset_settings("multivehicle", "avoid", "paper")
    assert (paper.numpoints, paper.pretrain_iters, paper.counter_end, paper.num_steps, paper.num_src_samples,
            paper.lr, paper.hidden_features, paper.num_hidden_layers) == (65000, 60000, 100000, 160000, 10000,
                                                                          2e-5, 512, 3)
    with pytest.raises(ValueError, match="dubins3d"):
        preset_settings("unicycle", None, "quick")
    with pytest.raises(ValueError, match="quick"):
        preset_settings("dubins3d", None, "huge")
    with pytest.raises(ValueError, match="mode"):
        preset_settings("multivehicle", "reach", "quick")
    with pytest.raises(ValueError, match="boundary"):
        dataclasses.replace(TINY, boundary="hard")
    with pytest.raises(ValueError, match="num_src_samples"):
        dataclasses.replace(TINY, num_src_samples=65)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One uninterrupted run, and one killed after 5 of 8 steps (last checkpoint at 3) then resumed."""
    root = tmp_path_factory.mktemp("runs")
    full = train(SYSTEM, TINY, root / "full", progress=False)
    part = train(SYSTEM, TINY, root / "resumed", progress=False, max_steps=5)
    ckpt_steps = sorted(int(p.name) for p in (root / "resumed" / "checkpoints").iterdir() if p.name.isdigit())
    resumed = train(SYSTEM, TINY, root / "resumed", progress=True, resume=True)
    return dict(root=root, full=full, part=part, resumed=resumed, ckpt_steps_after_kill=ckpt_steps)


@pytest.mark.slow
def test_resume_gives_the_same_parameters(runs):
    full, part, resumed = runs["full"], runs["part"], runs["resumed"]
    assert (full.step, part.step, resumed.step) == (8, 5, 8)
    assert runs["ckpt_steps_after_kill"] == [3]  # the kill lost steps 3 and 4: they are redone
    assert not leaves_equal(part.value.params, full.value.params)
    assert leaves_equal(resumed.value.params, full.value.params)
    keys = ("step", "loss", "loss_pde", "loss_bc", "w_bc", "horizon")
    rec_full = [{k: r[k] for k in keys} for r in read_jsonl(full.metrics_path)]
    rec_resumed = [{k: r[k] for k in keys} for r in read_jsonl(resumed.metrics_path)]
    assert rec_full == rec_resumed and [r["step"] for r in rec_full] == [1, 3, 5, 7]
    assert rec_full[0]["loss_pde"] == 0.0 and rec_full[0]["horizon"] == 0.0  # pretraining
    assert rec_full[-1]["horizon"] == pytest.approx(1.0) and rec_full[-1]["loss_pde"] > 0
    assert all(np.isfinite(r["loss"]) for r in rec_full)
    config = json.loads((runs["root"] / "full" / "config.json").read_text())
    assert config["system"]["name"] == "dubins3d" and config["settings"]["numpoints"] == 64
    assert config["versions"]["jax"] == jax.__version__
    # resuming a finished run is a no-op
    again = train(SYSTEM, TINY, runs["root"] / "full", progress=False, resume=True)
    assert again.step == 8 and leaves_equal(again.value.params, full.value.params)


@pytest.mark.slow
def test_exact_boundary_training(tmp_path):
    st = dataclasses.replace(TINY, boundary="exact")
    out = tmp_path / "exact"
    first = train(SYSTEM, st, out, progress=False, max_steps=3)
    init = training.init_train_state(st.value_model(SYSTEM), st).params
    assert leaves_equal(first.value.params, init)  # pretraining does nothing without a boundary loss
    done = train(SYSTEM, st, out, progress=False, resume=True)
    assert done.step == 8 and not leaves_equal(done.value.params, init)
    records = read_jsonl(done.metrics_path)
    assert all(r["loss_bc"] == 0.0 for r in records) and records[-1]["loss_pde"] > 0
    value = load_trained(out)
    x = SYSTEM.sample_test_box(jax.random.PRNGKey(0), 32)
    np.testing.assert_array_equal(np.asarray(batched_values(value, 0.0, x)),
                                  np.asarray(jax.vmap(SYSTEM.target)(x)))


class _Stop(Exception):
    """Raised by a stand-in for the training loop: the checks before it have run."""


def _stop(*args, **kwargs):
    raise _Stop


def _pretraining_warnings(record) -> list[str]:
    return [str(w.message) for w in record if "is at most pretrain_iters" in str(w.message)]


def test_a_run_that_is_all_pretraining_is_warned_naming_both_numbers(tmp_path, monkeypatch):
    import warnings

    for piece in ("make_train_step", "init_train_state"):  # no network, no training: the warning comes first
        monkeypatch.setattr(training, piece, lambda *args, **kwargs: None)
    monkeypatch.setattr(training, "run_steps", _stop)
    with pytest.warns(UserWarning, match=r"num_steps \(3, --steps on the command line\) is at most "
                                         r"pretrain_iters \(3\).*never trains the HJB residual"):
        with pytest.raises(_Stop):
            train(SYSTEM, dataclasses.replace(TINY, num_steps=3), tmp_path / "a", progress=False)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        with pytest.raises(_Stop):
            train(SYSTEM, dataclasses.replace(TINY, num_steps=4), tmp_path / "b", progress=False)
    assert _pretraining_warnings(record) == []  # one step past pretraining: no warning
    with pytest.warns(UserWarning, match=r"num_steps \(300, --steps .*pretrain_iters \(500\)"):
        with pytest.raises(_Stop):  # the quick dubins3d preset pretrains 500 steps
            cli_main(["train", "--system", "dubins3d", "--steps", "300", "--out", str(tmp_path / "c"), "--no-progress"])


def test_presets_of_a_system_without_its_own_are_generic_and_say_so(monkeypatch):
    import warnings

    from reachjax.systems import SYSTEMS

    monkeypatch.setitem(SYSTEMS, "my_system", Dubins3D)  # as register_system would
    for name in ("my_system", "dubins_pair"):
        for preset in ("quick", "paper"):
            with pytest.warns(UserWarning, match=f"'{name}' has no '{preset}' preset of its own; using generic sizes "
                                                 r"\(the multivehicle .*Systems with presets: air3d, dubins3d, "
                                                 "dubins3d_wind, multivehicle, rocket_landing, rocket_landing_nogo"):
                generic = preset_settings(name, None, preset)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                assert generic == preset_settings("multivehicle", None, preset)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        for name in ("dubins3d", "air3d", "multivehicle", "rocket_landing", "rocket_landing_nogo"):
            preset_settings(name, None, "quick"), preset_settings(name, None, "paper")
    assert [str(w.message) for w in record if "preset" in str(w.message)] == []


DUBINS_AVOID = make_system("dubins3d", "avoid")


@pytest.mark.slow
def test_a_short_curriculum_warns_and_the_horizon_reached_is_recorded(tmp_path):
    from reachjax.training.deepreach import final_horizon, trained_horizon

    short = dataclasses.replace(TINY, pretrain_iters=3, counter_end=10, num_steps=8)
    assert final_horizon(short, 1.0) == pytest.approx(0.4)  # step 7: 4 of 10 curriculum steps
    with pytest.warns(UserWarning, match=r"below pretrain_iters \+ counter_end \(3 \+ 10\): the curriculum stops "
                                         r"at a horizon of 0.4 s of t_max = 1 s"):
        result = train(DUBINS_AVOID, short, tmp_path / "run", progress=False)
    assert trained_horizon(tmp_path / "run") == pytest.approx(0.4)
    m = result.last_metrics
    assert m["horizon"] == pytest.approx(0.4)
    assert m["residual_mean"] == pytest.approx(m["loss_pde"] / short.numpoints)
    assert m["boundary_error_mean"] == pytest.approx(m["loss_bc"] / short.num_src_samples)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the full curriculum: no warning
        train(DUBINS_AVOID, dataclasses.replace(short, num_steps=13), tmp_path / "full", progress=False)
