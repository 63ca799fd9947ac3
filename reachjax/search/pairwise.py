"""Grid-certified unsafe states of the multi-vehicle tube: pairs that must collide.

Every pair ``(i, j)`` of a ``MultiVehicle`` state, taken alone, is a ``DubinsPair`` in
relative coordinates (car ``j`` in the frame of car ``i``; the derivation is in
``reachjax.systems.dubins_pair``). Its controls are the two cars' turn rates and both
maximise, so its tube ``V_pair`` at time-to-go ``T`` bounds the best any pair of turn-rate
signals can do: ``V_pair(r) < 0`` means every signal brings the pair to
``norm(p_i - p_j) < R`` within ``T``. The multi-vehicle game's policy only chooses turn
rates, so such a 9D state collides under every policy, whatever the third car does.

``V_pair`` is only known on a grid (``ground_truth.solve_tube``), so a state is called
*grid-certified unsafe* when some pair has ``V_grid(r) <= -m``. This is not a rigorous
bound: the margin ``m`` (``PairwiseBRT.margin``) rests on a measured convergence of the grid
tube, assumptions stated in ``docs/falsification.md``:

- grid error: the tube is solved on three grids refined by the ratio ``r`` (1.5) in every
  dimension; ``e_01`` and ``e_12`` are the largest differences between successive grids at
  the finer grid's nodes where either value is ``<= band`` (the proven side and a band above
  the zero level), at ``t = T`` (where the proofs are made). The observed order is
  ``p = log(e_01 / e_12) / log r``; with ``p' = min(p, 1)`` (first order at most) the coarse
  grid's error is estimated as ``e_01 r^p' / (r^p' - 1)`` (Richardson); ``p <= 0`` (no
  convergence shown) makes the margin infinite: nothing is certified;
- Euler rollouts: the certificate's rollouts take Euler steps of ``dt`` with the turn rates
  held over each step, and check the distance only at the steps. Under held turn rates each
  car's heading is exact and its Euler position is within ``v w dt / 2`` per step, so
  ``v w T dt / 2`` over ``T``, of the exact path; the pair distance moves by at most ``2 v``
  per second, and every time lies within ``dt / 2`` of a step. ``v dt (1 + w T)`` covers
  both, for both cars.

States that already collide at ``t = 0`` (``l(x) <= 0``) are *trivial*: no dynamics are
involved. Every count here is split into trivial and dynamic ones.

``check_proofs`` tests the margin with rollouts on dynamic states: they must violate under
the learned policy, under the pair grid's own optimal (most evasive) feedback, and under
the best open-loop turn rates of both cars that a gradient search finds.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, cast

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.certificates.volumes import volume_fraction
from reachjax.grid.solve import solve_tube
from reachjax.grid.value import GridInterpolant, tube_times, tube_value_function
from reachjax.simulate.rollouts import RolloutSettings, rollout, rollout_model
from reachjax.simulate.sampling import SetSampler
from reachjax.systems.base import smooth_norm, wrap_angle
from reachjax.systems.dubins_pair import DubinsPair
from reachjax.systems.multivehicle import PAIRS, MultiVehicle
from reachjax.types import Array, ArrayLike
from reachjax.util.presets import check_preset
from reachjax.util.streams import Stream, stream_key
from reachjax.value.base import Value, ValueFunction

__all__ = ["PAIRWISE_RESOLUTIONS", "PairwiseBRT", "check_horizon", "check_proofs", "euler_allowance",
           "load_pairwise_brt", "nearest_the_margin", "open_loop_escape", "pair_states", "pairwise_resolution",
           "proven_unsafe_volume", "proven_unsafe_volumes", "refined_resolution", "save_pairwise_brt",
           "solve_pairwise_brt"]

#: The pair tube's grid (``solve_pairwise_brt``'s ``resolution``) of each study preset.
PAIRWISE_RESOLUTIONS: dict[str, tuple[int, int, int]] = {
    "smoke": (21, 21, 16), "quick": (61, 61, 48), "paper": (101, 101, 80), "paper-eps": (61, 61, 48)}


def pairwise_resolution(preset: str) -> tuple[int, int, int]:
    """The pair tube's grid of the study preset ``preset`` (``PAIRWISE_RESOLUTIONS``)."""
    return PAIRWISE_RESOLUTIONS[check_preset(preset)]


