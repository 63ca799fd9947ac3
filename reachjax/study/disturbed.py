"""A disturbed system against its grid game: train, solve the grid truth, certify under each
disturbance model, check the certified sets against the truth, draw them (``run_disturbed_study``).

The truth check (docs/air3d.md): ``truth_states`` uniform states of each certified set, drawn
on their own stream (``Stream.TRUTH_CHECK``, never among the certificate's samples), and the
fraction of them inside the grid game's BRT (``reachjax.grid.metrics.truly_unsafe_fraction``:
the grid value ``V(x, T) <= 0`` interpolated, i.e. the grid's optimal disturbance wins against
every control), with a Clopper-Pearson interval. Training resumes from its checkpoints and the
grid tube is reused when its key (system, resolution, accuracy, times) matches.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np

from reachjax.certificates.results import Certificate, Verification
from reachjax.grid.metrics import TrulyUnsafe, grid_values_at, truly_unsafe_fraction
from reachjax.grid.solve import GroundTruth, solve_tube
from reachjax.search.adversary import AdversarySettings
from reachjax.simulate.rollouts import RolloutSettings
from reachjax.simulate.sampling import SetSampler
from reachjax.study.pipeline import SliceSpec
from reachjax.systems import System, system_to_dict
from reachjax.training.deepreach import preset_settings, train
from reachjax.training.loading import load_value_model
from reachjax.util.files import atomic_save_npz, atomic_write_json, to_json
from reachjax.util.provenance import machine
from reachjax.util.streams import Stream, stream_key
from reachjax.value.base import Value
from reachjax.verification import TubeTimes, VerifySettings, verify

_log = logging.getLogger(__name__)

__all__ = ["DISTURBANCE_MODELS", "DisturbanceRow", "DisturbedStudy", "DisturbedStudyResult", "GridTruth", "TubeRow",
           "run_disturbed_study"]

#: The disturbance models a study may certify under (``verify(..., disturbance=...)``; "learned" is
#: the value's own ``d*(x, grad V)``, what ``verify`` plays without the argument).
DISTURBANCE_MODELS = ("learned", "sampled", "adversarial")


#: the default figure slice: positions ``(x, y)`` at the centre of the other coordinates
_POSITION_SLICE = SliceSpec(dims=(0, 1), state=(0.0, 0.0, 0.0))
#: the default adversarial search: 4 constant pieces, 2 starts, 8 signed-gradient steps per state
_ADVERSARY = AdversarySettings(segments=4, restarts=2, iterations=8)


#: the disturbed studies' training: the quick preset shortened for two shared CPU cores (a 3x64
#: SIREN, 5,000 points, 200 pretraining + 1,300 curriculum + 100 steps)
DISTURBED_QUICK_TRAIN = (("numpoints", 5000), ("pretrain_iters", 200), ("counter_end", 1300), ("num_steps", 1600),
                         ("num_src_samples", 500), ("hidden_features", 64), ("checkpoint_every", 200))
#: per preset: the certificates' and the per-slice tube certificates' sizes (the tube's at beta / m
#: per slice), the grid game's lattice (points per dim, hj_reachability accuracy), the truth-check
#: states, the tube's fractions of t_max, and the adversarial search's effort
DISTURBED_PRESETS: dict[str, dict[str, Any]] = {
    "smoke": dict(verify=dict(n=300, epsilon=0.1, beta=0.01, volume_samples=4096),
                  tube_verify=dict(n=200, epsilon=0.1, beta=0.01, volume_samples=4096), grid=(21, "low"),
                  truth_states=500, tube_fractions=(0.5, 1.0), adversary=dict(segments=2, restarts=1, iterations=2)),
    "quick": dict(verify=dict(n=3_000, epsilon=1e-2, beta=1e-6, volume_samples=100_000),
                  tube_verify=dict(n=3_000, epsilon=1e-2, beta=1e-6, volume_samples=50_000), grid=(51, "high"),
                  truth_states=20_000, tube_fractions=(0.25, 0.5, 0.75, 1.0),
                  adversary=dict(segments=4, restarts=2, iterations=8)),
}
#: the figure slice of each disturbed study: positions at a fixed heading (rad)
DISTURBED_SLICES = {"air3d": SliceSpec(dims=(0, 1), state=(0.0, 0.0, 2.0)),
                    "dubins3d_wind": SliceSpec(dims=(0, 1), state=(0.0, 0.0, 0.0))}


@dataclasses.dataclass(frozen=True)
class DisturbedStudy:
    """Everything one disturbed-system study needs (``experiments/air3d.py`` builds it from presets).

    Attributes:
        name: the study's name (output folder, titles).
        system: an avoid system of at most 4 state dims with a disturbance.
        verify: the certificates' sizes, target ``epsilon``, ``beta`` and seed.
        disturbances: the disturbance models to certify under, each with its own certificate.
        train_overrides: ``TrainSettings`` fields over ``preset_settings(system.name, "avoid", "quick")``.
        checkpoint: a reachjax run or DeepReach ``.pth`` to certify in place of training.
        grid_resolution, grid_accuracy: the grid game's lattice and ``hj_reachability`` preset.
        truth_states: uniform states of each certified set checked against the grid truth.
        slice: the figure's 2D slice.
        tube_fractions: per-slice tube certificate at ``t_max * f`` for each ``f`` (learned
            disturbance; empty: none); tube_verify: its sizes (None: ``verify``'s).
        rollout: Euler step of every rollout.
        adversary: the adversarial search's effort (its seed is the certificate's).
    """

    name: str
    system: System
    verify: VerifySettings
    disturbances: tuple[str, ...] = ("learned",)
    train_overrides: tuple = ()
    checkpoint: str | None = None
    grid_resolution: int = 51
    grid_accuracy: str = "high"
    truth_states: int = 20_000
    slice: SliceSpec = _POSITION_SLICE
    tube_fractions: tuple[float, ...] = ()
    tube_verify: VerifySettings | None = None
    rollout: RolloutSettings = RolloutSettings(dt=0.005)
    adversary: AdversarySettings = _ADVERSARY

    def __post_init__(self):
        if self.system.mode != "avoid" or not self.system.disturbance_dim:
            raise ValueError(f"system must be an avoid system with a disturbance; got {self.system.name} "
                             f"({self.system.mode}, disturbance_dim {self.system.disturbance_dim})")
        if not self.disturbances or any(d not in DISTURBANCE_MODELS for d in self.disturbances):
            raise ValueError(f"disturbances must be one or more of {DISTURBANCE_MODELS}; got {self.disturbances!r}")
        if not (isinstance(self.truth_states, int) and self.truth_states >= 1):
            raise ValueError(f"truth_states must be a positive integer; got {self.truth_states!r}")
        if any(not 0 < f <= 1 for f in self.tube_fractions) or list(self.tube_fractions) != sorted(
                set(self.tube_fractions)):
            raise ValueError(f"tube_fractions must be increasing fractions in (0, 1]; got {self.tube_fractions!r}")

    @classmethod
    def preset(cls, preset: str, system: str = "air3d", checkpoint: str | None = None,
               disturbances: tuple[str, ...] = ("learned", "adversarial")) -> DisturbedStudy:
        """The study of ``system`` (``"air3d"`` or ``"dubins3d_wind"``) at ``preset`` (``"smoke"``:
        seconds; ``"quick"``: sized for two CPU cores), the values of ``DISTURBED_PRESETS``."""
        from reachjax.systems import make_system
        from reachjax.training.deepreach import SMOKE_TRAIN_OVERRIDES

        if system not in DISTURBED_SLICES:
            raise ValueError(f"unknown disturbed study {system!r}; expected one of {sorted(DISTURBED_SLICES)}")
        if preset not in DISTURBED_PRESETS:
            raise ValueError(f"unknown preset {preset!r} for a disturbed study; expected one of "
                             f"{sorted(DISTURBED_PRESETS)}")
        table = DISTURBED_PRESETS[preset]

        def sizes(key):
            return VerifySettings(**table[key], iterative_rounds=0, sample_size_fractions=(1.0,))

        return cls(
            name=system, system=make_system(system, "avoid"), verify=sizes("verify"), disturbances=disturbances,
            train_overrides=SMOKE_TRAIN_OVERRIDES if preset == "smoke" else DISTURBED_QUICK_TRAIN,
            checkpoint=checkpoint, grid_resolution=table["grid"][0], grid_accuracy=table["grid"][1],
            truth_states=table["truth_states"], slice=DISTURBED_SLICES[system],
            tube_fractions=table["tube_fractions"], tube_verify=sizes("tube_verify"),
            rollout=RolloutSettings.smoke() if preset == "smoke" else RolloutSettings(dt=0.005),
            adversary=AdversarySettings(**table["adversary"]))

    def with_seed(self, seed: int) -> DisturbedStudy:
        """The same study with every certificate and truth-check stream from ``seed``."""
        tube = None if self.tube_verify is None else dataclasses.replace(self.tube_verify, seed=seed)
        return dataclasses.replace(self, verify=dataclasses.replace(self.verify, seed=seed), tube_verify=tube)

    @property
    def tube_times(self) -> tuple[float, ...]:
        """The per-slice certificate's times-to-go (s), on the rollout's Euler grid."""
        dt, t_max = self.rollout.dt, self.system.t_max
        return tuple(round(round(f * t_max / dt) * dt, 12) for f in self.tube_fractions)


@dataclasses.dataclass(frozen=True)
class GridTruth:
    """The grid game's solution: ``resolution`` points per dim, ``accuracy``, the BRT volume
    fraction at ``T`` (trapezoid weights) and the solve's wall seconds."""

    resolution: int
    accuracy: str
    brt_fraction: float
    solve_seconds: float


