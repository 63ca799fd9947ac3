"""The paper's method end to end (docs/method.md §7-8): train or load, verify, cost labels, refit,
re-verify, falsify, pairwise proofs (multivehicle) and figures; ``run_study`` returns a
``StudyResult``.

Each step writes its outputs under ``out_dir`` and is skipped on a rerun when its outputs
exist with the same key (the policy's fingerprint, which covers the system's class, fields
and class data and the package version, the settings and the procedures' revision), so an
interrupted study resumes (training and the refit from their orbax checkpoints, labels from
their cache). One seed (``Study.seed``) derives every random stream: the cost labels, the
refit's minibatches, the sweep and volume samples and the falsifier.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import shutil
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from reachjax.certificates.procedures import PROCEDURES_REVISION
from reachjax.certificates.results import Verification
from reachjax.certificates.volumes import paired_volume_difference
from reachjax.search.falsifier import FalsifySettings
from reachjax.simulate.engine import Engine
from reachjax.simulate.rollouts import RolloutSettings
from reachjax.study import steps as study_steps
from reachjax.systems import System, system_identity
from reachjax.training import refit as outlier_adjusted
from reachjax.training.deepreach import preset_settings, train
from reachjax.training.loading import load_value_model
from reachjax.util.files import atomic_write_json, directory_lock, to_json
from reachjax.util.fingerprint import fingerprint
from reachjax.util.limits import check_refit_seeds
from reachjax.util.provenance import machine
from reachjax.util.safe_load import read_json_object
from reachjax.value.base import Value
from reachjax.verification import VerifySettings, verify

_log = logging.getLogger(__name__)

__all__ = ["POLICY_ARTEFACTS", "SliceSpec", "Study", "StudyResult", "run_study", "tree_checksum"]


@dataclasses.dataclass(frozen=True)
class SliceSpec:
    """A 2D slice of the state space for Figs. 4-7: axes ``dims`` over the test box, the other
    coordinates fixed at ``state``."""

    dims: tuple[int, int]
    state: tuple[float, ...]
    resolution: int = 121


@dataclasses.dataclass(frozen=True)
class Study:
    """Everything one study needs (``experiments/<study>.py`` builds these from presets).

    Attributes:
        name: the study's name (output folder, titles).
        system: the problem.
        verify: verification sizes, target and the verification seed.
        retrain: outlier-adjustment sizes and the labels' and refit's seed.
        slice: the figure slice.
        train_preset, train_overrides: the training run when no ``checkpoint`` is given.
        checkpoint: a DeepReach ``.pth`` or reachjax run to start from.
        rollout: Euler step and horizon of every rollout.
        falsify: the counterexample search after each certificate (None: skipped).
        pairwise_resolution: the pair grid of the multivehicle proofs (None: skipped).
        falsifier_labels: refit on the falsifier's counterexamples in place of as many labels.
        refit_seeds: refits of the same labels (``RetrainSettings.refit_seed`` 0, 1, ...), each
            with its adjusted certificate: the spread the sampling-only volume interval leaves
            out. 1: the study's refit alone.
        devices: where the verifications, the cost labels and the falsifier's confirmations run
            (``reachjax.simulate.engine.Engine.on``: None, ``n`` or ``"all"``); results do not depend on it.
    """

    name: str
    system: System
    verify: VerifySettings
    retrain: outlier_adjusted.RetrainSettings
    slice: SliceSpec
    train_preset: str = "quick"
    train_overrides: tuple = ()
    checkpoint: str | None = None
    rollout: RolloutSettings = RolloutSettings()
    falsify: FalsifySettings | None = None
    pairwise_resolution: tuple[int, int, int] | None = None
    falsifier_labels: bool = False
    refit_seeds: int = 1
    devices: int | str | None = None

    def __post_init__(self):
        check_refit_seeds(self.refit_seeds)

    def with_seed(self, seed: int) -> Study:
        """The same study with every random stream derived from ``seed``: the verifications
        (sweep, volume, recertify and iterative samples), the cost labels and the refit's
        minibatches, and the falsifier."""
        falsify = None if self.falsify is None else dataclasses.replace(self.falsify, seed=seed)
        return dataclasses.replace(self, verify=dataclasses.replace(self.verify, seed=seed),
                                   retrain=dataclasses.replace(self.retrain, seed=seed), falsify=falsify)


@dataclasses.dataclass(frozen=True, eq=False)
class StudyResult:
    """What ``run_study`` returns; ``to_json`` is the study's ``results.json``.

    Attributes:
        study: the study's name.
        baseline, adjusted: the verifications of the original and the outlier-adjusted tube,
            each at ``beta / 2`` (the two-tube rule: ``summary()["reported"]`` is the larger).
        adjusted_minus_baseline: the paired volume difference on the same uniform points.
        retrain_history: one row per refit evaluation.
        pairwise_proofs: the multivehicle proofs (None when skipped).
        refit_spread: the adjusted certificate per refit seed with their mean and range
            (``study_steps.refit_spread``; None for one refit seed).
        figures: file names of the figures drawn.
        checksums: SHA-256 of the cost labels and of the refit's parameters (where two
            machines part: labels come from rollouts, the refit from gradient training).
        settings: the study's settings and keys; provenance: the machine.
        step_seconds: wall seconds of each step in this invocation (a cached step takes ~0).
        wall_time_s: the whole invocation.
        step_seconds_total: wall seconds of each step summed over every invocation into the
            same output folder with the same settings (``step_seconds.json``), an interrupted
            invocation's unfinished step included; invocations: how many there were.
        command: the command line that ran it (None when called from Python).

    The falsifier's section of each tube is that tube's ``Verification.falsification`` (None when
    skipped); ``falsification`` gathers both.
    """

    study: str
    baseline: Verification
    adjusted: Verification
    adjusted_minus_baseline: Mapping[str, Any] | None
    retrain_history: list
    pairwise_proofs: Mapping[str, Any] | None
    refit_spread: Mapping[str, Any] | None
    figures: Mapping[str, str]
    checksums: Mapping[str, str]
    settings: Mapping[str, Any]
    provenance: Mapping[str, Any]
    step_seconds: Mapping[str, float]
    wall_time_s: float
    step_seconds_total: Mapping[str, float] = dataclasses.field(default_factory=dict)
    invocations: int = 1
    command: str | None = None

    @property
    def falsification(self) -> dict[str, Any]:
        """The falsifier's section per tube (``{"baseline": ..., "adjusted": ...}``, None where skipped)."""
        return {"baseline": self.baseline.falsification, "adjusted": self.adjusted.falsification}

    def summary(self) -> dict:
        """The headline numbers: both certificates, the difference, the iterative baseline."""
        v = self.settings["verify"]
        base = self.baseline.baseline
        return {"study": self.study, "epsilon": v["epsilon"], "beta": v["beta"], "n": v["n"], "seed": v["seed"],
                "selection": v["selection"], "learned_volume": self.baseline.learned_volume.estimate,
                "baseline": _row(self.baseline), "adjusted": _row(self.adjusted),
                "adjusted_minus_baseline": self.adjusted_minus_baseline,
                "reported": study_steps.two_tube_choice(self.baseline, self.adjusted, self.settings["beta"]),
                "refit": self.settings.get("refit"),
                "iterative_baseline": None if base is None else {
                    "volume": None if base.volume is None else base.volume.estimate, "epsilon": base.epsilon,
                    "rounds": base.rounds, "final_round_clean": base.final_round_clean},
                "adjusted_spread": None if self.refit_spread is None else {
                    k: v for k, v in self.refit_spread.items() if k != "rows"},
                "falsification": self.falsification, "pairwise_proofs": study_steps.proof_summary(
                    self.pairwise_proofs), "checksums": dict(self.checksums), "provenance": dict(self.provenance),
                "step_seconds": dict(self.step_seconds), "wall_time_s": self.wall_time_s,
                "step_seconds_total": dict(self.step_seconds_total), "invocations": self.invocations,
                "command": self.command}

    def to_json(self) -> dict:
        return {"study": self.study, "summary": self.summary(), "baseline": _strip(self.baseline),
                "adjusted": _strip(self.adjusted), "retrain_history": list(self.retrain_history),
                "figures": dict(self.figures), "pairwise_proofs": self.pairwise_proofs,
                "refit_spread": self.refit_spread, "settings": dict(self.settings)}

    @classmethod
    def from_json(cls, data: Mapping, *, source: str = "study results") -> StudyResult:
        """Read what ``to_json`` wrote. The two verifications come back without their sweep and
        sample-size curves (the file leaves them out); checksums, provenance and timings come from
        the summary. A file that still holds the falsifier's sections at the top level (written
        before they moved into each verification) loads too."""
        keys = ("study", "summary", "baseline", "adjusted")
        missing = [k for k in keys if not isinstance(data, Mapping) or k not in data]
        if missing:
            raise ValueError(f"{source} is not a study's results.json: it lacks {missing}")
        summary = data["summary"]
        parts = {part: Verification.from_json(data[part], source=f"{source} ({part})")
                 for part in ("baseline", "adjusted")}
        old = data.get("falsification") or {}  # the layout before: the sections beside the verifications
        for part, result in parts.items():
            if result.falsification is None and old.get(part) is not None:
                parts[part] = result.replace(falsification=old[part])
        return cls(study=str(data["study"]), baseline=parts["baseline"], adjusted=parts["adjusted"],
                   adjusted_minus_baseline=summary.get("adjusted_minus_baseline"),
                   retrain_history=list(data.get("retrain_history") or []),
                   pairwise_proofs=data.get("pairwise_proofs"), refit_spread=data.get("refit_spread"),
                   figures=dict(data.get("figures") or {}), checksums=dict(summary.get("checksums") or {}),
                   settings=dict(data.get("settings") or {}), provenance=dict(summary.get("provenance") or {}),
                   step_seconds=dict(summary.get("step_seconds") or {}),
                   wall_time_s=float(summary.get("wall_time_s", 0.0)),
                   step_seconds_total=dict(summary.get("step_seconds_total") or {}),
                   invocations=int(summary.get("invocations", 1)), command=summary.get("command"))