def pair_states(states: ArrayLike) -> Array:
    """``(n, 3, 3)`` relative states ``(x, y, psi)`` of the pairs ``(0, 1), (0, 2), (1, 2)``
    of ``(n, 9)`` multi-vehicle states (car ``j`` in the frame of car ``i``)."""
    states = jnp.asarray(states)
    pos, th = states[:, :6].reshape(-1, 3, 2), states[:, 6:9]
    out = []
    for i, j in PAIRS:
        dp = pos[:, j] - pos[:, i]
        c, s = jnp.cos(th[:, i]), jnp.sin(th[:, i])
        out.append(jnp.stack([c * dp[:, 0] + s * dp[:, 1], -s * dp[:, 0] + c * dp[:, 1],
                              wrap_angle(th[:, j] - th[:, i])], axis=-1))
    return jnp.stack(out, axis=1)


@dataclasses.dataclass(frozen=True, eq=False)
class PairwiseBRT:
    """The pair tube of a ``MultiVehicle`` on a grid and the margin of its proofs.

    Attributes:
        system: the multi-vehicle problem; ``pair``: its ``DubinsPair``.
        values: ``(len(times), *shape)`` pair tube values; ``times``: times-to-go (s).
        margin: a state is grid-certified unsafe when some pair has ``V_pair(T) <= -margin``.
        margin_detail: the three grids' errors, the observed order, the factor, the Euler
            allowance and how they were measured.
        solve_seconds: wall time of the three grid solves.
        fine_values: ``(len(times), *fine_shape)`` the finest grid's tube (its evasive feedback
            in ``check_proofs``); kept in memory only, not in ``save_pairwise_brt``'s file.
    """

    system: MultiVehicle
    pair: DubinsPair
    values: np.ndarray
    times: np.ndarray
    margin: float
    margin_detail: dict
    solve_seconds: float = float("nan")
    fine_values: np.ndarray | None = dataclasses.field(default=None, repr=False)

    @property
    def interpolant(self) -> GridInterpolant:
        return GridInterpolant.for_system(self.pair, tuple(self.values.shape[1:]), self.times)

    def value_function(self) -> ValueFunction:
        """The pair tube as a value function (its policy is the most evasive one)."""
        return tube_value_function(self.pair, self.values, self.times)

    def fine_value_function(self) -> ValueFunction:
        """The finest grid's tube as a value function (a ValueError when not held, e.g. a loaded file)."""
        if self.fine_values is None:
            raise ValueError("this PairwiseBRT holds no finest-grid tube (solve_pairwise_brt keeps it; files do not)")
        return tube_value_function(self.pair, self.fine_values, self.times)

    def pair_values(self, states: ArrayLike) -> np.ndarray:
        """``(n, 3)`` pair values ``V_pair(r_ij, T)`` of ``(n, 9)`` states (NaN outside the pair box)."""
        rel = pair_states(np.asarray(states, np.float32).reshape(-1, 9))
        values = np.asarray(_interpolate(self.interpolant, jnp.asarray(self.values), rel))
        inside = self.pair.in_test_box(np.asarray(rel).reshape(-1, 3)).reshape(values.shape)
        return np.where(inside, values, np.nan)

    def proven_unsafe(self, states: ArrayLike) -> np.ndarray:
        """``(n,)`` bool, grid-certified unsafe: some pair lies inside the grid BRT by at least
        ``margin``."""
        with np.errstate(invalid="ignore"):
            return np.any(self.pair_values(states) <= -self.margin, axis=1)

    def trivial(self, states: ArrayLike) -> np.ndarray:
        """``(n,)`` bool: already in collision at ``t = 0`` (``l(x) <= 0``), no dynamics involved."""
        states = np.asarray(states, np.float32).reshape(-1, 9)
        if not len(states):
            return np.zeros((0,), bool)
        return np.asarray(jax.vmap(self.system.target)(jnp.asarray(states))) <= 0

    @property
    def t_max(self) -> float:
        """The horizon of the proofs: the pair tube's last time-to-go (s)."""
        return float(self.times[-1])


@functools.partial(jax.jit, static_argnums=0)
def _interpolate(interpolant, values, rel):
    """Pair values at the last time-to-go of ``(..., 3)`` relative states."""
    t_top = np.float32(interpolant.times[-1])
    return jax.vmap(lambda x: interpolant(values, t_top, x))(rel.reshape(-1, 3)).reshape(rel.shape[:-1])


