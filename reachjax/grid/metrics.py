"""Metrics of a learned tube against a grid solution (``reachjax.grid.solve``):
volume-weighted IoU, false-safe and false-unsafe fractions, and agreement on states."""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.certificates.results import Certificate, TubeCertificate, Verification
from reachjax.certificates.scenario import clopper_pearson_interval
from reachjax.certificates.volumes import rejection_sample
from reachjax.grid.solve import GroundTruth, check_ground_truth
from reachjax.grid.value import GridInterpolant
from reachjax.systems import System, system_to_dict
from reachjax.types import ArrayLike
from reachjax.util.chunking import chunked_map
from reachjax.util.streams import Stream, stream_key
from reachjax.value.base import Value, as_value, batched_values, chunked_values

__all__ = ["SliceTruth", "TrulyUnsafe", "TubeMetrics", "brt_metrics", "compare", "grid_brt_agreement",
           "grid_values_at", "learned_values_on_grid", "truly_unsafe_fraction", "tube_truth_check"]

#: What the two IoUs of a ``TubeMetrics`` compare, in words, by mode.
IOU_SETS = {"avoid": {"tube_iou": "unsafe tube (BRT, V <= 0)", "complement_iou": "safe set (V > 0)"},
            "reach": {"tube_iou": "reach tube (V <= 0)", "complement_iou": "outside the reach tube (V > 0)"}}


@dataclasses.dataclass(frozen=True)
class TubeMetrics:
    """A learned tube against the grid one on the same points (``brt_metrics``, ``compare``);
    every set is ``{V <= 0}`` and every fraction a volume fraction of the box (``nan`` where a
    denominator is empty).

    Attributes:
        mode: ``"avoid"`` (the BRT is unsafe) or ``"reach"`` (the BRT is the set we want).
        tube_iou: ``|L & G| / |L | G|`` of the learned and grid tubes ``{V <= 0}`` (avoid: the
            unsafe tube; reach: the reach tube); ``iou`` is the same number.
        complement_iou: the IoU of the complements ``{V > 0}`` (avoid: the safe sets, the ones a
            verification certifies; reach: the unreachable sets); ``sets`` names both in words.
        learned_brt_fraction, grid_brt_fraction: the tubes' volumes.
        volume_error: ``learned_brt_fraction - grid_brt_fraction``.
        false_safe_fraction_of_box: volume the learned tube wrongly calls safe. Avoid: grid-unsafe
            (``G``) states outside ``L``; reach: states in ``L`` (claimed reachable) outside ``G``.
        false_safe_fraction_of_grid_brt: the same volume over ``|G|`` (avoid: the share of the
            true unsafe set the learned tube misses).
        false_safe_fraction_of_learned_safe_set: the same volume over the set the learned tube
            certifies (avoid: ``not L``; reach: ``L``), the rate a scenario verification of
            ``{V >= 0}`` / ``{V <= 0}`` estimates.
        conservative_fraction_of_box: the opposite error (learned unsafe / unreachable though the
            grid says safe / reachable).
        num_points: points compared.
        resolution: the grid's points per axis (``compare``; None from ``brt_metrics``).
    """

    mode: str
    tube_iou: float
    complement_iou: float
    learned_brt_fraction: float
    grid_brt_fraction: float
    volume_error: float
    false_safe_fraction_of_box: float
    false_safe_fraction_of_grid_brt: float
    false_safe_fraction_of_learned_safe_set: float
    conservative_fraction_of_box: float
    num_points: int
    resolution: tuple[int, ...] | None = None

    @property
    def iou(self) -> float:
        """``tube_iou`` (the tubes ``{V <= 0}``)."""
        return self.tube_iou

    @property
    def sets(self) -> dict[str, str]:
        """What ``tube_iou`` and ``complement_iou`` compare, in words."""
        return dict(IOU_SETS[self.mode])

    def to_json(self) -> dict:
        """The metrics as a JSON-able dict (``iou`` and ``sets`` included; ``resolution`` when set)."""
        out = {"mode": self.mode, "iou": self.iou, "tube_iou": self.tube_iou, "complement_iou": self.complement_iou,
               "sets": self.sets}
        out.update({f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                    if f.name not in out and f.name != "resolution"})
        if self.resolution is not None:
            out["resolution"] = list(self.resolution)
        return out