def _strip(result: Verification) -> dict:
    data = result.to_json()
    return {k: v for k, v in data.items() if k not in ("sweep", "sample_size_curves")}


def _row(result: Verification) -> dict:
    cert = result.certificate
    return {"volume": cert.volume.estimate, "volume_interval": [cert.volume.low, cert.volume.high],
            "level": cert.level, "k": cert.k, "n": cert.n, "method": cert.method,
            "epsilon_reached": cert.epsilon_level, "margin": cert.margin,
            "per_level_volume": 0.0 if result.per_level_selection is None else
            result.per_level_selection.volume.estimate,
            "diagnostics": {name: c.volume.estimate for name, c in result.diagnostics.items()}}


def _spread_row(refit_seed: int, result: Verification, parameters_checksum: str) -> dict:
    """One refit seed's adjusted certificate (a row of ``refit_spread``)."""
    return {"refit_seed": refit_seed, **_row(result), "learned_volume": result.learned_volume.estimate,
            "refit_parameters": parameters_checksum}


def _cached_json(path: Path, key: dict, compute):
    """``compute()`` (a JSON-ready dict) unless ``path`` holds one made with the same ``key``."""
    if path.exists():
        old = json.loads(path.read_text())
        if old.get("study_settings") == to_json(key):
            return old
    result = compute()
    atomic_write_json(path, {**result, "study_settings": to_json(key)})
    return result