def refined_resolution(pair: DubinsPair, resolution: tuple[int, ...], ratio: float) -> tuple[int, ...]:
    """The grid whose spacing is ``1 / ratio`` of ``resolution``'s in every dimension:
    ``(n - 1) ratio + 1`` points on a bounded dimension, ``n ratio`` on a periodic (angle) one;
    a ValueError unless those are whole numbers."""
    out = []
    for i, n in enumerate(resolution):
        m = n * ratio if i in pair.angle_dims else (n - 1) * ratio + 1
        if abs(m - round(m)) > 1e-9:
            raise ValueError(f"refinement {ratio} of resolution {tuple(resolution)} is not a whole number of "
                             f"points in dimension {i} ({m:g}); choose a resolution with (n - 1) (or n, for the "
                             "angle) divisible accordingly")
        out.append(int(round(m)))  # noqa: RUF046 (round of a numpy<2 or jax scalar is not an int)
    return tuple(out)


def euler_allowance(system: MultiVehicle, dt: float) -> float:
    """``v dt (1 + w T)``: how much closer a pair's exact path under the rollout's held turn
    rates can come than its Euler steps show (see the module docstring)."""
    return system.velocity * dt * (1.0 + system.omega_max * system.t_max)


def _grid_difference(pair, coarse_values, coarse_times, fine_states, fine_top, t_top, band):
    """Largest ``|I(coarse)(x) - fine(x)|`` at the fine grid's nodes where either value is
    ``<= band`` (with their count), and where either is ``<= 0`` (the proven side only)."""
    coarse = GridInterpolant.for_system(pair, tuple(coarse_values.shape[1:]), coarse_times)
    nodes = jnp.asarray(fine_states.reshape(-1, 3), jnp.float32)
    at_nodes = np.asarray(jax.jit(jax.vmap(lambda x: coarse(jnp.asarray(coarse_values, jnp.float32),
                                                            np.float32(t_top), x)))(nodes))
    fine = np.asarray(fine_top).reshape(-1)
    lowest = np.minimum(at_nodes, fine)
    diff = np.abs(at_nodes - fine)
    near = lowest <= band
    inside = lowest <= 0
    return {"error": float(np.max(diff[near])) if near.any() else 0.0, "nodes": int(near.sum()),
            "error_proven_side": float(np.max(diff[inside])) if inside.any() else 0.0}