def _interpolant_at_horizon(gt: GroundTruth):
    """``(interpolant, values)``: the grid tube at ``t = 0`` (the target) and ``t = T`` as a
    ``GridInterpolant`` over those two times."""
    system = gt.system
    target = jax.vmap(system.target)(jnp.asarray(gt.states.reshape(-1, system.state_dim), jnp.float32))
    values = jnp.asarray(np.stack([np.asarray(target).reshape(gt.shape), gt.values]), jnp.float32)
    return GridInterpolant.for_system(system, gt.shape, [0.0, system.t_max]), values


def grid_values_at(gt: GroundTruth, states: ArrayLike) -> np.ndarray:
    """The grid value ``V(x, T)`` interpolated multilinearly at ``(m, d)`` states: ``(m,)`` float32."""
    system = gt.system
    states = np.asarray(states, np.float32).reshape(-1, system.state_dim)
    if not len(states):
        return np.zeros((0,), np.float32)
    interpolant, values = _interpolant_at_horizon(gt)
    t_top = np.float32(system.t_max)
    return np.asarray(jax.jit(jax.vmap(lambda x: interpolant(values, t_top, x)))(jnp.asarray(states)))


@dataclasses.dataclass(frozen=True)
class TrulyUnsafe:
    """How many of ``n`` states the grid game calls unsafe (avoid: in the grid BRT, grid value
    ``V(x, T) <= 0`` interpolated, i.e. the grid's optimal disturbance wins against every
    control; reach: outside the grid's reach tube, ``V >= 0``).

    Attributes:
        count: states the grid calls unsafe; n: states checked.
        fraction: ``count / n``.
        lower, upper: two-sided Clopper-Pearson interval of the fraction at ``confidence``.
        confidence: the interval's confidence level.
    """

    count: int
    n: int
    fraction: float
    lower: float
    upper: float
    confidence: float

    def as_dict(self) -> dict:
        """The fields by name (JSON-ready)."""
        return dataclasses.asdict(self)


def truly_unsafe_fraction(gt: GroundTruth, states: ArrayLike, *, confidence: float = 0.95) -> TrulyUnsafe:
    """The fraction of ``states`` that the grid game's truth calls unsafe, with its exact interval.

    Args:
        gt: the grid solution of the game at ``T = gt.system.t_max`` (``solve_ground_truth``).
        states: ``(m, state_dim)`` states, e.g. uniform draws of a certified set; ``m >= 1``.
        confidence: of the two-sided Clopper-Pearson interval, in ``(0, 1)``.

    Returns a ``TrulyUnsafe``: applied to i.i.d. uniform states of a set, its ``fraction``
    estimates the share of that set's volume inside the grid BRT (avoid) or outside the grid
    reach tube (reach), and ``[lower, upper]`` covers that share with probability ``confidence``.
    """
    states = np.asarray(states, np.float32)
    if states.ndim != 2 or states.shape[1] != gt.system.state_dim or len(states) < 1:
        raise ValueError(f"states must be an (m, {gt.system.state_dim}) array with m >= 1; got shape {states.shape}")
    if not np.all(np.isfinite(states)):
        raise ValueError("states must be finite")
    sign = gt.system.mode.sign
    count = int(np.sum(sign * grid_values_at(gt, states) <= 0))
    low, high = clopper_pearson_interval(count, len(states), confidence)
    return TrulyUnsafe(count, len(states), count / len(states), float(low), float(high), float(confidence))


def grid_brt_agreement(gt: GroundTruth, states: ArrayLike) -> dict:
    """Where states the learned tube got wrong lie in the grid tube (avoid: its BRT ``V <= 0``).

    Each ``(m, d)`` state counts as ``in_grid_brt`` when the grid value interpolated at ``T``
    is ``<= 0`` (reach: ``>= 0``, outside the grid's reach set) and ``within_one_cell`` when
    some point of ``x + {-1, 0, 1}^d h`` (``h`` the grid spacing) is: the grid's resolution.

    Returns dict: ``counterexamples``, ``in_grid_brt``, ``within_one_cell``, ``grid_values``.
    """
    system = gt.system
    interpolant, values = _interpolant_at_horizon(gt)
    offsets = np.array(list(itertools.product((-1, 0, 1), repeat=system.state_dim)), np.float32)
    spacing = np.asarray(interpolant.spacing, np.float32)
    t_top, sign = np.float32(system.t_max), system.mode.sign
    at = jax.jit(jax.vmap(lambda x: interpolant(values, t_top, x)))
    states = np.asarray(states, np.float32).reshape(-1, system.state_dim)
    if not len(states):
        return {"counterexamples": 0, "in_grid_brt": 0, "within_one_cell": 0, "grid_values": []}
    own = np.asarray(at(jnp.asarray(states)))
    around = np.asarray(at(jnp.asarray((states[:, None, :] + offsets * spacing).reshape(-1, system.state_dim))))
    nearest = (sign * around).reshape(len(states), -1).min(axis=1)
    return {"counterexamples": len(states), "in_grid_brt": int(np.sum(sign * own <= 0)),
            "within_one_cell": int(np.sum(nearest <= 0)), "grid_values": own.tolist()}