@dataclasses.dataclass(frozen=True)
class DisturbanceRow:
    """One disturbance model's certificate and its truth check.

    Attributes:
        disturbance: the model (``DISTURBANCE_MODELS``).
        certificate: the final certificate (level, k, n, epsilon, beta, volume).
        learned_volume: volume of the learned set ``{V >= 0}``.
        learned_k, learned_n: violations among the rollouts from the learned set.
        truly_unsafe: the truth check of the certified set (None: nothing certified).
        learned_set_truly_unsafe: the same check of the learned set ``{V >= 0}`` (None: empty).
        seconds: wall seconds of the certificate.
    """

    disturbance: str
    certificate: Certificate
    learned_volume: float
    learned_k: int
    learned_n: int
    truly_unsafe: TrulyUnsafe | None
    learned_set_truly_unsafe: TrulyUnsafe | None
    seconds: float

    def to_json(self) -> dict:
        return {"disturbance": self.disturbance, "certificate": self.certificate.to_json(),
                "learned_volume": self.learned_volume, "learned_k": self.learned_k, "learned_n": self.learned_n,
                "truly_unsafe": None if self.truly_unsafe is None else self.truly_unsafe.as_dict(),
                "learned_set_truly_unsafe": (None if self.learned_set_truly_unsafe is None
                                             else self.learned_set_truly_unsafe.as_dict()),
                "seconds": self.seconds}


