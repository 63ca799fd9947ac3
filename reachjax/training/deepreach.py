"""DeepReach training: collocation sampler with curriculum, Adam train step, resumable runs.

docs/method.md §3. Everything that decides the result is a pure function of the settings,
a base key and the step counter: the batch of step ``k`` is drawn with
``fold_in(data_key, k)``, so a run restarted from a checkpoint continues exactly as an
uninterrupted one. The host loop (resume, config check, divergence, ``metrics.jsonl``)
is ``reachjax.training.runner.run_steps``, shared with the outlier-adjusted refit.

Main entry points: ``train``, ``load_trained``, ``TrainSettings.quick`` / ``.paper`` / ``.smoke``
(``preset_settings`` looks them up by name); ``make_train_step`` /
``init_train_state`` are the directory-free pieces.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from reachjax.modes import Mode
from reachjax.systems import SYSTEMS, System, system_from_dict, system_to_dict
from reachjax.systems.base import register_static_pytree
from reachjax.systems.registry import UntrustedImportError
from reachjax.training import losses
from reachjax.training.checkpoints import (
    CheckpointStore,
    RunDirectoryError,
    check_system_source,
    run_config,
    system_source,
)
from reachjax.training.runner import LoopSettings, TrainingDiverged, run_steps
from reachjax.types import Array, ArrayLike, PathLike
from reachjax.util.streams import Stream, stream_key
from reachjax.value.base import BOUNDARIES, NeuralValue, ValueModel
from reachjax.value.normalisation import Normalisation, default_normalisation, split_legacy_system_dict

__all__ = [
    "SMOKE_TRAIN_OVERRIDES",
    "TRAIN_PRESETS",
    "RunDirectoryError",
    "TrainResult",
    "TrainSettings",
    "TrainState",
    "TrainingDiverged",
    "curriculum_horizon",
    "final_horizon",
    "init_train_state",
    "load_trained",
    "make_optimizer",
    "make_train_step",
    "preset_settings",
    "restored_step",
    "sample_batch",
    "train",
    "trained_horizon",
]

#: Named training settings of ``TrainSettings.preset`` and ``preset_settings``.
TRAIN_PRESETS = ("quick", "paper")
#: Settings that may change between a run and its resumption (they do not alter the result).
MAX_INT32 = 2 ** 31 - 1
RESUMABLE_FIELDS = ("num_steps", "checkpoint_every", "log_every", "keep_checkpoints")


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class TrainSettings:
    """DeepReach training settings (docs/method.md §3); frozen, hashes by value.

    Attributes:
        numpoints: collocation states per batch.
        pretrain_iters: steps with all ``t = 0`` and the boundary loss only.
        counter_end: curriculum steps over which the time horizon grows to ``T``.
        num_steps: total steps, pretraining included.
        num_src_samples: last rows of each batch with ``t = 0``.
        lr: Adam learning rate (no schedule, no clipping).
        adj_rel_grads: adapt the boundary-loss weight (DeepReach's rule).
        hidden_features, num_hidden_layers: SIREN size.
        boundary: ``"soft"`` (boundary loss) or ``"exact"`` (``V(0, x) = b(x)`` built in).
        checkpoint_every: steps between orbax checkpoints (the last step is always saved).
        log_every: steps between ``metrics.jsonl`` lines (every step is checked for NaN).
        keep_checkpoints: newest checkpoints kept.
        seed: seeds the initial parameters and the data key.
    """

    numpoints: int = 65000
    pretrain_iters: int = 4000
    counter_end: int = 4000
    num_steps: int = 8000
    num_src_samples: int = 1000
    lr: float = 2e-5
    adj_rel_grads: bool = True
    hidden_features: int = 512
    num_hidden_layers: int = 3
    boundary: str = "soft"
    checkpoint_every: int = 1000
    log_every: int = 100
    keep_checkpoints: int = 3
    seed: int = 0

    def __post_init__(self):
        for name in ("numpoints", "counter_end", "num_steps", "hidden_features", "checkpoint_every", "log_every",
                     "keep_checkpoints"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a positive integer; got {getattr(self, name)!r}")
        for name in ("pretrain_iters", "num_src_samples", "num_hidden_layers", "seed"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be a non-negative integer; got {getattr(self, name)!r}")
        if self.seed >= 2 ** 63:
            raise ValueError(f"seed must be below 2**63; got {self.seed!r}")
        for name in ("numpoints", "pretrain_iters", "counter_end", "num_steps", "num_src_samples", "hidden_features",
                     "num_hidden_layers", "checkpoint_every", "log_every", "keep_checkpoints"):
            if getattr(self, name) > MAX_INT32:  # the step counter and the batch shapes are int32
                raise ValueError(f"{name} must be at most 2**31 - 1 ({MAX_INT32:,}; the step counter is int32); "
                                 f"got {getattr(self, name)!r}")
        if self.num_src_samples > self.numpoints:
            raise ValueError(f"num_src_samples ({self.num_src_samples}) exceeds numpoints ({self.numpoints})")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a positive number; got {self.lr!r}")
        if self.boundary not in BOUNDARIES:
            raise ValueError(f"boundary must be one of {BOUNDARIES}; got {self.boundary!r}")

    @classmethod
    def quick(cls, system_name: str, mode: str | None = None, **overrides: Any) -> TrainSettings:
        """The ``"quick"`` sizes of ``system_name`` (two CPU cores, the exact boundary), with ``overrides``.

        A system without presets of its own (one registered by a user) gets the multivehicle
        sizes, with a warning naming the systems that have presets."""
        _check_system_preset(system_name, mode, "quick")
        return cls(**{**_QUICK.get(system_name, _QUICK["multivehicle"]), **overrides})

    @classmethod
    def paper(cls, system_name: str, mode: str | None = None, **overrides: Any) -> TrainSettings:
        """The ``"paper"`` sizes (GPU scale, docs/method.md §3): the shipped Dubins models' for
        ``dubins3d``, the multivehicle model's for every other system; with ``overrides``."""
        _check_system_preset(system_name, mode, "paper")
        return cls(**{**(_PAPER_DUBINS if system_name == "dubins3d" else _PAPER), **overrides})

    @classmethod
    def smoke(cls, system_name: str, mode: str | None = None, **overrides: Any) -> TrainSettings:
        """The ``"quick"`` settings shrunk by ``SMOKE_TRAIN_OVERRIDES`` (a tiny network: a whole
        study in seconds), with ``overrides``."""
        return cls.quick(system_name, mode, **{**dict(SMOKE_TRAIN_OVERRIDES), **overrides})

    @classmethod
    def preset(cls, name: str, system_name: str, mode: str | None = None, **overrides: Any) -> TrainSettings:
        """The named preset ``name`` (one of ``TRAIN_PRESETS``) of ``system_name``, with ``overrides``."""
        if name not in TRAIN_PRESETS:
            raise ValueError(f"unknown preset {name!r}; expected one of {list(TRAIN_PRESETS)}")
        return cls.quick(system_name, mode, **overrides) if name == "quick" else cls.paper(system_name, mode,
                                                                                           **overrides)

    def value_model(self, system: System, normalisation: Normalisation | None = None) -> ValueModel:
        """The SIREN of these settings for ``system`` (``normalisation`` None: the system's default)."""
        return ValueModel(system, self.hidden_features, self.num_hidden_layers, self.boundary,
                          normalisation=normalisation)


# Paper (docs/method.md §3): the shipped Dubins models' settings (settings.json) and the multivehicle
# model's for every other system. Quick: sized for two CPU cores, with the exact boundary
# (its effect on dubins3d against the grid is measured by benchmarks/training_quality.py).
_PAPER_DUBINS: dict[str, Any] = dict(numpoints=65000, pretrain_iters=4000, counter_end=4000, num_steps=8000,
                                     num_src_samples=1000, checkpoint_every=1000)
_PAPER: dict[str, Any] = dict(numpoints=65000, pretrain_iters=60000, counter_end=100000, num_steps=160000,
                              num_src_samples=10000, checkpoint_every=5000)
_QUICK: dict[str, dict[str, Any]] = {
    "dubins3d": dict(numpoints=10000, pretrain_iters=500, counter_end=3000, num_steps=4000, num_src_samples=1000,
                     lr=1e-4, hidden_features=128, num_hidden_layers=3, checkpoint_every=500, log_every=20,
                     boundary="exact"),
    "dubins3d_wind": dict(numpoints=10000, pretrain_iters=500, counter_end=3000, num_steps=4000,
                          num_src_samples=1000, lr=1e-4, hidden_features=128, num_hidden_layers=3,
                          checkpoint_every=500, log_every=20, boundary="exact"),
    "air3d": dict(numpoints=10000, pretrain_iters=500, counter_end=3000, num_steps=4000, num_src_samples=1000,
                  lr=1e-4, hidden_features=128, num_hidden_layers=3, checkpoint_every=500, log_every=20,
                  boundary="exact"),
    "multivehicle": dict(numpoints=16000, pretrain_iters=1000, counter_end=5000, num_steps=6000,
                         num_src_samples=2000, lr=1e-4, hidden_features=128, num_hidden_layers=3,
                         checkpoint_every=500, log_every=20, boundary="exact"),
    # sized so that a whole quick rocket study (train, verify, refit) fits 30 minutes on 2 cores
    "rocket_landing": dict(numpoints=10000, pretrain_iters=1000, counter_end=6000, num_steps=8000,
                           num_src_samples=1000, lr=1e-4, hidden_features=128, num_hidden_layers=3,
                           checkpoint_every=500, log_every=20, boundary="exact"),
}
# the reach-avoid study trains fewer steps: its steps cost more than the reach ones
_QUICK["rocket_landing_nogo"] = dict(_QUICK["rocket_landing"], pretrain_iters=750, counter_end=4500,
                                     num_steps=6000)


#: What ``TrainSettings.smoke`` changes in the quick settings (a study's ``train_overrides``).
SMOKE_TRAIN_OVERRIDES: tuple[tuple[str, Any], ...] = (
    ("numpoints", 256), ("pretrain_iters", 5), ("counter_end", 10), ("num_steps", 20), ("num_src_samples", 32),
    ("hidden_features", 16), ("num_hidden_layers", 1), ("checkpoint_every", 10), ("log_every", 5), ("lr", 1e-3))


def _check_system_preset(system_name: str, mode: str | None, preset: str) -> None:
    if system_name not in SYSTEMS:
        raise ValueError(f"unknown system {system_name!r}; expected one of {sorted(SYSTEMS)}")
    if mode is not None and Mode.parse(mode) not in SYSTEMS[system_name].modes:
        raise ValueError(f"{system_name} supports mode in {SYSTEMS[system_name].modes}; got {mode!r}")
    if system_name not in _QUICK:
        warnings.warn(f"preset_settings: {system_name!r} has no {preset!r} preset of its own; using generic sizes "
                      f"(the multivehicle {preset} preset). Systems with presets: {', '.join(sorted(_QUICK))}; "
                      "pass a TrainSettings to size the network and the sampler for it", UserWarning, stacklevel=3)


def preset_settings(system_name: str, mode: str | None = None, preset: str = "quick") -> TrainSettings:
    """``TrainSettings.preset(preset, system_name, mode)``: ``"paper"`` (GPU scale) or ``"quick"``
    (two CPU cores) settings of a system."""
    if system_name not in SYSTEMS:
        raise ValueError(f"unknown system {system_name!r}; expected one of {sorted(SYSTEMS)}")
    return TrainSettings.preset(preset, system_name, mode)


# ---------------------------------------------------------------------------- sampler


def curriculum_horizon(step: ArrayLike, settings: TrainSettings, t_max: float) -> Array:
    """Largest time-to-go sampled at ``step``: 0 while pretraining, then ``T c / counter_end``
    with ``c = min(step - pretrain_iters, counter_end)``."""
    c = jnp.clip(jnp.asarray(step) - settings.pretrain_iters, 0, settings.counter_end)
    return jnp.float32(t_max) * c.astype(jnp.float32) / settings.counter_end


def final_horizon(settings: TrainSettings, t_max: float) -> float:
    """The largest time-to-go a run of ``settings`` trains on: the horizon of its last step."""
    return float(curriculum_horizon(settings.num_steps - 1, settings, t_max))


def trained_horizon(run_dir: PathLike) -> float | None:
    """The horizon the last logged step of a run directory (or one of its ``checkpoints/<step>``
    folders) trained on, from its ``metrics.jsonl``; None where nothing is logged."""
    from reachjax.util.safe_load import read_jsonl

    run, _ = _run_dir_and_step(Path(run_dir))
    rows = [r for r in read_jsonl(run / "metrics.jsonl") if isinstance(r.get("horizon"), (int, float))]
    return float(rows[-1]["horizon"]) if rows else None


def sample_batch(system: System, settings: TrainSettings, key: Array, step: ArrayLike,
                 normalisation: Normalisation | None = None) -> tuple[Array, Array]:
    """Collocation batch of ``step``: ``t`` (n,), ``x`` (n, state_dim), a pure function of ``(key, step)``.

    States are uniform in the training box ``state_mean +- state_var`` of ``normalisation``
    (``None``: ``default_normalisation(system)``; normalised inputs uniform in ``[-1, 1]``,
    angles not wrapped, as DeepReach); ``t ~ U[0, horizon]`` and the last ``num_src_samples``
    rows get ``t = 0``.
    """
    norm = normalisation if normalisation is not None else default_normalisation(system)
    n = settings.numpoints
    kx, kt = jax.random.split(jax.random.fold_in(key, step))
    u = jax.random.uniform(kx, (n, system.state_dim), jnp.float32, -1.0, 1.0)
    x = jnp.asarray(norm.state_mean, jnp.float32) + jnp.asarray(norm.state_var, jnp.float32) * u
    t = jax.random.uniform(kt, (n,), jnp.float32) * curriculum_horizon(step, settings, system.t_max)
    t = jnp.where(jnp.arange(n) >= n - settings.num_src_samples, 0.0, t)
    return t, x


# ---------------------------------------------------------------------------- train step


class TrainState(NamedTuple):
    """Everything a step needs; ``step`` counts the steps done (the index of the next one)."""

    step: Any
    params: Any
    opt_state: Any
    w_bc: Any
    key: Any


def make_optimizer(settings: TrainSettings) -> optax.GradientTransformation:
    """Adam at ``settings.lr``: no schedule, no clipping."""
    return optax.adam(settings.lr)


def init_train_state(model: ValueModel, settings: TrainSettings) -> TrainState:
    init_key, data_key = stream_key(settings.seed, Stream.TRAIN_INIT), stream_key(settings.seed, Stream.TRAIN_DATA)
    params = model.init(init_key)
    return TrainState(jnp.int32(0), params, make_optimizer(settings).init(params), jnp.float32(1.0), data_key)


def make_train_step(model: ValueModel, settings: TrainSettings, optimizer: optax.GradientTransformation | None = None
                    ) -> Callable[[TrainState], tuple[TrainState, dict]]:
    """Jitted ``step(state) -> (state, metrics)``: sample, losses, boundary weight, one Adam update.

    Pretraining steps (``state.step < pretrain_iters``) use the boundary loss alone; later
    steps ``L_pde + w_bc L_bc`` with ``w_bc`` updated first (``losses.update_boundary_weight``).
    The boundary loss runs on the rows that have ``t = 0`` by construction (all rows while
    pretraining, the last ``num_src_samples`` after). With ``boundary="exact"`` there is none.
    """
    if optimizer is None:  # equal models and settings share one compiled step
        ones: dict[str, Any] = {k: 1 for k in RESUMABLE_FIELDS}
        return _cached_train_step(model, dataclasses.replace(settings, **ones))
    return _build_train_step(model, settings, optimizer)


@functools.lru_cache(maxsize=16)
def _cached_train_step(model: ValueModel, settings: TrainSettings):
    return _build_train_step(model, settings, make_optimizer(settings))


def _build_train_step(model: ValueModel, settings: TrainSettings, optimizer):
    system = model.system
    soft = model.boundary == "soft"
    n_src = settings.num_src_samples
    zero = jnp.float32(0.0)

    def bc_value_and_grad(params, t, x):
        if not soft or t.shape[0] == 0:
            return zero, jax.tree.map(jnp.zeros_like, params)
        return jax.value_and_grad(lambda p: losses.boundary_loss(system, model.bind(p), t, x))(params)

    def pretrain(state, t, x):
        loss_bc, g_bc = bc_value_and_grad(state.params, t, x)
        grads = jax.tree.map(lambda g: state.w_bc * g, g_bc)
        return zero, loss_bc, state.w_bc, grads

    def curriculum(state, t, x):
        loss_pde, g_pde = jax.value_and_grad(lambda p: losses.pde_loss(system, model.bind(p), t, x))(state.params)
        loss_bc, g_bc = bc_value_and_grad(state.params, t[t.shape[0] - n_src:], x[x.shape[0] - n_src:])
        w = state.w_bc
        if soft and settings.adj_rel_grads:
            w = losses.update_boundary_weight(w, g_pde, g_bc, loss_pde)
        grads = jax.tree.map(lambda a, b: a + w * b, g_pde, g_bc)
        return loss_pde, loss_bc, w, grads

    def step(state: TrainState):
        t, x = sample_batch(system, settings, state.key, state.step, model.normalisation)
        loss_pde, loss_bc, w, grads = jax.lax.cond(state.step < settings.pretrain_iters, pretrain, curriculum,
                                                   state, t, x)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        pretraining = state.step < settings.pretrain_iters
        bc_rows = jnp.where(pretraining, t.shape[0], n_src)  # pretraining: every row has t = 0
        metrics = {"step": state.step, "loss": loss_pde + w * loss_bc, "loss_pde": loss_pde, "loss_bc": loss_bc,
                   "w_bc": w, "horizon": curriculum_horizon(state.step, settings, system.t_max),
                   "grad_norm": _global_norm(grads),
                   # the two terms per point, in the value's units: |r| (per second) and |V(0, x) - b(x)|
                   "residual_mean": loss_pde / t.shape[0],  # 0 while pretraining
                   "boundary_error_mean": loss_bc / bc_rows}
        return TrainState(state.step + 1, params, opt_state, w, state.key), metrics

    return jax.jit(step)


# ---------------------------------------------------------------------------- runs


def _global_norm(tree):
    return jnp.sqrt(sum(jnp.sum(jnp.square(leaf)) for leaf in jax.tree.leaves(tree)))


@dataclasses.dataclass(frozen=True)
class TrainResult:
    """What ``train`` returns.

    Attributes:
        value: the trained value function (a ``NeuralValue``: architecture and parameters).
        step: training steps done.
        metrics_path: the run's ``metrics.jsonl``.
        last_metrics: the metrics of the last step, or None.
    """

    value: NeuralValue
    step: int
    metrics_path: Path
    last_metrics: dict | None = None


def train(system: System, settings: TrainSettings, out_dir: PathLike, *, normalisation: Normalisation | None = None,
          resume: bool = False, progress: bool = True, max_steps: int | None = None) -> TrainResult:
    """Train (or with ``resume`` continue) a DeepReach value network into ``out_dir``.

    Args:
        system: the reachability problem.
        settings: training settings (``preset_settings`` for named ones).
        out_dir: run directory; refused if it holds another run's config, or checkpoints
            while ``resume`` is false.

    Other arguments:
        normalisation: the network's input normalisation and value scaling (``None``:
            ``default_normalisation(system)``); recorded in the run's ``config.json``.
        resume: continue from the latest checkpoint (start fresh if there is none).
        progress: show a tqdm progress bar.
        max_steps: stop after this many steps of this call, without a final checkpoint
            (as if killed; for tests).

    Raises ``TrainingDiverged`` naming the first step with a non-finite loss or gradient;
    checkpoints never hold such a state. Warns when ``num_steps`` is at most ``pretrain_iters``
    (nothing would be trained past pretraining).
    """
    out = Path(out_dir)
    if settings.num_steps <= settings.pretrain_iters:
        warnings.warn(f"num_steps ({settings.num_steps}, --steps on the command line) is at most pretrain_iters "
                      f"({settings.pretrain_iters}): the run is all pretraining (boundary loss at t = 0) and "
                      "never trains the HJB residual; give more total steps than pretraining steps",
                      UserWarning, stacklevel=2)
    elif settings.num_steps < settings.pretrain_iters + settings.counter_end:
        reached = final_horizon(settings, system.t_max)
        warnings.warn(f"num_steps ({settings.num_steps}, --steps on the command line) is below pretrain_iters + "
                      f"counter_end ({settings.pretrain_iters} + {settings.counter_end}): the curriculum stops at a "
                      f"horizon of {reached:.3g} s of t_max = {system.t_max:g} s, and the value at t = t_max is "
                      f"never trained; give at least {settings.pretrain_iters + settings.counter_end} steps "
                      "(each metrics.jsonl line records the horizon reached)", UserWarning, stacklevel=2)
    model = settings.value_model(system, normalisation)
    source = system_source(type(system))
    config = run_config(system_to_dict(system), dataclasses.asdict(settings),
                        normalisation=model._normalisation.to_dict(), x64=bool(jax.config.read("jax_enable_x64")),
                        **({} if source is None else {"system_source": source}))
    loop = LoopSettings(settings.num_steps, settings.checkpoint_every, settings.log_every,
                        settings.keep_checkpoints)
    state, last = run_steps(make_train_step(model, settings), init_train_state(model, settings), out,
                            config=config, loop=loop, resume=resume, resumable=RESUMABLE_FIELDS,
                            progress=progress, desc=f"train {system.name}", max_steps=max_steps,
                            annotate=lambda m: {"pretrain": m["step"] < settings.pretrain_iters})
    return TrainResult(model.bind(state.params), int(state.step), out / "metrics.jsonl", last)


def _run_dir_and_step(path: Path) -> tuple[Path, int | None]:
    if (path / "config.json").is_file():
        return path, None
    if path.name.isdigit() and path.parent.name == "checkpoints" and (path.parent.parent / "config.json").is_file():
        return path.parent.parent, int(path.name)
    raise FileNotFoundError(f"{path} is neither a run directory (with config.json) nor one of its "
                            "checkpoints/<step> folders")


def load_trained(out_dir_or_checkpoint: PathLike) -> NeuralValue:
    """The value function of a run directory (its latest checkpoint) or of ``OUT/checkpoints/<step>``."""
    return _load_trained(out_dir_or_checkpoint)[0]


def restored_step(out_dir_or_checkpoint: PathLike) -> int:
    """The training step ``load_trained`` restores: the named ``checkpoints/<step>``, or the
    newest checkpoint that can be read (a damaged newer one is skipped, as when loading)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # loading the model warned about a damaged one
        return _load_trained(out_dir_or_checkpoint)[1]


def rebuild_run_system(system_dict: dict, source: dict | None, run_dir: Path) -> System:
    """A run's system from its ``config.json`` description (``system_dict``, recorded
    ``system_source``): a user class that cannot be imported here is a ``ValueError`` saying
    where it was trained from and what to put on PYTHONPATH (an ``UntrustedImportError`` stays
    one), and one whose module changed since training is warned about."""
    try:
        system = system_from_dict(system_dict)
    except ValueError as err:
        hint = None if _module_findable(source) else check_system_source(source, None, run_dir)
        kind = UntrustedImportError if isinstance(err, UntrustedImportError) else ValueError
        raise kind(f"{run_dir}/config.json: its system cannot be rebuilt: {err}"
                   + (f"; {hint}" if hint else "")) from None
    changed = check_system_source(source, type(system), run_dir)
    if changed:
        warnings.warn(changed, UserWarning, stacklevel=4)
    return system


def _module_findable(source: dict | None) -> bool:
    """Whether the module of a recorded ``system_source`` can be imported here."""
    import importlib.util

    module = str(source.get("import_path") or "").partition(":")[0] if isinstance(source, dict) else ""
    try:
        return bool(module) and importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def _load_trained(out_dir_or_checkpoint: PathLike) -> tuple[NeuralValue, int]:
    """``(value, step)``: ``load_trained``'s value function and the step whose weights it holds."""
    run_dir, step = _run_dir_and_step(Path(out_dir_or_checkpoint))
    try:
        config = json.loads((run_dir / "config.json").read_text())
        # a run written when the normalisation was part of the system records its angle_alpha_factor there
        system_dict, legacy = split_legacy_system_dict(config["system"], SYSTEMS.get(config["system"].get("name")))
        system = rebuild_run_system(system_dict, config.get("system_source"), run_dir)
        settings = TrainSettings(**config["settings"])
        recorded = config.get("normalisation")
        normalisation = (Normalisation.from_dict(recorded) if recorded is not None
                         else default_normalisation(system, **legacy))
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as err:
        raise ValueError(f"{run_dir}/config.json is not a reachjax training config ({type(err).__name__}: "
                         f"{err})") from None
    model = settings.value_model(system, normalisation)
    store = CheckpointStore(run_dir / "checkpoints")
    try:
        if store.latest_step() is None:
            raise FileNotFoundError(f"{run_dir} has no checkpoints yet")
        like = jax.eval_shape(lambda: init_train_state(model, settings)._asdict())
        if step is None:  # the newest that can be read (a damaged one is warned about)
            step, restored = store.restore_latest(like)
        else:
            restored = store.restore_step(step, like)
    finally:
        store.close()
    return model.bind(restored["params"]), int(step)
