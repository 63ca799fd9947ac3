"""Typed results of the certificate pipeline, whose JSON is the ``results.json`` format.

``Volume`` (a fraction of the test box with its exact interval), ``Certificate`` (one
procedure's claim about one set), ``IterativeBaseline`` (the ICRA 2023 method),
``LearnedSet`` (the scenario bound of ``S_0`` itself) and ``Verification`` (everything
``verify`` returns). Each is a frozen dataclass with ``to_json`` / ``from_json``;
``Verification.to_json`` adds ``schema_version`` (``SCHEMA_VERSION``), and
``Verification.from_json`` also reads files of schema 1 (the dict layout before it) and
refuses any other version by name. numpy only.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from reachjax.certificates.scenario import certificate_summary, clopper_pearson_interval
from reachjax.modes import Mode

__all__ = ["SCHEMA_VERSION", "Certificate", "IterativeBaseline", "LearnedSet", "SweepRow", "Verification",
           "Volume"]

#: Version of the ``results.json`` layout written now (docs/results-schema.md).
SCHEMA_VERSION = 2
#: Versions ``Verification.from_json`` reads.
READABLE_SCHEMAS = (1, 2)


def _float(x) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else float(x)


def _int(x) -> int | None:
    return None if x is None else int(x)


@dataclasses.dataclass(frozen=True)
class Volume:
    """A fraction of the test box estimated from ``total`` uniform samples, ``count`` inside,
    with the exact two-sided Clopper-Pearson interval ``[low, high]`` at ``confidence``.

    The interval is exact for a set fixed before the samples; for a set whose level was
    selected on the same samples it covers only approximately (docs/results.md)."""

    estimate: float
    low: float
    high: float
    count: int
    total: int
    confidence: float = 0.95

    @classmethod
    def of(cls, count: int, total: int, confidence: float = 0.95) -> Volume:
        if total <= 0:
            raise ValueError("a volume needs at least one uniform sample (total >= 1)")
        low, high = clopper_pearson_interval(int(count), int(total), confidence)
        return cls(int(count) / int(total), float(low), float(high), int(count), int(total), float(confidence))

    @classmethod
    def empty(cls, total: int, confidence: float = 0.95) -> Volume:
        """The empty set: volume 0 exactly."""
        return cls(0.0, 0.0, 0.0, 0, int(total), float(confidence))

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: Mapping) -> Volume:
        return cls(float(data["estimate"]), float(data.get("low", data["estimate"])),
                   float(data.get("high", data["estimate"])), int(data.get("count", 0)),
                   int(data.get("total", 0)), float(data.get("confidence", 0.95)))


@dataclasses.dataclass(frozen=True)
class Certificate:
    """One procedure's result for one set ``S_level``.

    Attributes:
        method: the procedure's registry name (``reachjax.certificates.procedures.PROCEDURES``).
        certified: whether the unsafe fraction of ``S_level`` is at most ``epsilon`` with
            confidence ``1 - beta``. ``False`` means nothing is claimed (``level`` None).
        level: the certified level in V units (None when nothing is certified).
        k, n: violations and samples inside ``S_level`` on which the claim rests.
        epsilon: the bound claimed (the target for sequence tests; a level's own epsilon
            for Bonferroni and re-certification).
        beta: the certificate's confidence parameter.
        volume: the certified set's volume (empty when nothing is certified).
        valid: False for the paper's per-level selection, whose epsilon does not hold
            after choosing the level (a diagnostic, never a certificate).
        epsilon_level: the scenario epsilon of the chosen set at its own counts.
        margin: the target ``epsilon`` minus ``epsilon_level`` (how much it passed by).
        details: procedure-specific counts (sets tested, grid size, split sizes...).
        note: why nothing was certified, and what would certify.
    """

    method: str
    certified: bool
    level: float | None
    k: int | None
    n: int | None
    epsilon: float | None
    beta: float
    volume: Volume
    valid: bool = True
    epsilon_level: float | None = None
    margin: float | None = None
    details: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    note: str | None = None

    @classmethod
    def nothing(cls, method: str, beta: float, volume_total: int, *, note: str | None = None,
                epsilon_level: float | None = None, **details) -> Certificate:
        """Nothing certified: no set, volume 0."""
        return cls(method, False, None, None, None, None, float(beta), Volume.empty(volume_total),
                   epsilon_level=epsilon_level, details=details, note=note)

    def to_json(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["volume"] = self.volume.to_json()
        out["details"] = dict(self.details)
        return out

    @classmethod
    def from_json(cls, data: Mapping) -> Certificate:
        if "volume_interval" in data or not isinstance(data.get("volume"), Mapping):  # schema 1
            return _certificate_v1(data)
        return cls(str(data["method"]), bool(data["certified"]), _float(data["level"]), _int(data["k"]),
                   _int(data["n"]), _float(data["epsilon"]), float(data["beta"]), Volume.from_json(data["volume"]),
                   bool(data.get("valid", True)), _float(data.get("epsilon_level")), _float(data.get("margin")),
                   dict(data.get("details") or {}), data.get("note"))


_V1_CORE = {"level", "k", "n", "epsilon", "beta", "volume", "method", "certified", "volume_interval", "margin",
            "epsilon_level", "note"}


def _certificate_v1(data: Mapping) -> Certificate:
    interval = data.get("volume_interval")
    certified = bool(data.get("certified", True))
    volume = (Volume.from_json(interval) if interval else
              Volume(float(data.get("volume") or 0.0), float(data.get("volume") or 0.0),
                     float(data.get("volume") or 0.0), 0, 0))
    method = str(data.get("method", "unknown"))
    valid = "not valid" not in method
    return Certificate(method.split(" (")[0] if not valid else method, certified,
                       _float(data.get("level")) if certified else None, _int(data.get("k")), _int(data.get("n")),
                       _float(data.get("epsilon")), float(data.get("beta", float("nan"))), volume, valid,
                       _float(data.get("epsilon_level")), _float(data.get("margin")),
                       {k: v for k, v in data.items() if k not in _V1_CORE}, data.get("note"))


@dataclasses.dataclass(frozen=True)
class IterativeBaseline:
    """The ICRA 2023 iterative method (``reachjax.certificates.iterative``): rounds of fresh samples, each
    moving the level past the most extreme violator, stopping at a clean round.

    ``epsilon`` holds (at confidence ``1 - beta_union``, a union bound over the rounds) only
    when ``final_round_clean``; otherwise it is None and the final level carries no claim."""

    level: float
    rounds: int
    final_round_clean: bool
    k_per_round: tuple[int, ...]
    n: int
    epsilon: float | None
    beta: float
    beta_union: float
    volume: Volume | None
    note: str
    method: str = "iterative (ICRA 2023)"

    def to_json(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["k_per_round"] = list(self.k_per_round)
        out["volume"] = None if self.volume is None else self.volume.to_json()
        return out

    @classmethod
    def from_json(cls, data: Mapping) -> IterativeBaseline:
        volume = data.get("volume")
        if not isinstance(volume, Mapping):  # schema 1: a float and a volume_interval
            volume = data.get("volume_interval")
        return cls(float(data["level"]), int(data["rounds"]), bool(data["final_round_clean"]),
                   tuple(int(k) for k in data["k_per_round"]), int(data["n"]), _float(data.get("epsilon")),
                   float(data["beta"]), float(data["beta_union"]),
                   None if volume is None else Volume.from_json(volume), str(data.get("note", "")))


@dataclasses.dataclass(frozen=True)
class LearnedSet:
    """The scenario bound of the learned set ``S_0`` itself, from the sweep's ``n`` samples.

    ``nonfinite`` counts the fresh rollouts that turned non-finite (counted as violations);
    ``samples_from_box_rollouts`` how many of the ``n`` came from given uniform rollouts."""

    k: int
    n: int
    epsilon: float
    beta: float
    nonfinite: int = 0
    samples_from_box_rollouts: int = 0

    def to_json(self) -> dict:
        return {**dataclasses.asdict(self), "level": 0.0,
                "conformal": certificate_summary(self.n, self.k, self.beta)}

    @classmethod
    def from_json(cls, data: Mapping, samples_from_box_rollouts: int = 0) -> LearnedSet:
        return cls(int(data["k"]), int(data["n"]), float(data["epsilon"]), float(data["beta"]),
                   int(data.get("nonfinite", 0)), int(data.get("samples_from_box_rollouts",
                                                               samples_from_box_rollouts)))


@dataclasses.dataclass(frozen=True)
class SweepRow:
    """One level of the per-level sweep (paper Figs. 1-2): ``k`` of ``n`` samples inside
    ``S_level`` violate; ``epsilon`` is valid for that level alone."""

    level: float
    k: int
    n: int
    epsilon: float
    volume: float
    volume_low: float | None = None
    volume_high: float | None = None

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data: Mapping) -> SweepRow:
        return cls(float(data["level"]), int(data["k"]), int(data["n"]), float(data["epsilon"]),
                   float(data["volume"]), _float(data.get("volume_low")), _float(data.get("volume_high")))


@dataclasses.dataclass(frozen=True, eq=False)
class Verification:
    """What ``verify`` returns; ``to_json`` is the content of ``results.json``.

    Attributes:
        system, mode: the problem certified.
        settings: the verification and rollout settings (JSON of ``VerifySettings`` and
            ``RolloutSettings``).
        learned_volume: volume of ``S_0`` from the uniform samples.
        learned_set: the scenario bound of ``S_0`` (None when ``S_0`` is empty).
        sweep: the per-level sweep (Figs. 1-2).
        certificate: the valid final certificate of ``settings["selection"]``.
        per_level_selection: the paper's per-level pick (``valid=False``: a diagnostic).
        diagnostics: the other valid procedures' results on the same samples, side by side.
            Diagnostics, not certificates: choosing the best of them after the fact is not
            valid at ``beta`` (use ``selection="best_of"``, which pays ``beta / L`` each).
        baseline: the iterative ICRA 2023 method (None when not run).
        sample_size_curves: Fig. 2 data.
        falsification: the counterexample search's summary (None when not run).
        provenance: package versions, machine, backend, devices, the policy's fingerprint
            and the checkpoint it came from.
        timings: wall seconds.
        empty_note: why nothing could be sampled (an empty learned set), else None.
        samples / counterexamples: in memory only (``samples.npz`` / ``counterexamples.npz``).
    """

    system: str
    mode: Mode
    settings: Mapping[str, Any]
    learned_volume: Volume
    learned_set: LearnedSet | None
    sweep: tuple[SweepRow, ...]
    certificate: Certificate
    per_level_selection: Certificate | None
    diagnostics: Mapping[str, Certificate]
    baseline: IterativeBaseline | None
    sample_size_curves: Mapping[str, Any]
    falsification: Mapping[str, Any] | None
    provenance: Mapping[str, Any]
    timings: Mapping[str, float]
    empty_note: str | None = None
    samples: Mapping[str, np.ndarray] | None = dataclasses.field(default=None, repr=False)
    counterexamples: Any = dataclasses.field(default=None, repr=False)

    @property
    def empty(self) -> bool:
        """Whether the learned set held none of the uniform samples (nothing to certify)."""
        return self.empty_note is not None

    def replace(self, **changes) -> Verification:
        return dataclasses.replace(self, **changes)

    def to_json(self) -> dict:
        return {
            "schema_version": SCHEMA_VERSION, "system": self.system, "mode": str(self.mode),
            "settings": dict(self.settings), "learned_volume": self.learned_volume.to_json(),
            "learned_set": None if self.learned_set is None else self.learned_set.to_json(),
            "sweep": [row.to_json() for row in self.sweep], "certificate": self.certificate.to_json(),
            "per_level_selection": None if self.per_level_selection is None else self.per_level_selection.to_json(),
            "diagnostics": {name: c.to_json() for name, c in self.diagnostics.items()},
            "baseline": None if self.baseline is None else self.baseline.to_json(),
            "sample_size_curves": dict(self.sample_size_curves),
            "falsification": None if self.falsification is None else dict(self.falsification),
            "provenance": dict(self.provenance), "timings": dict(self.timings), "empty_note": self.empty_note,
        }

    @classmethod
    def from_json(cls, data: Mapping, *, source: str = "results") -> Verification:
        """Read ``to_json`` output of schema 2, or a schema 1 file; other versions are refused."""
        if not isinstance(data, Mapping):
            raise ValueError(f"{source}: a results file holds a JSON object; got {type(data).__name__}")
        version = data.get("schema_version", 1)
        if type(version) is not int or version < 1:
            raise ValueError(f"{source} has schema_version {version!r}; expected an integer from 1 to {SCHEMA_VERSION}")
        if version not in READABLE_SCHEMAS:
            raise ValueError(f"{source} has schema_version {version}; this reachjax reads up to {SCHEMA_VERSION}")
        try:
            return (_from_v2 if version == 2 else _from_v1)(data)
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{source} is not a schema-{version} results file ({type(err).__name__}: {err})") from None


def _optional(data, key, parse):
    value = data.get(key)
    return None if value is None else parse(value)


def _from_v2(data: Mapping) -> Verification:
    return Verification(
        str(data["system"]), Mode.parse(data["mode"]), dict(data["settings"]),
        Volume.from_json(data["learned_volume"]), _optional(data, "learned_set", LearnedSet.from_json),
        tuple(SweepRow.from_json(r) for r in data.get("sweep") or ()), Certificate.from_json(data["certificate"]),
        _optional(data, "per_level_selection", Certificate.from_json),
        {name: Certificate.from_json(c) for name, c in (data.get("diagnostics") or {}).items()},
        _optional(data, "baseline", IterativeBaseline.from_json), dict(data.get("sample_size_curves") or {}),
        data.get("falsification"), dict(data.get("provenance") or {}), dict(data.get("timings") or {}),
        data.get("empty_note"))


def _from_v1(data: Mapping) -> Verification:
    """The dict layout of schema 1 (``certified``, ``procedures``, ``iterative_baseline``...)."""
    settings = dict(data.get("settings") or {})
    versions = settings.pop("versions", None)
    empty = bool(data.get("empty_set"))
    learned = data["learned_volume"]
    return Verification(
        str(data["system"]), Mode.parse(data["mode"]), settings, Volume.from_json(learned),
        None if empty else LearnedSet.from_json(data["learned_set"], int(data.get("samples_from_box_rollouts", 0))),
        tuple(SweepRow.from_json(r) for r in data.get("sweep") or ()), Certificate.from_json(data["certified"]),
        _optional(data, "per_level_selection", Certificate.from_json),
        {name: Certificate.from_json(c) for name, c in (data.get("procedures") or {}).items() if c is not None},
        _optional(data, "iterative_baseline", IterativeBaseline.from_json), dict(data.get("sample_size_curves") or {}),
        data.get("falsification"), {"versions": versions} if versions else {},
        {"wall_time_s": float(data["wall_time_s"])} if "wall_time_s" in data else {},
        learned.get("note") if empty else None)