def _cached_verification(path: Path, key: dict, compute) -> Verification:
    data = _cached_json(path, key, lambda: compute().to_json())
    return Verification.from_json({k: v for k, v in data.items() if k != "study_settings"}, source=str(path))


def policy_for(study: Study, out: Path, progress: bool) -> Value:
    """The value function whose policy is verified: the given checkpoint, or a training run."""
    if study.checkpoint is not None:
        return load_value_model(study.checkpoint, system=study.system)
    settings = preset_settings(study.system.name, study.system.mode, study.train_preset)
    settings = dataclasses.replace(settings, **dict(study.train_overrides))
    return train(study.system, settings, out / "train", resume=True, progress=progress).value


#: What a study derives from its policy: recomputed when the policy changes.
POLICY_ARTEFACTS = ("labels.npz", "labels.partial.npz", "retrain", "baseline", "adjusted", "refit_spread",
                    "results.json",
                    "figure_data.npz", "fig4_brt_slice.png", "fig5_volumes.png", "pairwise_proofs.json",
                    "pairwise_brt.npz", "fig7_counterexample.png")


def forget_other_policy(out: Path, policy_id: str, checkpoint: str | None) -> None:
    """Remove what ``out`` holds from another policy (saying so) and record this one in
    ``out/policy.json``: a study never mixes the artefacts of two policies."""
    record = out / "policy.json"
    old = json.loads(record.read_text()) if record.is_file() else None
    present = [name for name in POLICY_ARTEFACTS if (out / name).exists()]
    if present and (old is None or old.get("fingerprint") != policy_id):
        _log.info("%s: the policy differs from the one its results came from (%s -> %s); recomputing %s",
                  out, "unknown" if old is None else old.get("checkpoint") or "trained", checkpoint or "trained",
                  ", ".join(present))
        for name in present:
            path = out / name
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    atomic_write_json(record, {"fingerprint": policy_id, "checkpoint": checkpoint})