@dataclasses.dataclass(frozen=True)
class TubeRow:
    """One time-to-go slice of the per-slice tube certificate beside the grid's safe volume."""

    time: float
    certified: bool
    level: float | None
    certified_volume: float
    learned_volume: float
    grid_safe_fraction: float


@dataclasses.dataclass(frozen=True, eq=False)
class DisturbedStudyResult:
    """What ``run_disturbed_study`` returns; ``to_json`` is the run's ``summary.json``."""

    study: str
    system: dict
    grid: GridTruth
    rows: tuple[DisturbanceRow, ...]
    tube: tuple[TubeRow, ...]
    tube_guarantee: str | None
    figures: dict
    settings: dict
    provenance: dict
    step_seconds: dict

    def to_json(self) -> dict:
        return {"study": self.study, "system": self.system, "grid": dataclasses.asdict(self.grid),
                "rows": [r.to_json() for r in self.rows], "tube": [dataclasses.asdict(t) for t in self.tube],
                "tube_guarantee": self.tube_guarantee, "figures": self.figures, "settings": to_json(self.settings),
                "provenance": self.provenance, "step_seconds": self.step_seconds}


def _policy(study: DisturbedStudy, out: Path, progress: bool) -> Value:
    if study.checkpoint:
        return load_value_model(study.checkpoint, study.system)
    settings = dataclasses.replace(preset_settings(study.system.name, "avoid", "quick"), **dict(study.train_overrides))
    return train(study.system, settings, out / "train", resume=True, progress=progress).value


