"""Deterministic proofs of error for the multi-vehicle tube: pairs that must collide.

Every pair ``(i, j)`` of a ``MultiVehicle`` state, taken alone, is a ``DubinsPair`` in
relative coordinates (car ``j`` in the frame of car ``i``; the derivation is in
``reachjax.systems.dubins_pair``). Its controls are the two cars' turn rates and both
maximise, so its grid tube ``V_pair`` (``ground_truth.solve_tube``) at time-to-go ``T``
bounds the best any pair of turn-rate signals can do: ``V_pair(r) <= -m`` means every
signal brings the pair to ``norm(p_i - p_j) - R <= -m`` within ``T``. The multi-vehicle
game's policy only chooses turn rates, so such a 9D state collides under every policy,
whatever the third car does: it is *provably unsafe*, and a learned tube that calls it safe
(``V >= delta``) is wrong there, which no sampling method can hide.

The margin ``m`` (``PairwiseBRT.margin``) covers the two numerical gaps:

- grid error: the tube is solved on a second, finer grid, and ``2 max |V_coarse - V_fine|``
  over the finer grid's nodes near the zero level (``|V| <= band``) is taken; if the error
  shrinks at least linearly with the spacing, the coarse grid's own error is at most twice
  its difference to the finer one;
- Euler rollouts: the certificate's rollouts take Euler steps of ``dt`` and check the
  distance only at the steps; over ``T`` the Euler path of each car stays within
  ``v w dt T`` of the exact path under the same held turn rates, and the distance changes
  by at most ``2 v dt`` between two steps, so ``2 v dt (1 + 2 w T)`` covers both cars.

``check_proofs`` tests the margin with rollouts: the proven-unsafe states must violate
under the learned policy, and each pair must still collide when it steers by the pair
grid's own optimal (most evasive) policy.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.ground_truth import GridInterpolant, solve_tube, tube_times, tube_value_function
from reachjax.rollout import RolloutSettings, rollout
from reachjax.sampling import SetSampler
from reachjax.systems.base import wrap_angle
from reachjax.systems.dubins_pair import DubinsPair
from reachjax.systems.multivehicle import PAIRS, MultiVehicle
from reachjax.types import Array, ArrayLike
from reachjax.value import Value, ValueFunction
from reachjax.volumes import volume_fraction

__all__ = ["PairwiseBRT", "check_proofs", "load_pairwise_brt", "pair_states", "proven_unsafe_volume",
           "proven_unsafe_volumes",
           "save_pairwise_brt", "solve_pairwise_brt"]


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
        margin: a state is proven unsafe when some pair has ``V_pair(T) <= -margin``.
        margin_detail: the grid error, the Euler allowance and how they were measured.
        solve_seconds: wall time of both grid solves.
    """

    system: MultiVehicle
    pair: DubinsPair
    values: np.ndarray
    times: np.ndarray
    margin: float
    margin_detail: dict
    solve_seconds: float = float("nan")

    @property
    def interpolant(self) -> GridInterpolant:
        return GridInterpolant.for_system(self.pair, tuple(self.values.shape[1:]), self.times)

    def value_function(self) -> ValueFunction:
        """The pair tube as a value function (its policy is the most evasive one)."""
        return tube_value_function(self.pair, self.values, self.times)

    def pair_values(self, states: ArrayLike) -> np.ndarray:
        """``(n, 3)`` pair values ``V_pair(r_ij, T)`` of ``(n, 9)`` states (NaN outside the pair box)."""
        rel = pair_states(np.asarray(states, np.float32).reshape(-1, 9))
        values = np.asarray(_interpolate(self.interpolant, jnp.asarray(self.values), rel))
        inside = self.pair.in_test_box(np.asarray(rel).reshape(-1, 3)).reshape(values.shape)
        return np.where(inside, values, np.nan)

    def proven_unsafe(self, states: ArrayLike) -> np.ndarray:
        """``(n,)`` bool: some pair lies inside the pair BRT by at least ``margin``."""
        with np.errstate(invalid="ignore"):
            return np.any(self.pair_values(states) <= -self.margin, axis=1)


@functools.partial(jax.jit, static_argnums=0)
def _interpolate(interpolant, values, rel):
    """Pair values at the last time-to-go of ``(..., 3)`` relative states."""
    t_top = np.float32(interpolant.times[-1])
    return jax.vmap(lambda x: interpolant(values, t_top, x))(rel.reshape(-1, 3)).reshape(rel.shape[:-1])