def _ratio(num: float, den: float) -> float:
    return float(num / den) if den > 0 else float("nan")


def brt_metrics(learned_values: ArrayLike, gt_values: ArrayLike, mode: str, *,
                weights: ArrayLike | None = None) -> TubeMetrics:
    """Compare a learned tube with the grid one on the same points; all sets are ``{V <= 0}``.

    Args:
        learned_values, gt_values: values at the same points (any equal shapes).
        mode: ``"avoid"`` (the BRT is unsafe) or ``"reach"`` (the BRT is the set we want).
        weights: optional volume weight of each point (default uniform); normalised to sum 1.

    Returns the ``TubeMetrics`` (``resolution`` None).
    """
    if mode not in ("avoid", "reach"):
        raise ValueError(f"mode must be 'avoid' or 'reach'; got {mode!r}")
    learned = np.asarray(learned_values)
    grid = np.asarray(gt_values)
    if learned.shape != grid.shape:
        raise ValueError(f"learned values {learned.shape} and ground truth {grid.shape} differ in shape")
    if np.isnan(learned).any() or np.isnan(grid).any():
        raise ValueError("values hold NaN")
    w = np.ones(grid.shape) if weights is None else np.broadcast_to(np.asarray(weights, np.float64), grid.shape)
    if np.any(w < 0) or not w.sum() > 0:
        raise ValueError("weights must be non-negative with a positive sum")
    w = w / w.sum()
    in_l, in_g = learned <= 0, grid <= 0
    vol = lambda mask: float(np.sum(w[mask]))
    inter, union = vol(in_l & in_g), vol(in_l | in_g)
    lf, gf = vol(in_l), vol(in_g)
    if mode == "avoid":
        false_safe, conservative, certified = vol(in_g & ~in_l), vol(in_l & ~in_g), 1.0 - lf
    else:
        false_safe, conservative, certified = vol(in_l & ~in_g), vol(in_g & ~in_l), lf
    tube_iou = _ratio(inter, union)
    complement_iou = _ratio(vol(~in_l & ~in_g), vol(~in_l | ~in_g))
    return TubeMetrics(
        mode=mode, tube_iou=tube_iou, complement_iou=complement_iou, learned_brt_fraction=lf, grid_brt_fraction=gf,
        volume_error=lf - gf, false_safe_fraction_of_box=false_safe,
        false_safe_fraction_of_grid_brt=_ratio(false_safe, gf),
        false_safe_fraction_of_learned_safe_set=_ratio(false_safe, certified),
        conservative_fraction_of_box=conservative, num_points=int(grid.size))


def _check_compatible(model_system: System, gt_system: System):
    """The model must describe the solved problem (its normalisation is the model's own business)."""
    ours, theirs = system_to_dict(model_system), system_to_dict(gt_system)
    if ours != theirs:
        diff = {k: (ours.get(k), theirs.get(k)) for k in ours.keys() | theirs.keys() if ours.get(k) != theirs.get(k)}
        raise ValueError(f"model system differs from the ground truth's (model, grid): {diff}")


def learned_values_on_grid(value: Value, gt: GroundTruth, *, chunk_size: int = 65536) -> np.ndarray:
    """``V(x, T)`` of ``value`` at the ground-truth grid states, float32, in fixed-size chunks."""
    flat = np.asarray(gt.states, dtype=np.float32).reshape(-1, gt.system.state_dim)
    chunk_size = max(1, min(int(chunk_size), flat.shape[0]))
    fn = jax.jit(lambda v, x: batched_values(v, jnp.float32(gt.system.t_max), x))
    out = chunked_map(lambda block: fn(value, jnp.asarray(block)), flat, chunk_size)
    return out.reshape(gt.shape)