def run_study(study: Study, out_dir: str | Path, *, progress: bool = True, command: str | None = None) -> StudyResult:
    """Run (or resume) the whole study into ``out_dir``: ``results.json`` and Figs. 1-7.

    ``command``: the command line recorded in the summary (the study scripts pass theirs). A
    second concurrent run into the same ``out_dir`` is refused (``io.directory_lock``)."""
    with directory_lock(out_dir):
        return _Pipeline(study, Path(out_dir), progress, command).run()


def _settings_key(study: Study, system: dict | None = None) -> str:
    """SHA-256 of everything in ``study`` that decides its results (all but ``devices``);
    ``system``: ``system_identity(study.system)`` where the caller has it already."""
    def plain(value):
        return to_json(dataclasses.asdict(value) if dataclasses.is_dataclass(value) and not isinstance(value, type)
                       else value)

    kept = [f.name for f in dataclasses.fields(study) if f.name not in ("system", "devices")]
    identity = system_identity(study.system) if system is None else system
    return fingerprint({"system": identity, **{name: plain(getattr(study, name)) for name in kept}})


class _StepLedger:
    """Wall seconds per step summed over the invocations into one folder (``step_seconds.json``,
    written after every step and when an invocation stops inside one), kept while the study's
    settings stay the same (``key``) and started afresh otherwise."""

    def __init__(self, path: Path, key: str):
        self.path, self.key = path, key
        self.steps: dict[str, float] = {}
        self.invocations = 0
        if path.is_file():
            try:
                stored = read_json_object(path, what="step time ledger")
                if stored.get("key") == key:
                    self.steps = {str(k): float(v) for k, v in dict(stored.get("steps") or {}).items()}
                    self.invocations = int(stored.get("invocations", 0))
            except (ValueError, TypeError) as err:  # a damaged ledger costs the timings only
                _log.warning("step times before this invocation are lost: %s", err)
        self.invocations += 1

    def add(self, name: str, seconds: float) -> None:
        self.steps[name] = round(self.steps.get(name, 0.0) + seconds, 3)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(self.path, {"key": self.key, "invocations": self.invocations, "steps": self.steps})