def solve_pairwise_brt(system: MultiVehicle, resolution: tuple[int, int, int] = (61, 61, 48), *,
                       refinement: float = 1.5, time_step: float = 0.05, dt: float = 0.0025, band: float = 0.1,
                       accuracy: str = "very_high", max_order: float = 1.0) -> PairwiseBRT:
    """Solve the pair tube of ``system`` and choose the margin of the proofs from measured convergence.

    Args:
        system: a ``MultiVehicle``.
        resolution: pair grid points ``(x, y, psi)`` of the tube the proofs use.
        refinement: spacing ratio ``r`` between it and the two finer grids of the error
            estimate (``refined_resolution``: 61 x 61 x 48 -> 91 x 91 x 72 -> 136 x 136 x 108).
        time_step: largest step (s) between solved times-to-go.
        dt: Euler step of the rollouts the proofs must hold for (s).
        band: the grid errors are measured at nodes where either value is ``<= band`` (the
            proven side, ``V <= -margin``, and a band above the zero level).
        accuracy: ``hj.SolverSettings.with_accuracy`` preset.
        max_order: the order used in the factor ``r^p / (r^p - 1)`` is at most this (a
            measured order above first is not trusted near the tube's kinks).
    """
    if not isinstance(system, MultiVehicle):
        raise ValueError(f"solve_pairwise_brt needs a MultiVehicle system; got {type(system).__name__}")
    if not (refinement > 1):
        raise ValueError(f"refinement must exceed 1; got {refinement!r}")
    pair = DubinsPair.of(system)
    grids = [tuple(resolution), refined_resolution(pair, resolution, refinement),
             refined_resolution(pair, resolution, refinement ** 2)]
    started = time.perf_counter()
    times = tube_times(system.t_max, time_step)
    _, values = solve_tube(pair, grids[0], times, accuracy=accuracy)
    middle_states, middle = solve_tube(pair, grids[1], [system.t_max], accuracy=accuracy)
    fine_states, fine = solve_tube(pair, grids[2], times, accuracy=accuracy)  # whole tube: its feedback
    top = [0.0, system.t_max]
    first = _grid_difference(pair, values, times, middle_states, middle[-1], system.t_max, band)
    second = _grid_difference(pair, middle, top, fine_states, fine[-1], system.t_max, band)
    e01, e12 = first["error"], second["error"]
    order = math.log(e01 / e12) / math.log(refinement) if e01 > 0 and e12 > 0 else float("nan")
    converging = bool(e01 == 0.0 or (math.isfinite(order) and order > 0))
    used = min(order, max_order) if math.isfinite(order) else max_order
    factor = refinement ** used / (refinement ** used - 1) if converging else float("inf")
    bound = factor * e01 if e01 > 0 else 0.0
    euler = euler_allowance(system, dt)
    margin = bound + euler
    detail = {"grid_error": e01, "grid_errors": [e01, e12], "observed_order": order, "order_used": used,
              "max_order": max_order, "refinement": refinement, "grid_error_factor": factor,
              "grid_error_bound": bound, "converging": converging, "euler_allowance": euler, "dt": dt,
              "band": band, "horizon": system.t_max, "resolution": list(grids[0]),
              "check_resolution": list(grids[1]), "resolutions": [list(g) for g in grids],
              "nodes_compared": first["nodes"], "nodes_compared_each": [first["nodes"], second["nodes"]],
              "grid_errors_proven_side": [first["error_proven_side"], second["error_proven_side"]],
              "accuracy": accuracy,
              "measured": "at t = T, at the finer grid's nodes where either value is <= band"}
    return PairwiseBRT(system=system, pair=pair, values=np.asarray(values, np.float32), times=np.asarray(times),
                       margin=margin, margin_detail=detail, solve_seconds=time.perf_counter() - started,
                       fine_values=np.asarray(fine, np.float32))


def check_horizon(brt: PairwiseBRT, horizon: float, dt: float | None = None) -> None:
    """ValueError unless ``horizon`` is the pair tube's ``t_max`` (a state certified to collide
    within ``t_max`` may not collide within a shorter horizon, and the tube says nothing
    beyond it) and, given ``dt``, unless ``dt`` is at most the step the margin's Euler
    allowance was derived for."""
    if not math.isclose(float(horizon), brt.t_max, rel_tol=1e-9, abs_tol=0.0):
        raise ValueError(f"the rollout horizon {horizon} must equal the pair tube's t_max {brt.t_max}")
    derived = brt.margin_detail.get("dt")
    if dt is not None and derived is not None and float(dt) > float(derived) * (1 + 1e-9):
        raise ValueError(f"the rollouts' dt {dt} exceeds the dt {derived} the margin's Euler allowance is for")


def proven_unsafe_volume(brt: PairwiseBRT, set_value: Value, *, level: float = 0.0, num: int = 200_000,
                         seed: int = 0, confidence: float = 0.95, examples: int = 5) -> dict:
    """Volume of ``S_level = {V >= level}`` that is grid-certified unsafe, with exact intervals.

    Args:
        brt: the pair tube (``solve_pairwise_brt``).
        set_value: the learned tube (an ``rj.Value``).
        level: the set's level (0: the learned set; the certified level for the certified set).
        num: uniform test-box samples.
        seed: their random stream.
        confidence: of the Clopper-Pearson intervals.
        examples: grid-certified unsafe states of the set to report.

    Returns:
        dict: ``box`` (fraction of the test box in the set and certified unsafe), ``of_set``
        (fraction of the set certified unsafe), each ``{estimate, low, high, count, total}``;
        the same split into ``box_trivial`` / ``box_dynamic`` and ``of_set_trivial`` /
        ``of_set_dynamic`` (states already in collision at ``t = 0``, and the rest); and
        ``examples`` (states, learned values, pair values; dynamic ones first).
    """
    return proven_unsafe_volumes(brt, {"set": (set_value, level)}, num=num, seed=seed, confidence=confidence,
                                 examples=examples)["set"]


