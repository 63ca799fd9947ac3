"""Falsification: search a learned safe set for initial states whose rollout violates.

A sampling certificate bounds the probability mass of the violations in ``S_delta``; the
falsifier finds them. Over states ``x`` in ``S_delta`` (under the *set* value function, as
in ``verify``) it minimises the oriented rollout cost ``sign * J(x)`` (``Mode.sign``: avoid
minimises ``J``, reach and reach-avoid maximise it), so a state with a violating cost
(``Mode.violation``) is a counterexample. Methods (``FalsifySettings.method``):

- ``"gradient"``: normalised gradient descent through the differentiable rollout. The
  policy's bang-bang controls (``sign`` of ``grad_x V``) have zero derivative almost
  everywhere, so the gradient is taken *with the control held*: ``u(t)`` is computed on
  ``stop_gradient(x)`` and the derivative flows through the dynamics, the Euler steps and
  the running minimum of the cost (the first-order effect of moving ``x0`` along the
  current control sequence). Each step is projected onto ``S_delta`` by backtracking along
  the step (a rejected step halves the step size).
- ``"finite_difference"``: the same descent with a simultaneous-perturbation (SPSA)
  estimate of the gradient from two plain rollouts ``J(x +- c r)``, ``r`` Rademacher.
- ``"cross_entropy"``: a gradient-free population search; each generation refits a
  diagonal Gaussian (in box-normalised coordinates) to its lowest-cost fraction and draws
  the next generation from it, keeping draws inside ``S_delta``.
- ``"uniform"``: i.i.d. uniform samples of ``S_delta`` (what a certificate sees), for
  comparison at the same budget.

The gradient and finite-difference searches restart a search from a fresh uniform sample
of ``S_delta`` as soon as it finds a counterexample (so counterexamples come from
independent searches) or after ``max_steps`` steps without one. The budget counts
trajectories simulated (a held-control gradient is one trajectory plus its backward pass;
``wall_s`` records the time). Every counterexample is deduplicated and re-checked twice:
with the plain full ``rollout`` and with the path the certificate's flags come from
(``early_exit_rollout``, pruning where the system has a speed bound, as ``verify`` does);
only states that both confirm are reported.
Falsified states are chosen by an adaptive search, so they are not i.i.d. samples of the
set and never enter a certificate.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.search.adversary import Adversarial, adversarial_rollout, resolve_disturbance
from reachjax.simulate.disturbance import DisturbedValue, SignalDisturbance, effective
from reachjax.simulate.engine import Engine
from reachjax.simulate.rollouts import (
    RolloutSettings,
    closed_loop_step,
    rollout_model,
    rollout_one,
    running_cost_init,
    time_to_go_schedule,
)
from reachjax.simulate.sampling import SetSampler
from reachjax.systems.base import System, wrap_angle
from reachjax.types import ArrayLike, PathLike
from reachjax.util.files import atomic_save_npz, atomic_write_json
from reachjax.util.limits import check_falsify_budget
from reachjax.util.presets import check_preset
from reachjax.util.streams import Stream, stream_key
from reachjax.value.base import HeldControl, Value, as_value, same_problem

__all__ = [
    "FALSIFY_METHODS",
    "Falsification",
    "FalsifySettings",
    "HeldControl",
    "falsify",
    "violation_times",
]

#: Search methods of ``FalsifySettings.method``.
FALSIFY_METHODS = ("gradient", "finite_difference", "cross_entropy", "uniform")
#: Random stream of the falsifier's draws (``reachjax.util.streams``: distinct from every other).
STREAM_FALSIFY = Stream.FALSIFY
_BACKTRACK = 6  # step fractions 1, 1/2, ..., 1/32 tried when projecting onto S_delta


@dataclasses.dataclass(frozen=True)
class FalsifySettings:
    """How to search; hashes by value.

    Attributes:
        budget: trajectories to simulate in all (rounded down to whole iterations).
        method: one of ``FALSIFY_METHODS``.
        delta: level of the searched set ``S_delta`` (``V >= delta`` for avoid).
        batch: parallel searches (gradient, finite difference) or population size.
        step_size: initial step in box-normalised units (the box is ``[-1, 1]^d``).
        max_steps: steps of one search before it restarts from a fresh sample.
        keep_value: descent steps never lower the set value ``sign * V`` (they move along its
            level sets toward lower cost: suits learned sets that are wrong where ``V`` is
            optimistic, as DeepReach tubes near their boundary); False takes the plain
            descent step and slides along the boundary only where that step leaves the set
            (suits violations deep inside the set).
        perturbation: finite-difference offset ``c``, box-normalised units.
        elite_fraction: cross-entropy: fraction of a generation that refits the Gaussian.
        min_spread: cross-entropy: floor of the Gaussian's standard deviation.
        seed: all randomness; the same seed and settings give the same result.
    """

    budget: int = 4096
    method: str = "gradient"
    delta: float = 0.0
    batch: int = 64
    step_size: float = 0.05
    max_steps: int = 16
    keep_value: bool = True
    perturbation: float = 0.01
    elite_fraction: float = 0.125
    min_spread: float = 0.02
    seed: int = 0

    def __post_init__(self):
        if self.method not in FALSIFY_METHODS:
            raise ValueError(f"method must be one of {FALSIFY_METHODS}; got method={self.method!r}")
        for name in ("budget", "batch", "max_steps", "seed"):
            value = getattr(self, name)
            least = 0 if name == "seed" else 1
            if isinstance(value, bool) or not (isinstance(value, (int, np.integer)) and value >= least):
                raise ValueError(f"{name} must be a {'non-negative' if name == 'seed' else 'positive'} "
                                 f"integer; got {name}={value!r}")
        if self.seed >= 2 ** 63:
            raise ValueError(f"seed must be an integer in [0, 2**63); got seed={self.seed!r}")
        for name in ("step_size", "perturbation", "min_spread"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number; got {name}={value!r}")
        if not (0 < self.elite_fraction <= 1):
            raise ValueError(f"elite_fraction must lie in (0, 1]; got {self.elite_fraction!r}")
        if not math.isfinite(self.delta):
            raise ValueError(f"delta must be finite; got {self.delta!r}")
        if self.iterations < 1:
            raise ValueError(f"budget={self.budget} is smaller than one iteration of {self.method} "
                             f"({self.rollouts_per_iteration} trajectories at batch={self.batch})")

    @classmethod
    def smoke(cls, **overrides: Any) -> FalsifySettings:
        """The ``"smoke"`` study preset: 64 trajectories in batches of 16."""
        return cls(**{**dict(budget=64, batch=16), **overrides})

    @classmethod
    def quick(cls, **overrides: Any) -> FalsifySettings:
        """The ``"quick"`` (and ``"paper-eps"``) study preset: 4,096 trajectories in batches of 64."""
        return cls(**{**dict(budget=4096, batch=64), **overrides})

    @classmethod
    def paper(cls, **overrides: Any) -> FalsifySettings:
        """The ``"paper"`` study preset: 65,536 trajectories in batches of 1,024."""
        return cls(**{**dict(budget=65_536, batch=1024), **overrides})

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> FalsifySettings:
        """The study preset ``name`` (``STUDY_PRESETS``), with ``overrides`` (e.g. ``seed``)."""
        check_preset(name)
        return {"smoke": cls.smoke, "quick": cls.quick, "paper": cls.paper, "paper-eps": cls.quick}[name](**overrides)

    @property
    def rollouts_per_iteration(self) -> int:
        """Trajectories one iteration simulates (``2 batch`` for finite differences)."""
        return 2 * self.batch if self.method == "finite_difference" else self.batch

    @property
    def iterations(self) -> int:
        return self.budget // self.rollouts_per_iteration


@dataclasses.dataclass(frozen=True, eq=False)
class Falsification:
    """Confirmed, deduplicated counterexamples of one search.

    Attributes:
        states: ``(m, state_dim)`` initial states in ``S_delta`` whose plain rollout and
            early-exit rollout (the certificate's path) both violate.
        values: ``(m,)`` set values ``V(x, T)``; ``costs``: ``(m,)`` rollout costs.
        times: ``(m,)`` seconds from the start to the violation (``violation_times``).
        found_at: ``(m,)`` trajectories simulated when each was first found.
        rollouts: trajectories simulated by the search; ``candidates``: distinct violating
            states the search saw; ``unconfirmed``: those not confirmed by both rollout paths
            or no longer inside ``S_delta``.
        settings: the search settings; ``system``: the problem; ``wall_s``: seconds.
        disturbance: the disturbance model's record (``DisturbanceModel.describe``).
        signals: ``(m, segments, disturbance_dim)`` the disturbance signal that breaks each state
            (``disturbance="adversarial"`` only; else None).
    """

    states: np.ndarray
    values: np.ndarray
    costs: np.ndarray
    times: np.ndarray
    found_at: np.ndarray
    rollouts: int
    candidates: int
    unconfirmed: int
    settings: FalsifySettings
    system: System
    wall_s: float
    disturbance: dict = dataclasses.field(default_factory=lambda: {"model": "learned", "reproducible": True})
    signals: np.ndarray | None = None

    def separated(self, distance: float = 0.05) -> int:
        """Counterexamples at least ``distance`` apart (box-normalised, greedy in found order):
        a count of distinct regions that a clustered population search does not inflate."""
        center, half = _box(self.system)
        z = (self.states - center) / half
        kept = np.zeros((0, z.shape[1]))
        for row in z:
            if not len(kept) or np.min(np.linalg.norm(kept - row, axis=1)) >= distance:
                kept = np.vstack([kept, row])
        return len(kept)

    @property
    def per_thousand(self) -> float:
        """Confirmed counterexamples per 1,000 simulated trajectories."""
        return 1000.0 * len(self.states) / max(self.rollouts, 1)

    def summary(self, certified_level: float | None = None) -> dict:
        """JSON-ready counts: found in ``S_delta`` and, given its level, in the certified set."""
        mode = self.system.mode
        worst = (float(np.nanmin(mode.sign * self.costs)) * mode.sign) if len(self.costs) else None
        out = {"method": self.settings.method, "delta": self.settings.delta, "budget": self.settings.budget,
               "rollouts": self.rollouts, "counterexamples": len(self.states),
               "separated_counterexamples": self.separated(),
               "per_1000_rollouts": self.per_thousand, "candidates": self.candidates,
               "unconfirmed": self.unconfirmed, "worst_cost": worst, "wall_time_s": self.wall_s,
               "settings": dataclasses.asdict(self.settings), "disturbance": dict(self.disturbance)}
        if certified_level is not None:
            inside = mode.in_safe_set(self.values, certified_level)
            out["certified_level"] = float(certified_level)
            out["in_certified_set"] = int(np.sum(inside))
        return out

    def save(self, out_dir: PathLike, *, prefix: str = "") -> Path:
        """Write ``<prefix>counterexamples.npz`` and ``<prefix>falsification.json`` atomically."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        extra = {} if self.signals is None else {"signals": self.signals}
        atomic_save_npz(out / f"{prefix}counterexamples.npz", states=self.states, values=self.values,
                        costs=self.costs, times=self.times, found_at=self.found_at, **extra)
        return atomic_write_json(out / f"{prefix}falsification.json", self.summary())


# ---- box-normalised coordinates ---------------------------------------------------------------

def _box(system: System) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.asarray(system.state_test_range, np.float64).T
    return ((lo + hi) / 2).astype(np.float32), ((hi - lo) / 2).astype(np.float32)


def _project_box(system: System, z: jax.Array) -> jax.Array:
    """Box-normalised states clipped to ``[-1, 1]``, the angle coordinates wrapped instead."""
    center, half = (jnp.asarray(a) for a in _box(system))
    angles = np.zeros(system.state_dim, bool)
    angles[list(system.angle_dims)] = True
    wrapped = (wrap_angle(center + half * z) - center) / half
    return jnp.where(angles, wrapped, jnp.clip(z, -1.0, 1.0))


# ---- the searches (one jitted scan each) -----------------------------------------------------

def _problem(policy, set_value, times, dt, t_top, delta, disturbance=None):
    """``(objective, in_set, set_score)`` on box-normalised states ``z`` (one state each)."""
    system = set_value.system
    center, half = (jnp.asarray(a) for a in _box(system))

    def to_state(z):
        return center + half * z

    def objective(z):  # oriented cost, derivative along the held control
        cost, _ = rollout_one(HeldControl(policy), to_state(z), times, dt, disturbance)
        return system.mode.sign * cost

    def set_score(z):  # oriented set value: S_delta is {set_score >= sign * delta}
        return system.mode.sign * set_value.value(t_top, to_state(z))

    def in_set(z):
        return system.mode.in_safe_set(set_value.value(t_top, to_state(z)), delta)

    return objective, in_set, set_score


def _descent_move(system, in_set, set_score, z, step, gradient, max_step, keep_value):
    """One projected step of normalised descent; returns ``(z, step)``.

    Directions: ``-gradient / norm`` (plain) and the same without its component that lowers
    the oriented set value ``sign * V`` (tangent: along the level sets of ``V``). Each is
    backtracked (halving, up to ``_BACKTRACK`` times) until the point stays in ``S_delta``.
    ``keep_value`` takes the tangent step always; otherwise the longer admissible step is
    taken (the plain one on ties), so the search slides along the boundary only where the
    plain step leaves the set. A full step grows the next one by 1.5 (up to ``max_step``), a
    shortened step sets it to the length taken, a rejected step keeps ``z`` and halves it.
    """
    def unit(v):
        norm = jnp.linalg.norm(v, axis=-1, keepdims=True)
        return jnp.where(norm > 0, v / jnp.where(norm > 0, norm, 1.0), 0.0)

    plain = unit(-gradient)
    normal = unit(jax.vmap(jax.grad(set_score))(z))
    across = jnp.sum(plain * normal, axis=-1, keepdims=True)
    tangent = unit(plain - jnp.minimum(across, 0.0) * normal)
    fractions = 0.5 ** jnp.arange(_BACKTRACK, dtype=z.dtype)

    def backtrack(direction):
        trials = _project_box(system, z[:, None, :] + (step[:, None, None] * fractions[None, :, None])
                              * direction[:, None, :])
        ok = jax.vmap(jax.vmap(in_set))(trials)
        first = jnp.where(jnp.any(ok, axis=1), jnp.argmax(ok, axis=1), _BACKTRACK)
        return jnp.take_along_axis(trials, jnp.minimum(first, _BACKTRACK - 1)[:, None, None], axis=1)[:, 0], first

    plain_z, plain_first = backtrack(plain)
    tangent_z, tangent_first = backtrack(tangent)
    use_tangent = jnp.full(plain_first.shape, True) if keep_value else tangent_first < plain_first
    first = jnp.where(use_tangent, tangent_first, plain_first)
    chosen = jnp.where(use_tangent[:, None], tangent_z, plain_z)
    moved = first < _BACKTRACK
    taken = step * fractions[jnp.minimum(first, _BACKTRACK - 1)]
    step = jnp.where(first == 0, jnp.minimum(1.5 * step, max_step), jnp.where(moved, taken, step / 2))
    return jnp.where(moved[:, None], chosen, z), step


def _draw_from_pool(pool, cursor, flags):
    """The next pool rows for the rows flagged in ``flags`` (in order), and the new cursor."""
    index = jnp.clip(cursor + jnp.cumsum(flags) - 1, 0, pool.shape[0] - 1)
    return pool[index], cursor + jnp.sum(flags)


@functools.partial(jax.jit, static_argnames=("settings",))
def _descent_search(policy, set_value, pool, times, dt, t_top, disturbance=None, *, settings):
    """Gradient or finite-difference descent; ``(points (I, B, P, d), violated (I, B, P))``."""
    system = set_value.system
    objective, in_set, set_score = _problem(policy, set_value, times, dt, t_top, settings.delta, disturbance)
    step0 = jnp.float32(settings.step_size)
    key = stream_key(settings.seed, STREAM_FALSIFY)

    def evaluate(z, k):  # gradient estimate, oriented costs and the states they belong to
        if settings.method == "gradient":
            value, grad = jax.vmap(jax.value_and_grad(objective))(z)
            return grad, value[:, None], z[:, None, :], jnp.ones((*value.shape, 1), bool)
        r = jax.random.rademacher(jax.random.fold_in(key, k), z.shape, z.dtype)
        c = jnp.float32(settings.perturbation)
        points = jnp.stack([_project_box(system, z + c * r), _project_box(system, z - c * r)], axis=1)
        value = jax.vmap(jax.vmap(objective))(points)
        grad = ((value[:, 0] - value[:, 1]) / (2 * c))[:, None] * r
        return grad, value, points, jax.vmap(jax.vmap(in_set))(points)

    def body(carry, k):
        z, step, age, cursor = carry
        grad, value, points, inside = evaluate(z, k)
        violated = system.mode.violation(system.mode.sign * value) & inside
        z, step = _descent_move(system, in_set, set_score, z, step, jnp.where(jnp.isfinite(grad), grad, 0.0),
                                10 * step0, settings.keep_value)
        stalled = step < step0 / 64  # stuck at the boundary of S_delta (or a corner of the box)
        restart = jnp.any(violated, axis=1) | (age + 1 >= settings.max_steps) | stalled
        fresh, cursor = _draw_from_pool(pool, cursor, restart)
        carry = (jnp.where(restart[:, None], fresh, z), jnp.where(restart, step0, step),
                 jnp.where(restart, 0, age + 1), cursor)
        return carry, (points, violated)

    b = settings.batch
    carry = (pool[:b], jnp.full((b,), step0), jnp.zeros((b,), jnp.int32), jnp.int32(b))
    _, out = jax.lax.scan(body, carry, jnp.arange(settings.iterations))
    return out


@functools.partial(jax.jit, static_argnames=("settings",))
def _cross_entropy_search(policy, set_value, pool, times, dt, t_top, disturbance=None, *, settings):
    """Cross-entropy population search; ``(points (I, B, 1, d), violated (I, B, 1))``."""
    system = set_value.system
    objective, in_set, _ = _problem(policy, set_value, times, dt, t_top, settings.delta, disturbance)
    b = settings.batch
    elites = max(2, math.ceil(settings.elite_fraction * b))
    key = stream_key(settings.seed, STREAM_FALSIFY)

    def body(carry, k):
        population, cursor = carry
        value = jax.vmap(objective)(population)
        violated = system.mode.violation(system.mode.sign * value)
        best = population[jnp.argsort(jnp.where(jnp.isnan(value), -jnp.inf, value))[:elites]]
        mean, spread = jnp.mean(best, 0), jnp.maximum(jnp.std(best, 0), settings.min_spread)
        draws = _project_box(system, mean + spread * jax.random.normal(
            jax.random.fold_in(key, k), (4 * b, population.shape[1])))
        inside = jax.vmap(in_set)(draws)
        pick = jnp.argsort(~inside, stable=True)[:b]  # draws inside S_delta first
        short = ~inside[pick]
        fill, cursor = _draw_from_pool(pool, cursor, short)
        following = jnp.where(short[:, None], fill, draws[pick])
        return (following, cursor), (population[:, None, :], violated[:, None])

    _, out = jax.lax.scan(body, (pool[:b], jnp.int32(b)), jnp.arange(settings.iterations))
    return out


# ---- public entry points ---------------------------------------------------------------------

def falsify(policy: Value, settings: FalsifySettings = FalsifySettings(), *,
            set_value: Value | None = None,
            rollout_settings: RolloutSettings = RolloutSettings(), engine: Engine | None = None,
            force: bool = False, disturbance: Any = "learned") -> Falsification:
    """Search ``S_delta`` for counterexamples and confirm each with a plain rollout and with
    the certificate's early-exit rollout path.

    Args:
        policy: the value function (an ``rj.Value``) whose policy is rolled out.
        settings: method, budget in trajectories, level ``delta``, seed.
        set_value: the value function defining ``S_delta``; default ``policy``.
        rollout_settings: the same Euler step and horizon as certification.
        engine: where the pool's values and the confirming rollouts run (``reachjax.simulate.engine``;
            default: the default device); the search itself runs on the default device.
        force: allow a budget past the limits of ``reachjax.util.limits`` (refused by default, with
            the estimate).
        disturbance: who plays ``d`` (as for ``verify``): ``"learned"`` (default), ``"sampled"``, a
            model or a callable ``d(t, x)`` drive the search's and the confirming rollouts;
            ``"adversarial"`` (or an ``rj.AdversarySettings``) searches a disturbance signal for each of
            ``budget // rollouts_per_state`` uniform states of ``S_delta`` instead
            (``reachjax.search.adversary``), confirmed by the plain rollout under the found signal.

    Returns:
        a ``Falsification``: confirmed, deduplicated counterexample states with their set
        values, costs and violation times, and the trajectories simulated.
    """
    started = time.perf_counter()
    engine = Engine() if engine is None else engine
    policy = as_value(policy, "policy")
    set_value = policy if set_value is None else as_value(set_value, "set_value")
    same_problem(policy, set_value)
    system = set_value.system
    horizon = rollout_settings.resolve_horizon(system.t_max)
    check_falsify_budget(settings.budget, horizon, rollout_settings.dt, force=force)
    model = effective(resolve_disturbance(disturbance, settings.seed), system)
    model.check(system, horizon)
    pool = _uniform_pool(set_value, settings, horizon, settings.budget + settings.batch, engine)
    rollouts = settings.iterations * settings.rollouts_per_iteration if settings.method != "uniform" \
        else settings.budget
    if isinstance(model, Adversarial):
        found, rollouts = _adversarial_found(policy, pool, settings, model.settings, rollout_settings)
    elif settings.method == "uniform":
        found = _uniform_found(policy, pool[:settings.budget], rollout_settings, engine, model)
    else:
        found = _searched(policy, set_value, pool, settings, rollout_settings, horizon, engine, model)
    values = np.asarray(engine.values(set_value, horizon, found.states)) if len(found.states) \
        else np.zeros((0,), np.float32)
    inside = system.mode.in_safe_set(values, settings.delta)  # re-checked in float64 from the plain values
    states = found.states[inside]
    signals = None if found.signals is None else found.signals[inside]
    return Falsification(
        states=states, values=values[inside], costs=found.costs[inside],
        times=violation_times(policy, states, rollout_settings, disturbance=None if signals is not None else model,
                              signals=signals),
        found_at=found.found_at[inside], rollouts=rollouts,
        candidates=found.candidates, unconfirmed=found.candidates - int(inside.sum()), settings=settings,
        system=system, wall_s=time.perf_counter() - started, disturbance=model.describe(), signals=signals)


def _uniform_found(policy, states, rollout_settings, engine: Engine, model) -> _Found:
    plain = engine.rollout(policy, states, rollout_settings, disturbance=model)
    seen = plain.unsafe
    keep = seen & _certificate_path_unsafe(policy, states, rollout_settings, engine, model)
    return _Found(states[keep], np.flatnonzero(keep) + 1, plain.costs[keep], candidates=int(seen.sum()))


def _searched(policy, set_value, pool, settings: FalsifySettings, rollout_settings, horizon, engine, model) -> _Found:
    """The gradient, finite-difference or cross-entropy search over states, confirmed."""
    center, half = _box(set_value.system)
    num_steps = rollout_settings.num_steps(horizon)
    times = jnp.asarray(time_to_go_schedule(horizon, rollout_settings.dt, num_steps))
    search = _cross_entropy_search if settings.method == "cross_entropy" else _descent_search
    bound = None if model.is_learned else model
    with jax.default_matmul_precision("highest"):
        points, violated = search(policy, set_value, jnp.asarray((pool - center) / half, jnp.float32), times,
                                  np.float32(rollout_settings.dt), np.float32(horizon), bound, settings=settings)
    return _confirm(policy, center + half * np.asarray(points, np.float64), np.asarray(violated),
                    settings, rollout_settings, engine, model)


def _adversarial_found(policy, pool, settings: FalsifySettings, adversary, rollout_settings) -> tuple[_Found, int]:
    """A disturbance search (``reachjax.search.adversary``) from each of the first
    ``budget // rollouts_per_state`` pool states; those its found signal breaks, and the rollouts."""
    count = max(1, settings.budget // adversary.rollouts_per_state)
    states = pool[:count]
    out = adversarial_rollout(policy, states, adversary, rollout_settings)
    keep = out.unsafe
    found_at = (np.arange(count) + 1) * adversary.rollouts_per_state
    return _Found(states[keep], found_at[keep], out.costs[keep], candidates=int(keep.sum()),
                  signals=out.signals[keep]), out.rollouts


def _uniform_pool(set_value, settings: FalsifySettings, horizon: float, size: int, engine=None) -> np.ndarray:
    """``(size, d)`` i.i.d. uniform states of ``S_delta`` from the falsifier's own stream."""
    sampler = SetSampler(set_value, stream_key(settings.seed, STREAM_FALSIFY),
                         horizon, engine=engine)
    mode = set_value.system.mode
    fraction = float(np.mean(mode.in_safe_set(sampler.values(sampler.batch), settings.delta)))
    max_draws = int(20 * size / max(fraction, 1.0 / sampler.batch)) + sampler.batch
    states, _ = sampler.inside(settings.delta, size, max_draws)
    return np.asarray(states, np.float32)


@dataclasses.dataclass(frozen=True)
class _Found:
    states: np.ndarray
    found_at: np.ndarray
    costs: np.ndarray
    candidates: int
    signals: np.ndarray | None = None


def _confirm(policy, points, violated, settings: FalsifySettings, rollout_settings, engine: Engine,
             model=None) -> _Found:
    """Deduplicate the violating states the search saw (first sighting kept) and keep those
    that both the plain rollout and the certificate's early-exit path confirm."""
    d = points.shape[-1]
    per_iteration = settings.rollouts_per_iteration
    iteration = np.broadcast_to(np.arange(points.shape[0])[:, None, None], violated.shape)
    states = points[violated].astype(np.float32).reshape(-1, d)
    seen_at = (iteration[violated].reshape(-1) + 1) * per_iteration
    _, first = np.unique(states, axis=0, return_index=True)
    first = np.sort(first)
    states, seen_at = states[first], seen_at[first]
    if not len(states):
        return _Found(states, seen_at, np.zeros((0,), np.float32), candidates=0)
    checked = engine.rollout(policy, states, rollout_settings, disturbance=model)
    keep = checked.unsafe & _certificate_path_unsafe(policy, states, rollout_settings, engine, model)
    return _Found(states[keep], seen_at[keep], checked.costs[keep], candidates=len(states))


def _certificate_path_unsafe(policy, states, rollout_settings, engine: Engine, model=None) -> np.ndarray:
    """``(n,)`` violation flags from the rollout path the certificate's flags come from:
    ``early_exit_rollout`` with ``prune_unreachable`` wherever the system has a speed bound
    (as ``verification`` rolls out its samples)."""
    if not len(states):
        return np.zeros((0,), bool)
    out = engine.early_exit_rollout(policy, states, rollout_settings,
                                    prune_unreachable=policy.system.has_target_bound, values=False,
                                    disturbance=model)
    return np.asarray(out.unsafe, bool)


@jax.jit
def _violation_steps(policy, states, times, dt, disturbance=None, signals=None):
    system = policy.system

    def one(x0, signal):
        value = policy if disturbance is None else disturbance.bind(policy, x0, times[0], dt)
        if signal is not None:
            value = DisturbedValue(policy, SignalDisturbance(signal.shape[0], times.shape[0]), signal, times[0],
                                   jnp.asarray(dt, jnp.float32))
        step = closed_loop_step(value, dt)

        def traced(carry, inputs):  # the rollout's step, keeping each running cost
            carry = step(carry, inputs)
            return carry, carry[1]

        cost0, worst0 = running_cost_init(system, x0)
        steps = jnp.arange(times.shape[0], dtype=x0.dtype)
        _, costs = jax.lax.scan(traced, (x0, cost0, worst0), (steps, times))
        costs = jnp.concatenate([cost0[None], costs])
        if system.mode.sign > 0:  # avoid: the first state in the target set
            return jnp.argmax(system.mode.violation(costs))
        return jnp.argmin(jnp.where(jnp.isnan(costs), -jnp.inf, costs))  # closest approach

    return jax.vmap(one)(states, signals)


def violation_times(policy: Value, states: ArrayLike, rollout_settings: RolloutSettings = RolloutSettings(), *,
                    disturbance: Any = None, signals: ArrayLike | None = None) -> np.ndarray:
    """``(n,)`` seconds from the start at which each trajectory violates (under ``disturbance``, as
    for ``rollout``, or per-state piecewise-constant ``signals`` ``(n, segments, disturbance_dim)``).

    Avoid: the first Euler state in the target set (``J`` first ``<= 0``); reach and
    reach-avoid: the step at which the running cost reaches its final value (the closest
    approach to the target), which is where the violation is decided.
    """
    system = as_value(policy, "policy").system
    states = np.asarray(states, np.float32).reshape(-1, system.state_dim)
    if not len(states):
        return np.zeros((0,), np.float32)
    horizon = rollout_settings.resolve_horizon(system.t_max)
    times = jnp.asarray(time_to_go_schedule(horizon, rollout_settings.dt, rollout_settings.num_steps(horizon)))
    with jax.default_matmul_precision("highest"):
        steps = _violation_steps(policy, jnp.asarray(states), times, np.float32(rollout_settings.dt),
                                 rollout_model(policy, disturbance),
                                 None if signals is None else jnp.asarray(signals, jnp.float32))
    return (np.asarray(steps, np.float64) * rollout_settings.dt).astype(np.float32)