def solve_pairwise_brt(system: MultiVehicle, resolution: tuple[int, int, int] = (61, 61, 48), *,
                       check_resolution: tuple[int, int, int] | None = None, time_step: float = 0.05,
                       dt: float = 0.0025, band: float = 0.1, accuracy: str = "very_high") -> PairwiseBRT:
    """Solve the pair tube of ``system`` and choose the margin of the proofs.

    Args:
        system: a ``MultiVehicle``.
        resolution: pair grid points ``(x, y, psi)``.
        check_resolution: the finer grid of the error estimate (default 1.5 times as many
            points per dimension).
        time_step: largest step (s) between solved times-to-go.
        dt: Euler step of the rollouts the proofs must hold for (s).
        band: the grid error is measured at nodes with ``|V| <= band``.
        accuracy: ``hj.SolverSettings.with_accuracy`` preset.
    """
    if not isinstance(system, MultiVehicle):
        raise ValueError(f"solve_pairwise_brt needs a MultiVehicle system; got {type(system).__name__}")
    pair = DubinsPair.of(system)
    check_resolution = check_resolution or tuple(int(math.ceil(1.5 * n)) for n in resolution)
    if not all(c > r for c, r in zip(check_resolution, resolution)):
        raise ValueError(f"check_resolution {check_resolution} must be finer than resolution {resolution}")
    started = time.perf_counter()
    times = tube_times(system.t_max, time_step)
    _, values = solve_tube(pair, resolution, times, accuracy=accuracy)
    fine_states, fine = solve_tube(pair, check_resolution, [system.t_max], accuracy=accuracy)
    coarse = GridInterpolant.for_system(pair, tuple(values.shape[1:]), times)
    nodes = jnp.asarray(fine_states.reshape(-1, 3), jnp.float32)
    at_nodes = np.asarray(jax.jit(jax.vmap(lambda x: coarse(jnp.asarray(values, jnp.float32),
                                                            np.float32(system.t_max), x)))(nodes))
    fine = fine[-1].reshape(-1)
    near = (np.abs(fine) <= band) | (np.abs(at_nodes) <= band)
    grid_error = float(np.max(np.abs(at_nodes[near] - fine[near]))) if near.any() else 0.0
    euler = 2 * system.velocity * dt * (1 + 2 * system.omega_max * system.t_max)
    detail = {"grid_error": grid_error, "grid_error_factor": 2.0, "euler_allowance": euler, "dt": dt,
              "band": band, "resolution": list(resolution), "check_resolution": list(check_resolution),
              "nodes_compared": int(near.sum()), "accuracy": accuracy}
    return PairwiseBRT(system=system, pair=pair, values=np.asarray(values, np.float32), times=np.asarray(times),
                       margin=2.0 * grid_error + euler, margin_detail=detail,
                       solve_seconds=time.perf_counter() - started)


def proven_unsafe_volume(brt: PairwiseBRT, set_value: Value, *, level: float = 0.0, num: int = 200_000,
                         seed: int = 0, confidence: float = 0.95, examples: int = 5) -> dict:
    """Volume of ``S_level = {V >= level}`` that is provably unsafe, with exact intervals.

    Args:
        brt: the pair tube (``solve_pairwise_brt``).
        set_value: the learned tube (an ``rj.Value``).
        level: the set's level (0: the learned set; the certified level for the certified set).
        num: uniform test-box samples.
        seed: their random stream.
        confidence: of the Clopper-Pearson intervals.
        examples: provably unsafe states of the set to report.

    Returns:
        dict: ``box`` (fraction of the test box in the set and proven unsafe), ``of_set``
        (fraction of the set proven unsafe), each ``{estimate, low, high, count, total}``,
        and ``examples`` (states, learned values, pair values).
    """
    return proven_unsafe_volumes(brt, {"set": (set_value, level)}, num=num, seed=seed, confidence=confidence,
                                 examples=examples)["set"]