def proven_unsafe_volumes(brt: PairwiseBRT, sets: Mapping[str, tuple[Value, float]], *, num: int = 200_000,
                          seed: int = 0, confidence: float = 0.95, examples: int = 5) -> dict[str, dict]:
    """``proven_unsafe_volume`` of several sets ``{name: (value, level)}`` on the same
    ``num`` uniform samples: the states are drawn and checked against the pair tube once, the
    learned values computed once per value function (sets that share one differ only in
    level). Returns ``{name: report}``, each as ``proven_unsafe_volume`` returns it."""
    states, proven, trivial, values_of, reports = None, None, None, {}, {}
    for name, (set_value, level) in sets.items():
        check_horizon(brt, set_value.system.t_max)
        key = id(set_value)
        if key not in values_of:
            sampler = SetSampler(set_value, stream_key(seed, Stream.PROOF_VOLUME), set_value.system.t_max)
            draws = [sampler.draw(i) for i in range(math.ceil(num / sampler.batch))]
            values_of[key] = np.concatenate([v for _, v in draws])[:num]
            if states is None:  # the draws depend on the key only: the same states for every set
                states = np.concatenate([x for x, _ in draws])[:num]
                proven = brt.proven_unsafe(states)
                trivial = brt.trivial(states)
        values = values_of[key]
        assert states is not None and proven is not None and trivial is not None  # set by the first draw
        in_set = set_value.system.mode.in_safe_set(values, level)
        both = in_set & proven
        pick = np.concatenate([np.flatnonzero(both & ~trivial), np.flatnonzero(both & trivial)])[:examples]

        def share(flags, within=None):
            if within is None:
                return volume_fraction(flags, confidence=confidence).to_json()
            return volume_fraction(flags[within], confidence=confidence).to_json() if within.any() else None

        reports[name] = {
            "level": float(level), "margin": brt.margin,
            "box": share(both), "box_trivial": share(both & trivial), "box_dynamic": share(both & ~trivial),
            "of_set": share(proven, in_set), "of_set_trivial": share(proven & trivial, in_set),
            "of_set_dynamic": share(proven & ~trivial, in_set),
            "examples": {"states": states[pick].tolist(), "values": values[pick].tolist(),
                         "pair_values": brt.pair_values(states[pick]).tolist()}}
    return reports


def _disturbance_name(policy: Value, disturbance: Any) -> str:
    """The disturbance model the 9D rollout ran under (``learned`` for a system without one)."""
    model = rollout_model(policy, disturbance)
    return "learned" if model is None else model.name