def _grid_tube(study: DisturbedStudy, out: Path) -> tuple[GroundTruth, np.ndarray, np.ndarray]:
    """``(ground truth at T, times, values (len(times), *shape))``, reused when its key matches."""
    system = study.system
    times = np.asarray(sorted(set(study.tube_times) | {float(system.t_max)}), np.float64)
    key = hashlib.sha256(json.dumps([system_to_dict(system), study.grid_resolution, study.grid_accuracy,
                                     times.tolist()], sort_keys=True).encode()).hexdigest()[:16]
    path = out / f"grid_tube_{key}.npz"
    if path.is_file():
        data = np.load(path)
        states, values, seconds = data["states"], data["values"], float(data["solve_seconds"])
    else:
        started = time.perf_counter()
        states, values = solve_tube(system, study.grid_resolution, times, accuracy=study.grid_accuracy)
        seconds = time.perf_counter() - started
        atomic_save_npz(path, states=states, values=values, times=times, solve_seconds=np.asarray(seconds))
    gt = GroundTruth(states=states, values=values[-1], system=system, accuracy=study.grid_accuracy,
                     solve_seconds=seconds)
    return gt, times, values


def _verify_under(policy: Value, study: DisturbedStudy, disturbance: str, progress: bool, **kwargs) -> Verification:
    """``verify`` with the disturbance model (``learned``: verify's default, the value's own ``d*``)."""
    if disturbance == "adversarial":
        kwargs["disturbance"] = dataclasses.replace(study.adversary, seed=study.verify.seed)
    elif disturbance != "learned":
        kwargs["disturbance"] = disturbance
    return verify(policy, kwargs.pop("settings", study.verify), rollout_settings=study.rollout, progress=progress,
                  **kwargs)


def _truth_check(policy: Value, gt: GroundTruth, level: float, volume: float, study: DisturbedStudy,
                 sub: int) -> TrulyUnsafe:
    """The truth check of ``{V(T, .) >= level}`` (volume about ``volume``): ``truth_states`` uniform
    states of it by rejection, on their own stream."""
    sampler = SetSampler(policy, stream_key(study.verify.seed, Stream.TRUTH_CHECK, sub), study.system.t_max)
    budget = int(study.truth_states / max(volume, 1e-3) * study.verify.max_draw_factor) + sampler.batch
    states, _ = sampler.inside(float(level), study.truth_states, budget)
    return truly_unsafe_fraction(gt, states)


def _row(policy: Value, gt: GroundTruth, study: DisturbedStudy, disturbance: str, sub: int,
         progress: bool) -> DisturbanceRow:
    started = time.time()
    result = _verify_under(policy, study, disturbance, progress)
    seconds = time.time() - started
    cert = result.certificate
    checked = None
    if cert.certified and cert.level is not None:
        checked = _truth_check(policy, gt, cert.level, cert.volume.estimate, study, 2 * sub + 1)
    learned = None
    if result.learned_volume.count:
        learned = _truth_check(policy, gt, 0.0, result.learned_volume.estimate, study, 2 * sub)
    k, n = (0, 0) if result.learned_set is None else (result.learned_set.k, result.learned_set.n)
    return DisturbanceRow(disturbance, cert, result.learned_volume.estimate, k, n, checked, learned, seconds)