def proven_unsafe_volumes(brt: PairwiseBRT, sets: Mapping[str, tuple[Value, float]], *, num: int = 200_000,
                          seed: int = 0, confidence: float = 0.95, examples: int = 5) -> dict[str, dict]:
    """``proven_unsafe_volume`` of several sets ``{name: (value, level)}`` on the same
    ``num`` uniform samples: the states are drawn and checked against the pair tube once, the
    learned values computed once per value function (sets that share one differ only in
    level). Returns ``{name: report}``, each as ``proven_unsafe_volume`` returns it."""
    states, proven, values_of, reports = None, None, {}, {}
    for name, (set_value, level) in sets.items():
        key = id(set_value)
        if key not in values_of:
            sampler = SetSampler(set_value, jax.random.fold_in(jax.random.PRNGKey(seed), 11), set_value.system.t_max)
            draws = [sampler.draw(i) for i in range(math.ceil(num / sampler.batch))]
            values_of[key] = np.concatenate([v for _, v in draws])[:num]
            if states is None:  # the draws depend on the key only: the same states for every set
                states = np.concatenate([x for x, _ in draws])[:num]
                proven = brt.proven_unsafe(states)
        values = values_of[key]
        in_set = set_value.system.mode.in_safe_set(values, level)
        both = in_set & proven
        pick = np.flatnonzero(both)[:examples]
        reports[name] = {
            "level": float(level), "margin": brt.margin,
            "box": volume_fraction(both, confidence=confidence).to_json(),
            "of_set": (volume_fraction(proven[in_set], confidence=confidence).to_json() if in_set.any()
                       else None),
            "examples": {"states": states[pick].tolist(), "values": values[pick].tolist(),
                         "pair_values": brt.pair_values(states[pick]).tolist()}}
    return reports


def check_proofs(brt: PairwiseBRT, policy: Value, states: ArrayLike,
                 rollout_settings: RolloutSettings = RolloutSettings()) -> dict:
    """Roll provably unsafe states out two ways; both must violate for the margin to hold.

    Returns dict: ``learned_policy_unsafe`` (of the 9D rollouts under ``policy``) and
    ``evasive_pair_unsafe`` (the closest pair of each state, rolled out as a ``DubinsPair``
    under the pair grid's optimal policy), each a count, and ``checked``.
    """
    states = np.asarray(states, np.float32).reshape(-1, 9)
    if not len(states):
        return {"checked": 0, "learned_policy_unsafe": 0, "evasive_pair_unsafe": 0}
    nine = rollout(policy, states, rollout_settings)
    pv = brt.pair_values(states)
    deepest = np.nanargmin(np.where(np.isnan(pv), np.inf, pv), axis=1)
    rel = np.asarray(pair_states(states))[np.arange(len(states)), deepest]
    pair_out = rollout(brt.value_function(), rel, rollout_settings)
    return {"checked": int(len(states)), "learned_policy_unsafe": int(nine["unsafe"].sum()),
            "evasive_pair_unsafe": int(pair_out["unsafe"].sum()),
            "largest_learned_policy_cost": float(np.max(nine["costs"])),
            "largest_evasive_pair_cost": float(np.max(pair_out["costs"]))}



def save_pairwise_brt(brt: PairwiseBRT, path) -> Path:
    """Write the pair tube and its margin to ``path`` (npz, atomically)."""
    from reachjax.io import atomic_save_npz
    from reachjax.systems import system_to_dict

    meta = {"system": system_to_dict(brt.system), "margin": brt.margin, "margin_detail": brt.margin_detail,
            "solve_seconds": brt.solve_seconds}
    return atomic_save_npz(Path(path), values=brt.values, times=brt.times, meta=np.asarray(json.dumps(meta)))


def load_pairwise_brt(path) -> PairwiseBRT:
    """Read back ``save_pairwise_brt``'s file."""
    from reachjax.io import load_npz
    from reachjax.normalisation import split_legacy_system_dict
    from reachjax.systems import system_from_dict

    data = load_npz(path, ("values", "times", "meta"), what="pairwise BRT file")
    meta = json.loads(str(data["meta"]))
    system = system_from_dict(split_legacy_system_dict(meta["system"])[0])  # older files: angle_alpha_factor
    return PairwiseBRT(system=system, pair=DubinsPair.of(system), values=data["values"], times=data["times"],
                       margin=float(meta["margin"]), margin_detail=meta["margin_detail"],
                       solve_seconds=float(meta["solve_seconds"]))