def check_proofs(brt: PairwiseBRT, policy: Value, states: ArrayLike,
                 rollout_settings: RolloutSettings = RolloutSettings(), *, search_steps: int = 60,
                 search_starts: int = 8, seed: int = 0, disturbance: Any = "learned") -> dict:
    """Roll grid-certified unsafe states out four ways; all must violate for the margin to hold.

    1. the 9D rollout under the learned ``policy`` (with ``disturbance`` as for ``rollout``: the
       multivehicle system has none, so every model reduces to the learned one, recorded in
       ``disturbance``);
    2. the pair whose grid value is lowest, steered by the pair grid's optimal (most evasive)
       feedback;
    2b. that pair steered by the finest grid's evasive feedback (when ``brt`` holds it);
    3. that pair under open-loop turn rates of both cars chosen by a gradient search that
       maximises the smallest distance over the Euler steps (``open_loop_escape``).

    The rollout horizon must be the pair tube's ``t_max`` (``check_horizon``).

    Returns dict: ``checked``, ``trivial`` / ``dynamic`` (already colliding at ``t = 0`` or
    not), ``learned_policy_unsafe``, ``evasive_pair_unsafe``, ``evasive_fine_pair_unsafe``
    (absent without the finest tube), ``open_loop_unsafe`` (counts),
    each unsafe count also over the dynamic states (``..._dynamic``), and the largest cost
    each found (a cost above 0 is an escape: the proof failed).
    """
    horizon = rollout_settings.resolve_horizon(brt.system.t_max)
    check_horizon(brt, horizon, rollout_settings.dt)
    states = np.asarray(states, np.float32).reshape(-1, 9)
    empty = {"checked": 0, "trivial": 0, "dynamic": 0, "learned_policy_unsafe": 0, "evasive_pair_unsafe": 0,
             "open_loop_unsafe": 0}
    if not len(states):
        return empty
    trivial = brt.trivial(states)
    nine = rollout(policy, states, rollout_settings, disturbance=disturbance)
    pv = brt.pair_values(states)
    deepest = np.nanargmin(np.where(np.isnan(pv), np.inf, pv), axis=1)
    rel = np.asarray(pair_states(states))[np.arange(len(states)), deepest]
    pair_out = rollout(brt.value_function(), rel, rollout_settings)
    fine_out, fine_shape = None, []
    if brt.fine_values is not None:
        fine_shape = list(brt.fine_values.shape[1:])
        fine_out = rollout(brt.fine_value_function(), rel, rollout_settings)
    pairs = np.asarray(PAIRS)[deepest]
    escape = open_loop_escape(brt.system, states, pairs, rollout_settings.dt, rollout_settings.num_steps(horizon),
                              steps=search_steps, starts=search_starts, seed=seed)
    out: dict[str, Any] = {"checked": len(states), "trivial": int(trivial.sum()), "dynamic": int((~trivial).sum()),
                           "disturbance": _disturbance_name(policy, disturbance)}
    ways = [("learned_policy", nine.unsafe, nine.costs), ("evasive_pair", pair_out.unsafe, pair_out.costs)]
    if fine_out is not None:
        ways.append(("evasive_fine_pair", fine_out.unsafe, fine_out.costs))
        out["fine_resolution"] = fine_shape
    for name, unsafe, costs in (*ways, ("open_loop", escape <= 0, escape)):
        out[f"{name}_unsafe"] = int(np.sum(unsafe))
        out[f"{name}_unsafe_dynamic"] = int(np.sum(unsafe & ~trivial))
        out[f"largest_{name}_cost"] = float(np.max(costs))
    out["open_loop_search"] = {"steps": int(search_steps), "starts": int(search_starts),
                               "method": "Adam on tanh-parametrised per-step turn rates of both cars"}
    return out


def nearest_the_margin(brt: PairwiseBRT, states: ArrayLike, count: int = 64) -> np.ndarray:
    """Up to ``count`` dynamic (not yet colliding) grid-certified unsafe rows of ``states``,
    those whose certifying pair value is closest to ``-margin`` first: the proofs most
    likely to fail if the margin were too small."""
    states = np.asarray(states, np.float32).reshape(-1, 9)
    pick = np.flatnonzero(brt.proven_unsafe(states) & ~brt.trivial(states))
    with np.errstate(invalid="ignore"):
        deepest = np.nanmin(brt.pair_values(states[pick]), axis=1) if len(pick) else np.zeros((0,))
    return states[pick[np.argsort(-deepest, kind="stable")[:int(count)]]]


def _pair_distance_cost(system: MultiVehicle, x0: jax.Array, u: jax.Array, dt) -> jax.Array:
    """``min_k norm(p_i - p_j) - R`` over the Euler steps ``k = 0..K`` of two cars ``x0 = (x_i,
    y_i, th_i, x_j, y_j, th_j)`` under per-step turn rates ``u`` ``(K, 2)``, stepped as the 9D
    rollout steps them (position by the heading at the step's start, heading by ``dt u``, wrap)."""
    v, radius = system.velocity, system.radius

    def step(carry, uk):
        p, th = carry
        p = p + dt * v * jnp.stack([jnp.cos(th), jnp.sin(th)], axis=-1)
        th = wrap_angle(th + dt * uk)
        return (p, th), smooth_norm(p[0] - p[1]) - radius

    p0 = jnp.stack([x0[:2], x0[3:5]])
    th0 = jnp.stack([x0[2], x0[5]])
    _, dist = jax.lax.scan(step, (p0, th0), u)
    return jnp.minimum(smooth_norm(p0[0] - p0[1]) - radius, jnp.min(dist))