def _tube(policy: Value, study: DisturbedStudy, times: np.ndarray, values: np.ndarray, progress: bool
          ) -> tuple[tuple[TubeRow, ...], str | None]:
    if not study.tube_fractions:
        return (), None
    result = verify(policy, study.tube_verify or study.verify, rollout_settings=study.rollout, progress=progress,
                    times=TubeTimes.per_slice(study.tube_times))
    assert result.tube is not None
    weights = GroundTruth(states=np.zeros(0), values=values[-1], system=study.system).weights
    rows = []
    for s in result.tube.slices:
        index = int(np.argmin(np.abs(times - s.time)))
        c = s.certificate
        rows.append(TubeRow(s.time, c.certified, c.level, c.volume.estimate, s.learned_volume.estimate,
                            float(np.sum(weights * (values[index] > 0)))))
    return tuple(rows), result.tube.guarantee


def _figure(policy: Value, gt: GroundTruth, study: DisturbedStudy, rows, tube, out: Path) -> dict:
    from reachjax import plotting

    spec = study.slice
    xs, ys, learned = plotting.value_slice(policy, spec.dims, spec.state, resolution=spec.resolution)
    grid_states = np.tile(np.asarray(spec.state, np.float64), (len(xs) * len(ys), 1))
    gx, gy = np.meshgrid(xs, ys)
    grid_states[:, spec.dims[0]], grid_states[:, spec.dims[1]] = gx.ravel(), gy.ravel()
    truth = grid_values_at(gt, grid_states).reshape(len(ys), len(xs))
    levels = {r.disturbance: (r.certificate.level if r.certificate.certified else None) for r in rows}
    names = study.system.state_names
    fixed = ", ".join(f"{names[i]} = {v:.3g}" for i, v in enumerate(spec.state) if i not in spec.dims)
    path = plotting.draw_figures(lambda p: p.plot_disturbed_certificates(
        xs, ys, learned, truth, levels, out / f"{study.name}_certified_sets.png",
        tube=[dataclasses.asdict(t) for t in tube], labels=(names[spec.dims[0]], names[spec.dims[1]]),
        title=f"{study.name}: certified sets over the grid game's BRT ({fixed})"))
    return {} if path is None else {"certified_sets": Path(path).name}


def run_disturbed_study(study: DisturbedStudy, out_dir, *, progress: bool = True) -> DisturbedStudyResult:
    """Train (or load), solve the grid game, certify under each disturbance model, check each
    certified set against the grid truth, certify the tube per slice, draw, and write
    ``summary.json`` in ``out_dir``; returns the ``DisturbedStudyResult``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    seconds: dict[str, float] = {}

    def timed(name, fn):
        started = time.time()
        value = fn()
        seconds[name] = time.time() - started
        _log.info("%s: %s done in %.0f s", study.name, name, seconds[name])
        return value

    policy = timed("train", lambda: _policy(study, out, progress))
    gt, times, values = timed("grid", lambda: _grid_tube(study, out))
    rows = tuple(timed(f"verify_{d}", lambda d=d, i=i: _row(policy, gt, study, d, i, progress))
                 for i, d in enumerate(study.disturbances))
    tube, guarantee = timed("tube", lambda: _tube(policy, study, times, values, progress))
    figures = timed("figures", lambda: _figure(policy, gt, study, rows, tube, out))
    settings: dict[str, Any] = {**dataclasses.asdict(study), "system": system_to_dict(study.system),
                                "tube_times": list(study.tube_times)}
    result = DisturbedStudyResult(
        study.name, system_to_dict(study.system),
        GridTruth(study.grid_resolution, study.grid_accuracy, gt.brt_fraction, gt.solve_seconds), rows, tube,
        guarantee, figures, settings, machine(), seconds)
    atomic_write_json(out / "summary.json", result.to_json())
    return result