def compare(value: Value, gt: GroundTruth, *, chunk_size: int = 65536, source: object = "ground truth") -> TubeMetrics:
    """``brt_metrics`` of the tube of ``value`` at ``t = T`` against the grid (volume-weighted);
    a grid that is not its system's test-box lattice, or non-finite values, are refused
    (``check_ground_truth``, naming ``source``)."""
    value = as_value(value)
    _check_compatible(value.system, gt.system)
    check_ground_truth(gt, source)
    learned = learned_values_on_grid(value, gt, chunk_size=chunk_size)
    if not np.all(np.isfinite(learned)):
        raise FloatingPointError("learned values on the grid are not finite")
    metrics = brt_metrics(learned, gt.values, gt.system.mode, weights=gt.weights)
    return dataclasses.replace(metrics, resolution=tuple(int(n) for n in gt.shape))


@dataclasses.dataclass(frozen=True)
class SliceTruth:
    """How much of one certified slice the grid tube calls unsafe (``tube_truth_check``).

    Attributes:
        time: the slice's time-to-go (s).
        level: the certified level; ``epsilon`` the bound the certificate claims there.
        states: uniform states of the certified slice checked; ``unsafe`` how many of them the grid
            tube puts outside its safe set (grid value below 0 for avoid, interpolated).
        fraction: ``unsafe / states``; ``low``, ``high`` its exact two-sided interval at ``confidence``.
        within: ``low <= epsilon``: the claim is not refuted by the grid at that confidence.
    """

    time: float
    level: float
    epsilon: float
    states: int
    unsafe: int
    fraction: float
    low: float
    high: float
    confidence: float
    within: bool

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def _claims(result: Verification, times: ArrayLike | None) -> list[tuple[float, Certificate]]:
    tube = result.tube
    if not isinstance(tube, TubeCertificate):
        raise ValueError("result must be a whole-tube verification (rj.verify(..., times=...)); its tube is None")
    if tube.form == "per_slice":
        return [(s.time, s.certificate) for s in tube.slices if s.certificate.certified]
    if times is None:
        raise ValueError("a pooled tube certificate needs the times to check (times=[t1, t2, ...] in seconds)")
    return [(float(t), result.certificate) for t in np.atleast_1d(times)] if result.certificate.certified else []


def tube_truth_check(set_value: Value, grid_tube: Value, result: Verification, *, num: int = 20_000,
                     seed: int = 0, times: ArrayLike | None = None, confidence: float = 0.95,
                     max_draws: int = 10_000_000) -> tuple[SliceTruth, ...]:
    """The grid-unsafe fraction of every certified slice of a whole-tube ``verify`` result.

    Per slice: ``num`` states uniform in the certified set ``S_level`` of ``set_value`` at the
    slice's time-to-go (rejection from the test box, stream ``Stream.TUBE_CHECK``, sub: the slice),
    each counted unsafe where ``grid_tube`` (``tube_value_function``, solved at that time) puts it
    outside its safe set. Every truly unsafe state violates under any policy, so a valid slice
    certificate keeps this fraction at most its ``epsilon`` up to the sampling interval.

    Args:
        set_value: the value function the certified sets come from.
        grid_tube: the grid tube as a value function (``rj.grid.tube_value_function``).
        result: a ``verify(..., times=...)`` result: per slice, every certified slice is checked;
            pooled, the certified level at each of ``times`` (the pooled claim is an average over
            time-to-go, so a single slice may exceed its ``epsilon``).
        num: states per slice (>= 1).

    Returns:
        one ``SliceTruth`` per checked slice, in time order (none when nothing is certified).
    """
    set_value, grid_tube = as_value(set_value, "set_value"), as_value(grid_tube, "grid_tube")
    if not (isinstance(num, int) and num >= 1):
        raise ValueError(f"num must be a positive integer (states per slice); got {num!r}")
    system, mode = set_value.system, set_value.system.mode
    out = []
    for i, (t, cert) in enumerate(_claims(result, times)):
        assert cert.level is not None and cert.epsilon is not None  # certified
        key = stream_key(seed, Stream.TUBE_CHECK, i)

        def draw(j, size, key=key):
            return np.asarray(system.sample_test_box(jax.random.fold_in(key, j), size))

        got = rejection_sample(draw, lambda x, t=t: chunked_values(set_value, t, x), cert.level, mode, num,
                               max_draws=max_draws, batch=65536)
        unsafe = int(np.sum(~mode.in_safe_set(chunked_values(grid_tube, t, got.states), 0.0)))
        low, high = clopper_pearson_interval(unsafe, num, confidence)
        out.append(SliceTruth(t, float(cert.level), float(cert.epsilon), num, unsafe, unsafe / num, float(low),
                              float(high), confidence, bool(low <= cert.epsilon)))
    return tuple(out)