class _Pipeline:
    """One invocation of a study: its steps, their cache keys and their wall times."""

    def __init__(self, study: Study, out: Path, progress: bool, command: str | None = None):
        self.study, self.out, self.progress, self.command = study, out, progress, command
        self.started = time.time()
        self.seconds: dict[str, float] = {}
        self.system = system_identity(study.system)
        self.ledger = _StepLedger(out / "step_seconds.json", _settings_key(study, self.system))

    @contextlib.contextmanager
    def step(self, name: str) -> Iterator[None]:
        """Time the step ``name``: its wall seconds go to this invocation's ``seconds`` and to the
        ledger, also when the step stops with an exception (an interrupted step's time is kept)."""
        start = time.time()
        try:
            yield
        finally:
            elapsed = time.time() - start
            self.seconds[name] = round(elapsed, 1)
            self.ledger.add(name, elapsed)

    def run(self) -> StudyResult:
        study, out = self.study, self.out
        out.mkdir(parents=True, exist_ok=True)
        self.engine = Engine.on(study.devices)
        with self.step("train"):
            policy = policy_for(study, out, self.progress)
        forget_other_policy(out, policy.fingerprint(), study.checkpoint)
        self.common = {"system": self.system, "verify": dataclasses.asdict(study.verify),
                       "rollout": dataclasses.asdict(study.rollout), "checkpoint": study.checkpoint,
                       "policy": policy.fingerprint(), "procedures_revision": PROCEDURES_REVISION,
                       "train_preset": study.train_preset, "train_overrides": dict(study.train_overrides)}
        with self.step("labels"):
            labels = outlier_adjusted.cost_labels(policy, study.retrain, out / "labels.npz", study.rollout,
                                                  progress=self.progress, engine=self.engine)
        # the two-tube rule (docs/method.md §7): each tube certified at beta / 2, the larger reported
        half = study_steps.half_beta(study.verify)
        with self.step("verify_baseline"):
            baseline = self.verified("baseline", policy, policy, half, study_steps.box_rollouts(study, labels))
        with self.step("falsify_baseline"):
            found = {"baseline": self.falsified("baseline", policy, policy, baseline)}
        with self.step("retrain"):
            refit_labels = study_steps.refit_labels(study, labels, out, found["baseline"])
            refit = outlier_adjusted.retrain(policy, refit_labels, study.retrain, out / "retrain",
                                             progress=self.progress)
        with self.step("verify_adjusted"):  # the iterative method is the baseline's alternative only
            adjusted = self.verified("adjusted", policy, refit.value, dataclasses.replace(half, iterative_rounds=0),
                                     None, {"retrain": dataclasses.asdict(study.retrain),
                                            "falsifier_labels": study.falsifier_labels})
        with self.step("falsify_adjusted"):
            found["adjusted"] = self.falsified("adjusted", policy, refit.value, adjusted)
        with self.step("refit_spread"):
            refit_checksum = tree_checksum(refit.value)
            spread = self.spread(policy, refit_labels, refit_checksum, adjusted)
        with self.step("pairwise_proofs"):
            proofs = self.pairwise(policy, refit.value, baseline, adjusted)
        with self.step("figures"):
            figures = study_steps.study_figures(study, policy, refit.value, baseline, adjusted, out,
                                                found["baseline"])
        return self.finish(policy, refit, refit_checksum, labels, baseline, adjusted, found, proofs, figures, spread)

    def verified(self, name, policy, set_value, settings, box=None, extra=None) -> Verification:
        cache = self.out / name / "rollout_cache"  # an interrupted verification resumes its rollouts

        def compute():
            result = verify(policy, settings, set_value=set_value, rollout_settings=self.study.rollout,
                            progress=self.progress, box_rollouts=box, engine=self.engine, cache_dir=cache)
            shutil.rmtree(cache, ignore_errors=True)
            if result.empty:  # a legitimate outcome (paper: no-go baseline = 0), said, not hidden
                _log.info("%s %s: %s", self.study.name, name, result.empty_note)
            else:
                from reachjax.certificates.files import save_verification
                from reachjax.plotting import draw_figures

                save_verification(result, self.out / name)
                draw_figures(lambda plotting: plotting.verification_figures(result, self.out / name))
            return result

        key = {**self.common, "verify": dataclasses.asdict(settings), "set": name,
               "set_value": set_value.fingerprint(), "samples_and_first_round_from_labels": box is not None,
               **(extra or {})}
        (self.out / name).mkdir(parents=True, exist_ok=True)
        return _cached_verification(self.out / name / "summary.json", key, compute)

    def spread(self, policy, refit_labels, refit_checksum: str, adjusted: Verification):
        """Refit the same labels at ``refit_seed`` 1, 2, ... and certify each adjusted tube as the
        study's own (no falsifier): ``study_steps.refit_spread`` of all of them."""
        study = self.study
        if study.refit_seeds == 1:
            shutil.rmtree(self.out / "refit_spread", ignore_errors=True)
            return None
        rows = [_spread_row(0, adjusted, refit_checksum)]
        settings = dataclasses.replace(study_steps.half_beta(study.verify), iterative_rounds=0)
        for r in range(1, study.refit_seeds):
            retrain = dataclasses.replace(study.retrain, refit_seed=r)
            name = f"refit_spread/refit_seed{r}"
            other = outlier_adjusted.retrain(policy, refit_labels, retrain, self.out / name / "retrain",
                                             progress=self.progress)
            result = self.verified(name, policy, other.value, settings, None,
                                   {"retrain": dataclasses.asdict(retrain), "falsifier_labels": study.falsifier_labels})
            rows.append(_spread_row(r, result, tree_checksum(other.value)))
        return study_steps.refit_spread(rows)

    def falsified(self, name, policy, set_value, result: Verification):
        study = self.study
        if study.falsify is None or result.empty:  # no search now: no earlier search's files either
            for stale in ("counterexamples.npz", "falsification.json"):
                (self.out / name / stale).unlink(missing_ok=True)
            return None
        key = {**self.common, "falsify": dataclasses.asdict(study.falsify), "set": name,
               "set_value": set_value.fingerprint(), "certified_level": result.certificate.level}
        return _cached_json(self.out / name / "falsification.json", key, lambda: study_steps.falsification(
            study, policy, set_value, result, self.out / name, self.engine))

    def pairwise(self, policy, adjusted_value, baseline, adjusted):
        study = self.study
        if study.pairwise_resolution is None:
            return None
        key = {**self.common, "resolution": list(study.pairwise_resolution),
               "falsify": None if study.falsify is None else dataclasses.asdict(study.falsify),
               "levels": [r.certificate.level for r in (baseline, adjusted)]}
        try:
            return _cached_json(self.out / "pairwise_proofs.json", key, lambda: study_steps.pairwise_proofs(
                study, policy, adjusted_value, baseline, adjusted, self.out))
        except ImportError as err:
            _log.warning("pairwise proofs skipped (%s); the other results are saved", err)
            return {"skipped": str(err)}

    def finish(self, policy, refit, refit_checksum, labels, baseline, adjusted, found, proofs, figures,
               spread) -> StudyResult:
        study = self.study
        members = study_steps.certified_members(study, policy, refit.value, baseline, adjusted)
        result = StudyResult(
            study=study.name, baseline=baseline.replace(falsification=_strip_key(found["baseline"])),
            adjusted=adjusted.replace(falsification=_strip_key(found["adjusted"])),
            adjusted_minus_baseline=paired_volume_difference(*members), retrain_history=refit.history,
            pairwise_proofs=proofs, refit_spread=spread, figures=figures or {},
            checksums={"labels": tree_checksum(labels.as_dict()),
                       "refit_parameters": refit_checksum},
            settings={**self.common, "retrain": dataclasses.asdict(study.retrain), "beta": study.verify.beta,
                      "refit": {"selected_step": refit.selected_step, "steps_run": refit.steps_run,
                                "stopped": refit.stopped}}, provenance=machine(),
            step_seconds=dict(self.seconds), wall_time_s=time.time() - self.started,
            step_seconds_total=dict(self.ledger.steps), invocations=self.ledger.invocations, command=self.command)
        atomic_write_json(self.out / "results.json", result.to_json())
        _log.info("%s", "\n".join(study_steps.summary_lines(result.summary())))
        return result


def _strip_key(section):
    return None if section is None else {k: v for k, v in section.items() if k not in ("study_settings", "settings")}


def tree_checksum(tree: Any) -> str:
    """SHA-256 of a pytree's arrays (dtype, shape and bytes, in tree order)."""
    import jax

    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(tree):
        arr = np.ascontiguousarray(np.asarray(leaf))
        digest.update(f"{arr.dtype.str}{arr.shape}".encode())
        digest.update(arr.tobytes())
    return digest.hexdigest()


def summary_table(s: dict) -> str:
    """The study's headline numbers as a text table (what ``run_study`` logs at INFO)."""
    return "\n".join(study_steps.summary_lines(s))
