"""``reachjax.training.refit``: outlier-adjusted retraining (weights, validation proxy, label caching,
resumable refit) and the refit gate (docs/method.md §7)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.refit_gate_variance import criterion_spread, synthetic_labels
from reachjax.certificates.scenario import scenario_epsilon
from reachjax.simulate import engine
from reachjax.simulate.rollouts import RolloutSettings
from reachjax.systems import make_system
from reachjax.training import refit as oa
from reachjax.util.streams import Stream, stream_key
from reachjax.value.base import ValueModel


def test_error_weights_mirror_for_reach():
    v = jnp.array([0.0, 1.0, 2.0])
    j = jnp.array([1.0, 1.0, 1.0])
    # avoid: V < J is conservative (claims less safety than the rollout shows)
    np.testing.assert_allclose(oa.error_weights(v, j, "avoid", 1e-3), [1e-3, 1.0, 1.0])
    np.testing.assert_allclose(oa.error_weights(v, j, "reach", 1e-3), [1.0, 1.0, 1e-3])


def test_weighted_mse_by_hand():
    system = make_system("dubins3d", "avoid")
    model = ValueModel(system, hidden_features=8, num_hidden_layers=1)
    params = model.init(jax.random.PRNGKey(0))
    x = system.sample_test_box(jax.random.PRNGKey(1), 6)
    v = jax.vmap(model.raw_value, in_axes=(None, None, 0))(params, 1.0, x)
    j = v + jnp.array([0.1, -0.2, 0.3, -0.4, 0.0, 0.5])
    w = np.where(np.asarray(v) < np.asarray(j), 1e-3, 1.0)
    expected = np.mean(w * (np.asarray(v) - np.asarray(j)) ** 2)
    np.testing.assert_allclose(oa.weighted_mse(model.bind(params), x, j, 1e-3), expected, rtol=1e-5)


def test_validation_score():
    values = np.array([0.5, 0.2, -0.1, 0.9])
    costs = np.array([-1.0, 0.3, -0.5, 0.2])
    assert oa.validation_score(values, costs, "avoid") == 0.5  # max V over J <= 0
    assert oa.validation_score(values, costs, "reach") == pytest.approx(-0.2)  # -min V over J >= 0
    assert oa.validation_score(values, np.ones(4), "avoid") == -np.inf
    # recoverable fraction: share of states strictly beyond that level
    assert oa.recoverable_fraction(values, costs, "avoid") == np.mean(values > 0.5)
    assert oa.recoverable_fraction(values, costs, "reach") == np.mean(values < 0.2)
    assert oa.selection_score(values, costs, "avoid", "recoverable_volume") == -np.mean(values > 0.5)
    assert oa.selection_score(values, costs, "avoid", "max_unsafe_value") == 0.5
    with pytest.raises(ValueError, match="selection must be one of"):
        oa.RetrainSettings(selection="best")


def test_settings_errors():
    with pytest.raises(ValueError, match="conservative_weight"):
        oa.RetrainSettings(conservative_weight=0.0)
    with pytest.raises(ValueError, match="num_steps"):
        oa.RetrainSettings(num_steps=0)


def _setup(tmp_path):
    system = make_system("dubins3d", "avoid", t_max=0.05)
    model = ValueModel(system, hidden_features=16, num_hidden_layers=1)
    value = model.bind(model.init(jax.random.PRNGKey(0)))
    settings = oa.RetrainSettings(num_labels=120, num_steps=20, batch_size=32, eval_every=5, lr=1e-3)
    labels = oa.cost_labels(value, settings, tmp_path / "labels.npz", RolloutSettings(dt=0.01))
    return value, settings, labels


def test_labels_cached_and_refused_when_settings_differ(tmp_path, monkeypatch):
    value, settings, labels = _setup(tmp_path)
    assert labels.train_states.shape == (96, 3) and labels.val_costs.shape == (24,)
    monkeypatch.setattr(engine, "rollout", lambda *a, **k: pytest.fail("cached labels were recomputed"))
    again = oa.cost_labels(value, settings, tmp_path / "labels.npz", RolloutSettings(dt=0.01))
    np.testing.assert_array_equal(again.train_costs, labels.train_costs)  # no recompute
    with pytest.raises(ValueError, match="holds labels made with"):
        oa.cost_labels(value, oa.RetrainSettings(num_labels=130), tmp_path / "labels.npz",
                       RolloutSettings(dt=0.01))
    # another policy (same shapes, other weights) is refused too: labels are keyed on the policy
    other = jax.tree.map(lambda w: w + 1e-3, value)
    with pytest.raises(ValueError, match="holds labels made with"):
        oa.cost_labels(other, settings, tmp_path / "labels.npz", RolloutSettings(dt=0.01))


def test_interrupted_label_collection_resumes_where_it_stopped(tmp_path, monkeypatch):
    value, settings, labels = _setup(tmp_path)  # 120 labels in one go
    calls = []
    real = engine.rollout  # the default engine's rollout (reachjax.simulate.engine runs the labels' rollouts)

    def flaky(value_, states, rs, **kw):
        calls.append(len(states))
        if len(calls) == 3:
            raise KeyboardInterrupt  # killed during the third block
        return real(value_, states, rs, **kw)

    monkeypatch.setattr(engine, "rollout", flaky)
    path = tmp_path / "b" / "labels.npz"
    path.parent.mkdir()
    with pytest.raises(KeyboardInterrupt):
        oa.cost_labels(value, settings, path, RolloutSettings(dt=0.01), block=50)
    assert not path.exists() and (tmp_path / "b" / "labels.partial.npz").exists()
    calls.clear()
    monkeypatch.setattr(engine, "rollout", lambda *a, **k: (calls.append(len(a[1])), real(*a, **k))[1])
    resumed = oa.cost_labels(value, settings, path, RolloutSettings(dt=0.01), block=50)
    assert calls == [20]  # only the last block is rolled out again
    for key in oa.LABEL_FIELDS:
        np.testing.assert_array_equal(getattr(resumed, key), getattr(labels, key))
    assert not (tmp_path / "b" / "labels.partial.npz").exists()


@pytest.mark.slow
def test_retrain_improves_score_and_resumes_identically(tmp_path):
    value, settings, labels = _setup(tmp_path)
    refit = oa.retrain(value, labels, settings, tmp_path / "a")
    full, history = refit.value, refit.history
    assert isinstance(refit, oa.RefitResult) and full.model == value.model
    assert [h["step"] for h in history] == [5, 10, 15, 20]
    start = oa.validation_score(
        jax.vmap(value.value, in_axes=(None, 0))(value.system.t_max, labels.val_states),
        labels.val_costs, "avoid")
    assert min(h["validation_score"] for h in history) <= start
    # interrupted after 10 steps, then rerun with the same call: same result
    half = oa.RetrainSettings(**{**settings.__dict__, "num_steps": 10})
    oa.retrain(value, labels, half, tmp_path / "b")
    with pytest.raises(ValueError, match="holds a refit made with"):
        oa.retrain(value, labels, dataclasses.replace(settings, lr=2e-3), tmp_path / "a")
    refit_b = oa.retrain(value, labels, settings, tmp_path / "b")
    resumed, history_b = refit_b.value, refit_b.history
    assert history_b == history
    # a refit directory of another policy is refused, not resumed
    other = jax.tree.map(lambda w: w * 1.01, value)
    with pytest.raises(ValueError, match=r"holds a refit made with other settings.*policy"):
        oa.retrain(other, labels, settings, tmp_path / "b")
    for a, b in zip(jax.tree.leaves(full), jax.tree.leaves(resumed), strict=True):
        np.testing.assert_array_equal(a, b)


def test_extra_labels_replace_the_last_uniform_training_labels_and_keep_validation():
    rng = np.random.default_rng(0)
    labels = oa.Labels(train_states=rng.normal(size=(10, 3)).astype(np.float32), train_costs=np.arange(10.0),
                       val_states=rng.normal(size=(4, 3)).astype(np.float32), val_costs=np.arange(4.0))
    extra = rng.normal(size=(3, 3)).astype(np.float32)
    out = oa.with_extra_labels(labels, extra, [-1.0, -2.0, -3.0], replace_last=3)
    assert len(out.train_states) == 10  # the same total: three uniform labels gave way
    np.testing.assert_array_equal(out.train_states[:7], labels.train_states[:7])
    np.testing.assert_array_equal(out.train_states[7:], extra)
    np.testing.assert_array_equal(out.train_costs[7:], [-1.0, -2.0, -3.0])
    assert out.val_states is labels.val_states and out.val_costs is labels.val_costs
    with pytest.raises(ValueError, match="replace_last"):
        oa.with_extra_labels(labels, extra, [0.0, 0.0, 0.0], replace_last=10)
    with pytest.raises(ValueError, match="one entry per extra state"):
        oa.with_extra_labels(labels, extra, [0.0])


def test_refit_seed_0_is_the_studys_refit_and_others_are_new_streams():
    settings = oa.RetrainSettings(seed=4)
    same = oa.minibatch_key(settings)
    np.testing.assert_array_equal(same, stream_key(4, Stream.REFIT_MINIBATCH))  # seed 4's own stream
    assert not np.array_equal(same, jax.random.PRNGKey(5))  # not seed 5's root key (the old seed + 1)
    others = [np.asarray(oa.minibatch_key(dataclasses.replace(settings, refit_seed=r))) for r in (1, 2)]
    assert not np.array_equal(others[0], same) and not np.array_equal(others[0], others[1])
    for bad in (-1, 1.5, 2 ** 31):
        with pytest.raises(ValueError, match="refit_seed must be an integer"):
            oa.RetrainSettings(refit_seed=bad)


@pytest.mark.slow
def test_the_start_never_competes_and_patience_ends_the_refit(tmp_path):
    """With no unsafe validation state every checkpoint ties the start; the old gate kept the
    start, this one keeps the first refit checkpoint, and with patience 1 stops one evaluation
    later; a rerun of the finished refit gives the same without a step."""
    value, settings, labels = _setup(tmp_path)
    labels = dataclasses.replace(labels, val_costs=np.abs(labels.val_costs) + 1.0)  # all safe: every score ties
    settings = dataclasses.replace(settings, patience=1, selection="certified_fraction", selection_k=2)
    refit = oa.retrain(value, labels, settings, tmp_path / "r")
    assert [h["step"] for h in refit.history] == [5, 10]
    assert (refit.selected_step, refit.steps_run, refit.stopped) == (5, 10, "patience")
    changed = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(refit.value), jax.tree.leaves(value),
                                                        strict=True)]
    assert any(changed)  # a refit checkpoint, not the start
    again = oa.retrain(value, labels, settings, tmp_path / "r")
    assert again.history == refit.history and again.selected_step == 5
    for a, b in zip(jax.tree.leaves(again.value), jax.tree.leaves(refit.value), strict=True):
        np.testing.assert_array_equal(a, b)


def test_certified_fraction_counts_k_violators_and_k0_is_recoverable_fraction():
    values = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3])
    costs = np.array([1.0, -1.0, 1.0, -1.0, 1.0, 1.0, 1.0])  # unsafe (J <= 0) at V = 0.8 and 0.6
    assert oa.certified_fraction(values, costs, "avoid", 0) == oa.recoverable_fraction(values, costs, "avoid") == 1 / 7
    assert oa.certified_fraction(values, costs, "avoid", 1) == 3 / 7  # beyond the second worst (0.6)
    assert oa.certified_fraction(values, costs, "avoid", 2) == 1.0  # two unsafe states, budget two
    assert oa.selection_score(values, costs, "avoid", "certified_fraction", 1) == -3 / 7
    # reach mirrors: unsafe is J >= 0, the set is {V < level}
    assert oa.certified_fraction(-values, -costs, "reach", 1) == 3 / 7
    with pytest.raises(ValueError, match="selection_k"):
        oa.RetrainSettings(selection_k=-1)
    with pytest.raises(ValueError, match="patience"):
        oa.RetrainSettings(patience=0)


def test_certified_fraction_varies_less_than_the_single_worst_violator():
    """Over resampled validation subsets of the same synthetic labels, the k = 16 criterion's
    standard deviation is well below that of k = 0 (the share above the worst violator)."""
    values, costs = synthetic_labels(np.random.default_rng(0), 75_000)
    spread = criterion_spread(values, costs, subset=15_000, repeats=100, ks=(0, 16), seed=1)
    assert spread[16]["sd"] < 0.75 * spread[0]["sd"]


def _rows(scores):
    return [{"step": 10 * (i + 1), "validation_score": s} for i, s in enumerate(scores)]


def test_the_refit_stops_on_patience_or_budget_and_keeps_the_first_best_checkpoint():
    settings = oa.RetrainSettings(num_steps=100, eval_every=10, patience=2)
    assert oa.stop_reason([], settings) is None
    assert oa.stop_reason(_rows([-0.5, -0.6]), settings) is None
    assert oa.stop_reason(_rows([-0.5, -0.6, -0.6]), settings) is None  # one evaluation without improvement
    assert oa.stop_reason(_rows([-0.5, -0.6, -0.6, -0.55]), settings) == "patience"
    assert oa.selected_index(_rows([-0.5, -0.6, -0.6, -0.55])) == 1  # the first of the tied best
    assert oa.stop_reason(_rows([-0.1 * i for i in range(10)]), settings) == "budget"
    assert oa.stop_reason(_rows([-0.5, -0.6, -0.6, -0.55]), oa.RetrainSettings(num_steps=100)) is None


def _boundary_rate(k: int, n: int, beta: float) -> float:
    """A true violation rate just above ``scenario_epsilon(k, n, beta)``: a tube whose
    certificate is wrong with probability just under ``beta``."""
    return float(scenario_epsilon(k, n, beta)) * (1 + 1e-9)


def _miscoverage(rates, n, beta_each, repeats, rng):
    """Share of repetitions in which the reported tube's claim (true rate <= eps(K, n,
    beta_each)) is false, the report chosen adversarially: any false claim among the tubes."""
    table = np.asarray(scenario_epsilon(np.arange(n + 1), n, beta_each))
    wrong = np.zeros(repeats, bool)
    for p in rates:
        k = rng.binomial(n, p, repeats)
        wrong |= table[k] < p
    return wrong.mean()


def test_the_two_tube_rule_keeps_miscoverage_at_most_beta():
    """Two tubes, each at the worst case of its own test (true rate at the boundary, independent
    samples): certifying each at beta / 2 and reporting either keeps the miscoverage <= beta;
    certifying each at beta and reporting the better would not (about 2 beta)."""
    rng = np.random.default_rng(7)
    n, beta, repeats = 400, 0.1, 200_000
    se = np.sqrt(beta * (1 - beta) / repeats)
    rates = [_boundary_rate(3, n, beta / 2), _boundary_rate(8, n, beta / 2)]
    rule = _miscoverage(rates, n, beta / 2, repeats, rng)
    assert rule <= beta + 3 * se
    assert rule > 0.8 * beta  # the bound is nearly attained: the test would see a broken split
    naive_rates = [_boundary_rate(3, n, beta), _boundary_rate(8, n, beta)]
    naive = _miscoverage(naive_rates, n, beta, repeats, rng)
    assert naive > beta + 10 * se


def test_labels_are_typed_and_a_dict_is_refused_with_the_fix(tmp_path):
    rng = np.random.default_rng(1)
    fields = {"train_states": rng.normal(size=(6, 3)).astype(np.float32),
              "train_costs": np.arange(6.0, dtype=np.float32),
              "val_states": rng.normal(size=(2, 3)).astype(np.float32), "val_costs": -np.arange(2.0, dtype=np.float32)}
    labels = oa.Labels.from_dict(fields)
    assert set(labels.as_dict()) == set(oa.LABEL_FIELDS) and labels.as_dict()["val_costs"] is fields["val_costs"]
    np.testing.assert_array_equal(labels.states, np.concatenate([fields["val_states"], fields["train_states"]]))
    np.testing.assert_array_equal(labels.costs, [-0.0, -1.0, 0, 1, 2, 3, 4, 5])  # validation first
    with pytest.raises(ValueError, match="missing"):
        oa.Labels.from_dict({"train_states": fields["train_states"]})
    with pytest.raises(ValueError, match="train_costs"):
        oa.Labels(fields["train_states"], fields["train_costs"][:3], fields["val_states"], fields["val_costs"])
    with pytest.raises(TypeError, match=r"Labels\.from_dict"):
        oa.retrain(None, fields, oa.RetrainSettings(), tmp_path)
    with pytest.raises(TypeError, match=r"Labels\.from_dict"):
        oa.with_extra_labels(fields, fields["val_states"], [0.0, 0.0])


def test_a_labels_file_of_the_dict_era_still_loads(tmp_path, monkeypatch):
    value, settings, labels = _setup(tmp_path)  # the file layout: meta + the four arrays by name
    with np.load(tmp_path / "labels.npz") as stored:
        assert sorted(stored.files) == sorted(("meta", *oa.LABEL_FIELDS))
        meta = stored["meta"]
    np.savez(tmp_path / "old.npz", meta=meta, **{k: getattr(labels, k) for k in oa.LABEL_FIELDS})
    monkeypatch.setattr(engine, "rollout", lambda *a, **k: pytest.fail("cached labels were recomputed"))
    again = oa.cost_labels(value, settings, tmp_path / "old.npz", RolloutSettings(dt=0.01))
    assert isinstance(again, oa.Labels)
    np.testing.assert_array_equal(again.val_states, labels.val_states)


def test_the_gate_replay_reads_an_earlier_runs_labels_and_reports_their_meta(tmp_path):
    from benchmarks.gate_replay import read_labels
    from reachjax.study.pipeline import tree_checksum
    from reachjax.util.files import atomic_save_npz

    rng = np.random.default_rng(0)
    arrays = {"train_states": rng.normal(size=(6, 3)), "train_costs": rng.normal(size=6),
              "val_states": rng.normal(size=(4, 3)), "val_costs": rng.normal(size=4)}
    path = tmp_path / "labels.npz"
    atomic_save_npz(path, meta=np.asarray('{"num_labels": 10}'), **arrays)
    labels, meta = read_labels(path)
    assert meta == '{"num_labels": 10}'  # reported, not compared with today's settings
    assert tree_checksum(labels.as_dict()) == tree_checksum(oa.Labels.from_dict(arrays).as_dict())
    del arrays["val_costs"]
    atomic_save_npz(path, **arrays)
    with pytest.raises(ValueError, match="val_costs"):
        read_labels(path)