@functools.partial(jax.jit, static_argnames=("system", "num_steps", "steps", "starts"))
def _escape_search(system, x0, dt, key, *, num_steps, steps, starts):
    w = system.omega_max
    n = x0.shape[0]
    fixed = jnp.array([[0.0, 0.0], [3.0, 3.0], [3.0, -3.0], [-3.0, 3.0], [-3.0, -3.0]])[:starts]
    random = 2.0 * jax.random.normal(key, (max(starts - fixed.shape[0], 0), num_steps, 2))
    a0 = jnp.concatenate([jnp.broadcast_to(fixed[:, None, :], (fixed.shape[0], num_steps, 2)), random])
    a0 = jnp.broadcast_to(a0[None], (n, *a0.shape))                   # (n, starts, K, 2)

    def cost(a, x):
        return _pair_distance_cost(system, x, w * jnp.tanh(a), dt)

    value_and_grad = jax.vmap(jax.vmap(jax.value_and_grad(cost), in_axes=(0, None)), in_axes=(0, 0))

    def body(carry, i):
        a, m, s, best = carry
        c, g = value_and_grad(a, x0)
        best = jnp.maximum(best, c)
        m = 0.9 * m + 0.1 * g
        s = 0.999 * s + 0.001 * g * g
        step = 0.2 * (m / (1 - 0.9 ** (i + 1))) / (jnp.sqrt(s / (1 - 0.999 ** (i + 1))) + 1e-8)
        return (a + step, m, s, best), None

    init = (a0, jnp.zeros_like(a0), jnp.zeros_like(a0), jnp.full(a0.shape[:2], -jnp.inf))
    (a, _, _, best), _ = jax.lax.scan(body, init, jnp.arange(steps, dtype=jnp.float32))
    best = jnp.maximum(best, jax.vmap(jax.vmap(cost, in_axes=(0, None)), in_axes=(0, 0))(a, x0))
    return jnp.max(best, axis=1)


def open_loop_escape(system: MultiVehicle, states: ArrayLike, pairs: ArrayLike, dt: float, num_steps: int, *,
                     steps: int = 60, starts: int = 8, seed: int = 0) -> np.ndarray:
    """``(n,)`` the largest ``min_k norm(p_i - p_j) - R`` found for pair ``pairs[n] = (i, j)`` of
    each 9D state over open-loop turn rates ``|u| <= w`` of both cars, one per Euler step
    (``num_steps`` steps of ``dt``, stepped as the 9D rollout steps them).

    Gradient ascent (Adam, ``steps`` iterations) on ``u = w tanh(a)`` from ``starts`` starts:
    no turn, the four constant full turns, and random turn-rate sequences. A value above 0
    is an escape: the pair avoids a collision. This is a search, not a proof that no escape
    exists.
    """
    states = np.asarray(states, np.float32).reshape(-1, 9)
    if not len(states):
        return np.zeros((0,), np.float32)
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    i, j = pairs[:, 0], pairs[:, 1]
    rows = np.arange(len(states))
    x0 = np.stack([states[rows, 2 * i], states[rows, 2 * i + 1], states[rows, 6 + i],
                   states[rows, 2 * j], states[rows, 2 * j + 1], states[rows, 6 + j]], axis=1)
    with jax.default_matmul_precision("highest"):
        best = _escape_search(system, jnp.asarray(x0), np.float32(dt), jax.random.PRNGKey(seed),
                              num_steps=int(num_steps), steps=int(steps), starts=int(starts))
    return np.asarray(best)


def save_pairwise_brt(brt: PairwiseBRT, path) -> Path:
    """Write the pair tube and its margin to ``path`` (npz, atomically)."""
    from reachjax.systems import system_to_dict
    from reachjax.util.files import atomic_save_npz

    meta = {"system": system_to_dict(brt.system), "margin": brt.margin, "margin_detail": brt.margin_detail,
            "solve_seconds": brt.solve_seconds}
    return atomic_save_npz(Path(path), values=brt.values, times=brt.times, meta=np.asarray(json.dumps(meta)))


def load_pairwise_brt(path) -> PairwiseBRT:
    """Read back ``save_pairwise_brt``'s file."""
    from reachjax.systems import system_from_dict
    from reachjax.util.safe_load import load_npz
    from reachjax.value.normalisation import split_legacy_system_dict

    data = load_npz(path, ("values", "times", "meta"), what="pairwise BRT file")
    meta = json.loads(str(data["meta"]))
    system = system_from_dict(split_legacy_system_dict(meta["system"])[0])  # older files: angle_alpha_factor
    return PairwiseBRT(system=cast(MultiVehicle, system), pair=DubinsPair.of(system), values=data["values"],
                       times=data["times"],
                       margin=float(meta["margin"]), margin_detail=meta["margin_detail"],
                       solve_seconds=float(meta["solve_seconds"]))
