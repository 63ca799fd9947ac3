"""Outlier-adjusted verification (docs/method.md §7): retrain ``V(., T)`` on rollout cost labels.

The labelled data are uniform test-box states with the rollout cost ``J`` under the
current policy. The value at ``t = T`` is refit with a weighted MSE that barely
penalises conservative errors (``w = 1e-3`` when ``V < J`` for avoid, ``V > J`` for
reach), so the few states whose learned value is badly optimistic ("outliers")
dominate. The refit's checkpoints alone compete (the starting network never does), on a
validation criterion of the certified volume; the refit stops when it has not improved for
``patience`` evaluations or at its step budget (docs/method.md §7). The rollouts that
certify the new set still use the ORIGINAL policy.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from reachjax.modes import Mode
from reachjax.simulate.engine import Engine
from reachjax.simulate.rollouts import RolloutSettings
from reachjax.systems import system_to_dict
from reachjax.training.checkpoints import run_config
from reachjax.training.runner import LoopSettings, run_steps
from reachjax.types import Array, ArrayLike, PathLike, PyTree
from reachjax.util.files import atomic_save_npz, atomic_write_json
from reachjax.util.fingerprint import fingerprint
from reachjax.util.presets import check_preset, check_study
from reachjax.util.safe_load import load_npz, read_jsonl
from reachjax.util.streams import Stream, stream_key
from reachjax.value.base import NeuralValue, Value, as_value, batched_values

#: The refit gate of the ``quick`` and ``paper-eps`` presets (docs/method.md §7): refit checkpoints
#: only, ``certified_fraction`` at k = 16 (benchmarks/refit_gate_variance.py: about 0.6x the spread
#: of k = 0), until 4 evaluations without improvement or the budget.
GATE: dict[str, Any] = dict(selection="certified_fraction", selection_k=16, patience=4)
#: ``quick`` labels per study: at least one whole-box iterative round at (1e-3, 1e-16), which they
#: double as (36,823 rollouts).
QUICK_LABELS = {"multivehicle": 75_000, "dubins3d": 75_000, "rocket_landing": 150_000, "rocket_landing_nogo": 75_000}
#: ``paper-eps`` labels: at least one iterative round at epsilon 1e-4 (368,396).
PAPER_EPS_LABELS = 400_000
#: Checkpoint-selection criteria of ``retrain`` (see ``RetrainSettings.selection``).
CHECKPOINT_SELECTIONS = ("max_unsafe_value", "recoverable_volume", "certified_fraction")


@dataclasses.dataclass(frozen=True)
class RetrainSettings:
    """Settings of the weighted-MSE refit.

    Attributes:
        num_labels: labelled states in total (train + validation).
        validation_fraction: share of them held out for checkpoint selection.
        conservative_weight: ``w`` on conservative errors (docs/method.md §7: 1e-3).
        lr: Adam learning rate.
        num_steps: Adam steps; ``batch_size`` labels per step.
        eval_every: steps between validation evaluations (and candidate checkpoints).
        seed: labels and minibatch order derive from it.
        refit_seed: the refit's own minibatch stream within ``seed`` (the labels stay
            ``seed``'s): 0 is a study's refit, 1, 2, ... are further refits of the same
            labels, which measure how much the adjusted tube depends on the training's draw.
        selection: checkpoint-selection criterion on the validation split:
            ``"max_unsafe_value"`` (docs/method.md §7: minimise ``max {V : J <= 0}``, mirrored for
            reach) or ``"recoverable_volume"`` (maximise the fraction of validation states
            strictly beyond that level, i.e. inside the largest level set free of
            empirically unsafe validation states; unlike the method's original score it does not
            reward shifting every value towards the unsafe side) or ``"certified_fraction"``
            (maximise the fraction of validation states inside the largest level set holding at
            most ``selection_k`` empirically unsafe validation states: the certificate's own
            shape, a ``k``-th order statistic in place of the single worst violator, of lower
            variance; ``selection_k = 0`` is ``"recoverable_volume"``).
        selection_k: the violation budget of ``"certified_fraction"``.
        patience: stop when this many evaluations in a row did not improve the criterion
            (None: run all ``num_steps``, then the step budget).
    """

    num_labels: int = 20_000
    validation_fraction: float = 0.2
    conservative_weight: float = 1e-3
    lr: float = 2e-5
    num_steps: int = 2_000
    batch_size: int = 4_096
    eval_every: int = 100
    seed: int = 0
    selection: str = "max_unsafe_value"
    refit_seed: int = 0
    selection_k: int = 0
    patience: int | None = None

    def __post_init__(self):
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2 ** 63 - 1):
            raise ValueError(f"seed must be an integer in [0, 2**63 - 1); got {self.seed!r}")
        if not (isinstance(self.refit_seed, int) and 0 <= self.refit_seed < 2 ** 31):
            raise ValueError(f"refit_seed must be an integer in [0, 2**31); got {self.refit_seed!r}")
        if self.selection not in CHECKPOINT_SELECTIONS:
            raise ValueError(f"selection must be one of {CHECKPOINT_SELECTIONS}; got {self.selection!r}")
        if not (isinstance(self.num_labels, int) and self.num_labels >= 10):
            raise ValueError(f"num_labels must be an integer >= 10; got {self.num_labels!r}")
        if not 0 < self.validation_fraction < 1:
            raise ValueError(f"validation_fraction must be in (0, 1); got {self.validation_fraction}")
        if not 0 < self.conservative_weight <= 1:
            raise ValueError(f"conservative_weight must be in (0, 1]; got {self.conservative_weight}")
        if not (isinstance(self.selection_k, int) and self.selection_k >= 0):
            raise ValueError(f"selection_k must be a non-negative integer; got {self.selection_k!r}")
        if self.patience is not None and not (isinstance(self.patience, int) and self.patience >= 1):
            raise ValueError(f"patience must be None or a positive integer (evaluations); got {self.patience!r}")
        for name in ("num_steps", "batch_size", "eval_every"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value > 0):
                raise ValueError(f"{name} must be a positive integer; got {value!r}")

    @classmethod
    def smoke(cls, **overrides: Any) -> RetrainSettings:
        """The ``"smoke"`` study preset: 200 labels, 10 steps (seconds)."""
        return cls(**{**dict(num_labels=200, num_steps=10, batch_size=64, eval_every=5, lr=1e-3,
                             selection="recoverable_volume", patience=1), **overrides})

    @classmethod
    def quick(cls, study: str, **overrides: Any) -> RetrainSettings:
        """The ``"quick"`` study preset of ``study`` (a key of ``QUICK_LABELS``): its labels, 1,200
        steps and the refit gate ``GATE`` (docs/method.md §7)."""
        check_study(study, QUICK_LABELS)
        return cls(**{**dict(num_labels=QUICK_LABELS[study], num_steps=1_200, batch_size=2048, eval_every=50,
                             lr=2e-5, **GATE), **overrides})

    @classmethod
    def paper(cls, **overrides: Any) -> RetrainSettings:
        """The ``"paper"`` study preset: 1,000,000 labels, 20,000 steps (GPU scale)."""
        return cls(**{**dict(num_labels=1_000_000, num_steps=20_000, batch_size=65_000, eval_every=500, lr=2e-5,
                             selection="recoverable_volume"), **overrides})

    @classmethod
    def paper_eps(cls, **overrides: Any) -> RetrainSettings:
        """The ``"paper-eps"`` study preset: ``PAPER_EPS_LABELS`` labels, 4,000 steps and the gate."""
        return cls(**{**dict(num_labels=PAPER_EPS_LABELS, num_steps=4_000, batch_size=4096, eval_every=100,
                             lr=2e-5, **GATE), **overrides})

    @classmethod
    def preset(cls, name: str, study: str, **overrides: Any) -> RetrainSettings:
        """The study preset ``name`` (``STUDY_PRESETS``) of ``study`` (a key of ``QUICK_LABELS``,
        which sizes ``"quick"``), with ``overrides``."""
        check_study(study, QUICK_LABELS)
        check_preset(name)
        if name == "quick":
            return cls.quick(study, **overrides)
        return {"smoke": cls.smoke, "paper": cls.paper, "paper-eps": cls.paper_eps}[name](**overrides)


#: The arrays of a ``Labels`` (also the entries of its npz file, beside ``meta``).
LABEL_FIELDS = ("train_states", "train_costs", "val_states", "val_costs")


@dataclasses.dataclass(frozen=True, eq=False)
class Labels:
    """Rollout cost labels of the refit (docs/method.md §7), split into training and validation.

    Attributes:
        train_states: ``(n_train, d)`` float32 test-box states the refit fits.
        train_costs: ``(n_train,)`` float32 rollout costs ``J`` of them (units of the value
            function; NaN where a rollout was non-finite).
        val_states: ``(n_val, d)`` float32 uniform test-box states of checkpoint selection.
        val_costs: ``(n_val,)`` float32 rollout costs of them.
    """

    train_states: np.ndarray
    train_costs: np.ndarray
    val_states: np.ndarray
    val_costs: np.ndarray

    def __post_init__(self):
        for split in ("train", "val"):
            states, costs = getattr(self, f"{split}_states"), getattr(self, f"{split}_costs")
            if np.ndim(states) != 2 or np.shape(costs) != (np.shape(states)[0],):
                raise ValueError(f"Labels.{split}_states must be (n, d) and {split}_costs (n,); "
                                 f"got {np.shape(states)} and {np.shape(costs)}")

    def as_dict(self) -> dict[str, np.ndarray]:
        """The four arrays by name (``LABEL_FIELDS``), as in the npz file."""
        return {name: getattr(self, name) for name in LABEL_FIELDS}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Labels:
        """Labels from a mapping with the ``LABEL_FIELDS`` keys (e.g. an older caller's dict)."""
        missing = [name for name in LABEL_FIELDS if name not in data]
        if missing:
            raise ValueError(f"labels need the entries {LABEL_FIELDS}; missing {missing}")
        return cls(**{name: data[name] for name in LABEL_FIELDS})

    @property
    def states(self) -> np.ndarray:
        """``(n_val + n_train, d)``: every labelled state, validation first (the sampling order)."""
        return np.concatenate([self.val_states, self.train_states])

    @property
    def costs(self) -> np.ndarray:
        """``(n_val + n_train,)``: the costs of ``states``."""
        return np.concatenate([self.val_costs, self.train_costs])


def cost_labels(value: Value, settings: RetrainSettings, path: PathLike,
                rollout_settings: RolloutSettings = RolloutSettings(), *, progress: bool = False,
                block: int = 8192, engine: Engine | None = None) -> Labels:
    """Uniform states and their rollout costs, cached in ``path`` (npz) across reruns.

    Returns the ``Labels`` (training and validation splits). A cached
    file made with other settings is refused rather than silently reused. Rollouts run
    ``block`` states at a time and the costs done so far are saved (atomically) to
    ``<path>.partial.npz`` after each block, so an interrupted collection resumes there.
    ``engine`` (``reachjax.simulate.engine``; default: the default device) runs the rollouts; the
    costs do not depend on it.
    """
    engine = Engine() if engine is None else engine
    value = as_value(value)
    system = value.system
    path = Path(path)
    meta = {"num_labels": settings.num_labels, "validation_fraction": settings.validation_fraction,
            "seed": settings.seed, "dt": rollout_settings.dt, "horizon": rollout_settings.horizon,
            "system": system.name, "mode": system.mode, "policy": value.fingerprint()}
    if path.exists():
        return Labels.from_dict(_load_labels(path, meta))
    states = np.asarray(system.sample_test_box(stream_key(settings.seed, Stream.LABELS), settings.num_labels))
    partial = path.with_name(path.name.removesuffix(".npz") + ".partial.npz")
    costs = np.full((settings.num_labels,), np.nan, np.float32)
    done = 0
    if partial.exists():
        old = _load_labels(partial, meta)
        done = int(old["done"])
        costs[:done] = old["costs"][:done]
    bar = None
    if progress and done < settings.num_labels:
        from tqdm.auto import tqdm
        bar = tqdm(total=settings.num_labels, initial=done, desc=f"cost labels ({system.name})",
                   unit="rollout")
    while done < settings.num_labels:
        stop = min(done + block, settings.num_labels)
        costs[done:stop] = engine.rollout(value, states[done:stop], rollout_settings).costs
        if bar is not None:
            bar.update(stop - done)
        done = stop
        if done < settings.num_labels:
            atomic_save_npz(partial, meta=np.asarray(json.dumps(meta)), done=np.int64(done), costs=costs)
    if bar is not None:
        bar.close()
    n_val = max(1, int(round(settings.validation_fraction * settings.num_labels)))  # noqa: RUF046 (round of a numpy<2 or jax scalar is not an int)
    labels = Labels(train_states=states[n_val:], train_costs=costs[n_val:],
                    val_states=states[:n_val], val_costs=costs[:n_val])
    atomic_save_npz(path, meta=np.asarray(json.dumps(meta)), **labels.as_dict())
    partial.unlink(missing_ok=True)
    return labels


def with_extra_labels(labels: Labels, states: ArrayLike, costs: ArrayLike, *, replace_last: int = 0) -> Labels:
    """Cost labels with ``(m, d)`` extra ``states`` and their ``(m,)`` rollout ``costs``
    (e.g. the falsifier's counterexamples) added to the training split.

    ``replace_last`` drops that many uniform training labels first (the last ones), so a
    comparison at the same total rollouts is possible. The validation split stays uniform:
    checkpoint selection keeps judging recoverable volume on i.i.d. states.
    """
    labels = as_labels(labels)
    states = np.asarray(states, np.float32).reshape(-1, np.shape(labels.train_states)[1])
    costs = np.asarray(costs, np.float32).reshape(-1)
    if costs.shape != (states.shape[0],):
        raise ValueError(f"costs must have one entry per extra state; got {costs.shape} for {states.shape[0]}")
    keep = len(labels.train_states) - int(replace_last)
    if not (isinstance(replace_last, (int, np.integer)) and 0 <= replace_last and keep >= 1):
        raise ValueError(f"replace_last must be an integer in [0, {len(labels.train_states) - 1}]; "
                         f"got {replace_last!r}")
    return dataclasses.replace(labels, train_states=np.concatenate([labels.train_states[:keep], states]),
                               train_costs=np.concatenate([labels.train_costs[:keep], costs]))


def as_labels(labels: Any) -> Labels:
    """``labels`` itself when it is a ``Labels``; a clear TypeError for the old dict form."""
    if isinstance(labels, Labels):
        return labels
    if isinstance(labels, dict):
        raise TypeError("labels must be a reachjax.training.Labels (what cost_labels returns); got a dict: "
                        "wrap it with Labels.from_dict(labels)")
    raise TypeError(f"labels must be a reachjax.training.Labels (what cost_labels returns); "
                    f"got {type(labels).__name__}")


def _load_labels(path: Path, meta: dict) -> dict:
    data = load_npz(path, ("meta",), what="cost labels file")  # bounded: never inflates a crafted file
    try:
        stored = json.loads(str(data["meta"]))
    except json.JSONDecodeError as err:
        raise ValueError(f"cost labels file {path} has an unreadable 'meta' entry ({err})") from None
    if stored != meta:
        raise ValueError(f"{path} holds labels made with {stored}, not {meta}; "
                         "remove it or use another output directory")
    return {k: v for k, v in data.items() if k != "meta"}


def error_weights(values: ArrayLike, costs: ArrayLike, mode: str, conservative_weight: float) -> Array:
    """``w_i``: ``conservative_weight`` where ``V`` errs on the safe side, else 1."""
    return jnp.where(Mode.parse(mode).conservative(values, costs), conservative_weight, 1.0)


def weighted_mse(value: Value, states: Array, costs: Array, conservative_weight: float) -> Array:
    """``(1/n) sum_i w_i (V(x_i, T) - J(x_i))^2`` (docs/method.md §7); rows with a NaN cost add 0."""
    values = batched_values(value, value.system.t_max, states)
    finite = jnp.isfinite(costs)  # a NaN label (non-finite rollout) is unsafe, but has no target value
    costs = jnp.where(finite, costs, 0.0)
    w = jax.lax.stop_gradient(error_weights(values, costs, value.system.mode, conservative_weight))
    return jnp.mean(jnp.where(finite, w * jnp.square(values - costs), 0.0))


def validation_score(values: ArrayLike, costs: ArrayLike, mode: str) -> float:
    """Score to MINIMISE: avoid ``max {V : J <= 0}``; reach ``-min {V : J >= 0}``.

    It is the level beyond which no empirically unsafe validation state lies, a
    proxy for the recoverable volume. ``-inf`` when no validation state is unsafe.
    """
    mode = Mode.parse(mode)
    oriented = mode.sign * np.asarray(values)
    costs = np.asarray(costs)
    unsafe = mode.violation(costs)
    return float(oriented[unsafe].max()) if unsafe.any() else -np.inf


def recoverable_fraction(values: ArrayLike, costs: ArrayLike, mode: str) -> float:
    """Fraction of validation states strictly beyond ``validation_score``'s level (to MAXIMISE).

    Avoid: ``mean[V > max {V : J <= 0}]``; reach: ``mean[V < min {V : J >= 0}]``: the
    empirical volume of the largest level set holding no empirically unsafe state.
    """
    oriented = Mode.parse(mode).sign * np.asarray(values)
    return float(np.mean(oriented > validation_score(values, costs, mode)))


def certified_fraction(values: ArrayLike, costs: ArrayLike, mode: str, k: int = 0) -> float:
    """Fraction of validation states strictly beyond the ``(k+1)``-th most extreme empirically
    unsafe one (to MAXIMISE): the empirical volume of the largest level set holding at most
    ``k`` unsafe validation states; 1.0 with ``k`` or fewer unsafe states. ``k = 0`` is
    ``recoverable_fraction``."""
    mode = Mode.parse(mode)
    oriented = mode.sign * np.asarray(values)
    unsafe = np.sort(oriented[mode.violation(np.asarray(costs))])[::-1]
    if len(unsafe) <= k:
        return 1.0
    return float(np.mean(oriented > unsafe[k]))


def selection_score(values: ArrayLike, costs: ArrayLike, mode: str, selection: str, k: int = 0) -> float:
    """The ``selection`` criterion as a score to minimise (see ``RetrainSettings``)."""
    if selection == "max_unsafe_value":
        return validation_score(values, costs, mode)
    if selection == "certified_fraction":
        return -certified_fraction(values, costs, mode, k)
    return -recoverable_fraction(values, costs, mode)


class RetrainState(NamedTuple):
    """The refit's state: Adam over ``params``, and the best parameters by validation score."""

    step: Any
    params: Any
    opt_state: Any
    best_params: Any
    best_score: Any
    key: Any


def trainable(value: Value) -> tuple[PyTree, Callable[[PyTree], Value]]:
    """``(params, rebuild)``: what the refit optimises (a ``NeuralValue``'s parameter tree, or
    any other value's pytree leaves) and the function that puts new ones back into ``value``."""
    if isinstance(value, NeuralValue):
        return value.params, value.with_params
    leaves, treedef = jax.tree.flatten(value)
    if not leaves:
        raise ValueError(f"{type(value).__name__} has no parameters (pytree leaves) to refit")
    return leaves, treedef.unflatten  # type: ignore[attr-defined]  # jaxlib's PyTreeDef: untyped here


def make_retrain_step(rebuild: Callable[[PyTree], Value], optimizer: optax.GradientTransformation,
                      settings: RetrainSettings, train_states: ArrayLike, train_costs: ArrayLike
                      ) -> Callable[[RetrainState], tuple[RetrainState, dict]]:
    """Jitted ``step(state) -> (state, metrics)``: a minibatch of ``batch_size`` labels drawn
    without replacement from ``fold_in(key, step)``, one Adam step on ``weighted_mse`` of
    ``rebuild(params)``."""
    train_states, train_costs = jnp.asarray(train_states), jnp.asarray(train_costs)
    n_train = train_states.shape[0]
    batch = min(settings.batch_size, n_train)

    @jax.jit
    def step(state: RetrainState):
        idx = jax.random.choice(jax.random.fold_in(state.key, state.step), n_train, (batch,), replace=False)
        loss, grads = jax.value_and_grad(lambda p: weighted_mse(
            rebuild(p), train_states[idx], train_costs[idx], settings.conservative_weight))(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        state = state._replace(step=state.step + 1, params=optax.apply_updates(state.params, updates),
                               opt_state=opt_state)
        return state, {"step": state.step, "loss": loss}

    return step


def _history(rows) -> list[dict]:
    return [{k: r[k] for k in HISTORY_KEYS} for r in rows if "validation_score" in r]


#: Fields of each ``retrain`` history row (one per evaluation).
HISTORY_KEYS = ("step", "loss", "validation_score", "max_unsafe_value", "recoverable_fraction")
#: Why a refit ended (``Refit.stopped``).
STOP_REASONS = ("patience", "budget")


@dataclasses.dataclass(frozen=True)
class RefitResult:
    """What ``retrain`` returns: the refit value function (the best refit checkpoint by the
    validation criterion; the starting network is never selected), one history row per
    evaluation (``HISTORY_KEYS``), the step of the selected checkpoint, the steps run and why
    the refit ended (``STOP_REASONS``: ``patience`` evaluations without improvement, or the
    step budget ``num_steps``)."""

    value: Value
    history: list[dict]
    selected_step: int = 0
    steps_run: int = 0
    stopped: str = "budget"


def retrain(value: Value, labels: Labels, settings: RetrainSettings, out_dir: PathLike, *,
            progress: bool = False) -> RefitResult:
    """Refit ``V(., T)`` of ``value`` on the cost labels; returns a ``RefitResult``.

    Every ``eval_every`` steps the refit's parameters are scored on the validation split
    (``settings.selection``); the best refit checkpoint is kept (the starting network does not
    compete). The refit stops after ``patience`` evaluations without improvement, or at
    ``num_steps``. Resumable (``reachjax.training.runner``): orbax checkpoints of the optimiser
    state and of the best parameters so far are written at every evaluation under ``out_dir``;
    rerunning the same call continues from the last one and ends with the same parameters.
    ``history`` holds one row per evaluation (``HISTORY_KEYS``), also in ``history.json``.
    """
    labels, value = as_labels(labels), as_value(value)
    out = Path(out_dir)
    optimizer = optax.adam(settings.lr)
    system = value.system
    mode, t_max = system.mode, system.t_max
    params, rebuild = trainable(value)
    val_x, val_j = jnp.asarray(labels.val_states), np.asarray(labels.val_costs)
    values_fn = jax.jit(lambda p, x: batched_values(rebuild(p), t_max, x))

    def evaluate(state, metrics):
        v = np.asarray(values_fn(state.params, val_x))
        s = selection_score(v, val_j, mode, settings.selection, settings.selection_k)
        if np.float32(s) < np.float32(state.best_score):  # float32, as stored in checkpoints
            state = state._replace(best_params=state.params, best_score=jnp.asarray(s, jnp.float32))
        return state, {"validation_score": s, "max_unsafe_value": validation_score(v, val_j, mode),
                       "recoverable_fraction": recoverable_fraction(v, val_j, mode)}

    # the start is no candidate: the first evaluation (a refit checkpoint) always replaces it
    state = RetrainState(jnp.asarray(0), params, optimizer.init(params), params, jnp.asarray(np.inf, jnp.float32),
                         minibatch_key(settings))
    config = run_config(system_to_dict(system), {**dataclasses.asdict(settings),
                        "num_train": len(labels.train_states), "num_val": int(val_x.shape[0])},
                        policy=value.fingerprint(), labels=fingerprint(labels.as_dict()),
                        x64=bool(jax.config.read("jax_enable_x64")))
    step_fn = make_retrain_step(rebuild, optimizer, settings, labels.train_states, labels.train_costs)
    first = _history(read_jsonl(out / "metrics.jsonl"))
    while True:  # one evaluation at a time, so the patience rule can end the run
        history = _history(read_jsonl(out / "metrics.jsonl"))
        done = history[-1]["step"] if history else 0
        stopped = stop_reason(history, settings)
        target = done if stopped else min(settings.num_steps, done + settings.eval_every)
        loop = LoopSettings(target, settings.eval_every, settings.eval_every, keep_checkpoints=2)
        state, _ = run_steps(step_fn, state, out, config=config, loop=loop, resume=True, resumable=("num_steps",),
                             kind="refit", evaluate=evaluate, progress=progress, desc="retrain")
        if stopped:
            break
    if history != first or not (out / "history.json").exists():
        atomic_write_json(out / "history.json", history)
    best = selected_index(history)
    return RefitResult(rebuild(state.best_params), history, selected_step=int(history[best]["step"]),
                 steps_run=int(done), stopped=stopped)


def selected_index(history: list[dict]) -> int:
    """Index of the history row whose checkpoint ``retrain`` keeps: the first with the lowest
    ``validation_score`` in float32 (as the refit's state compares them)."""
    if not history:
        raise ValueError("history must hold at least one evaluation")
    return int(np.argmin(np.asarray([h["validation_score"] for h in history], np.float32)))


def stop_reason(history: list[dict], settings: RetrainSettings) -> str | None:
    """``"budget"`` once ``num_steps`` ran, ``"patience"`` once the last ``patience`` evaluations
    did not improve on the best, else None (the refit goes on)."""
    if history and history[-1]["step"] >= settings.num_steps:
        return "budget"
    if history and settings.patience is not None and len(history) - 1 - selected_index(history) >= settings.patience:
        return "patience"
    return None


def minibatch_key(settings: RetrainSettings) -> Array:
    """The refit's minibatch key: ``Stream.REFIT_MINIBATCH`` of ``seed``, branched by ``refit_seed``
    when it is not 0 (``reachjax.util.streams``: never another seed's stream)."""
    sub = () if settings.refit_seed == 0 else (settings.refit_seed,)
    return stream_key(settings.seed, Stream.REFIT_MINIBATCH, *sub)
