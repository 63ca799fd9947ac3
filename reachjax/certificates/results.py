"""Typed results of the certificate pipeline, whose JSON is the ``results.json`` format.

``Volume`` (a fraction of the test box with its exact interval), ``Certificate`` (one
procedure's claim about one set), ``IterativeBaseline`` (the ICRA 2023 method),
``LearnedSet`` (the scenario bound of ``S_0`` itself), ``SettingsRecord`` (the settings a
verification ran with) and ``Verification`` (everything ``verify`` returns). Each is a
frozen dataclass with ``to_json`` / ``from_json``; ``Verification.to_json`` adds
``schema_version`` (``SCHEMA_VERSION``), and ``Verification.from_json`` also reads files of
schema 1 (the dict layout before it) and refuses any other version by name. numpy only.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from reachjax.certificates.scenario import certificate_summary, clopper_pearson_interval
from reachjax.modes import Mode

__all__ = ["ROLLOUT_KEYS", "SCHEMA_VERSION", "TUBE_FORMS", "Certificate", "FieldError", "IterativeBaseline",
           "LearnedSet", "SettingsRecord", "SweepRow", "TubeCertificate", "TubeSlice", "Verification", "Volume"]

#: Version of the ``results.json`` layout written now (docs/results-schema.md).
SCHEMA_VERSION = 2
#: Versions ``Verification.from_json`` reads.
READABLE_SCHEMAS = (1, 2)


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
    def from_json(cls, data: Mapping, path: str = "volume") -> Volume:
        """Checked: fractions in [0, 1] with ``low <= estimate <= high``, ``0 <= count <= total``
        and ``estimate == count / total`` (a ``FieldError`` naming the field otherwise)."""
        keys = ("estimate", "low", "high", "count", "total", "confidence")
        obj = _Obj(data, path, set(keys), required=keys)
        estimate, low, high = (obj.num(k, 0.0, 1.0) for k in ("estimate", "low", "high"))
        total = obj.count("total")
        count = obj.count("count", hi=total)
        confidence = obj.num("confidence", 0.0, 1.0, strict_lo=True, strict_hi=True)
        _check_order(obj, low, estimate, high, "low, estimate, high")
        if total and abs(estimate - count / total) > 1e-9:
            raise FieldError(f"field {path}.estimate is {estimate!r}, not count / total = {count}/{total}")
        return cls(estimate, low, high, count, total, confidence)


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
    def from_json(cls, data: Mapping, path: str = "certificate", schema: int | None = None) -> Certificate:
        """Checked field by field (``FieldError`` naming the field); ``schema`` 1 reads the
        earlier layout (``volume`` a float beside ``volume_interval``), None tells by the layout."""
        if schema is None:
            schema = 1 if isinstance(data, Mapping) and ("volume_interval" in data
                                                         or not isinstance(data.get("volume"), Mapping)) else 2
        if schema == 1:
            return _certificate_v1(data, path)
        required = ("method", "certified", "level", "k", "n", "epsilon", "beta", "volume", "valid")
        obj = _Obj(data, path, {f.name for f in dataclasses.fields(cls)}, required=required)
        volume = Volume.from_json(data["volume"], obj.child("volume"))
        return _checked_certificate(obj, obj.text("method"), obj.flag("certified"), volume, obj.flag("valid"),
                                    obj.mapping("details", default={}), obj.text("note", null=True, default=None))


def _checked_certificate(obj: _Obj, method: str, certified: bool, volume: Volume, valid: bool, details: dict,
                         note: str | None) -> Certificate:
    level = obj.num("level", null=True, default=None)
    n = obj.count("n", null=True, default=None)
    k = obj.count("k", null=True, default=None)
    _check_kn(obj, k, n)
    epsilon = obj.num("epsilon", 0.0, 1.0, null=True, default=None)
    beta = obj.num("beta", 0.0, 1.0, strict_lo=True, strict_hi=True)
    if certified and None in (level, k, n, epsilon):
        raise FieldError(f"field {obj.path} is certified but lacks its level, k, n or epsilon")
    if not certified and level is not None:
        raise FieldError(f"field {obj.child('level')} is {level!r} on a certificate that certifies nothing; "
                         "expected null")
    return Certificate(method, certified, level, k, n, epsilon, beta, volume, valid,
                       obj.num("epsilon_level", 0.0, 1.0, null=True, default=None),
                       obj.num("margin", -1.0, 1.0, null=True, default=None), details, note)


_V1_CORE = {"level", "k", "n", "epsilon", "beta", "volume", "method", "certified", "volume_interval", "margin",
            "epsilon_level", "note"}


def _certificate_v1(data: Mapping, path: str) -> Certificate:
    """Schema 1's layout; its per-level pick (a diagnostic, ``valid=False``) had no
    ``certified`` key and holds at its level when it has one; every other one needs it."""
    if not isinstance(data, Mapping):
        raise FieldError(f"field {path} is {_show(data)}; expected a JSON object")
    per_level = path == "per_level_selection" and "certified" not in data
    obj = _Obj(data, path, set(data), required=("method", "beta") if per_level else ("method", "certified", "beta"))
    certified = data.get("level") is not None if per_level else obj.flag("certified")
    if "volume_interval" in data and data["volume_interval"] is not None:
        volume = Volume.from_json(data["volume_interval"], obj.child("volume_interval"))
        if obj.num("volume", 0.0, 1.0, null=True, default=None) not in (None, volume.estimate):
            raise FieldError(f"field {obj.child('volume')} differs from {obj.child('volume_interval')}.estimate")
    else:
        fraction = obj.num("volume", 0.0, 1.0, null=True, default=None) or 0.0
        volume = Volume(fraction, fraction, fraction, 0, 0)
    method = obj.text("method")
    valid = "not valid" not in method
    if not certified:  # schema 1 kept the level of a failed certificate; nothing is claimed there
        obj = _Obj({k: v for k, v in data.items() if k != "level"}, path, set(data))
    details = {k: v for k, v in data.items() if k not in _V1_CORE}
    return _checked_certificate(obj, method.split(" (")[0] if not valid else method, certified, volume, valid,
                                details, obj.text("note", null=True, default=None))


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
    def from_json(cls, data: Mapping, path: str = "baseline", schema: int = 2) -> IterativeBaseline:
        """Checked field by field (``FieldError`` naming the field); ``schema`` 1 holds the
        volume as a float beside ``volume_interval``."""
        allowed = {f.name for f in dataclasses.fields(cls)} | ({"volume_interval"} if schema == 1 else set())
        obj = _Obj(data, path, allowed, required=("level", "rounds", "final_round_clean", "k_per_round", "n",
                                                  "beta", "beta_union"))
        volume, where = data.get("volume"), obj.child("volume")
        if schema == 1:  # a float and a volume_interval
            obj.num("volume", 0.0, 1.0, null=True, default=None)
            volume, where = data.get("volume_interval"), obj.child("volume_interval")
        rounds = obj.count("rounds")
        per_round = [_Obj({"k": k}, f"{obj.child('k_per_round')}[{i}]", {"k"}).count("k")
                     for i, k in enumerate(obj.items("k_per_round"))]
        clean = obj.flag("final_round_clean")
        epsilon = obj.num("epsilon", 0.0, 1.0, null=True, default=None)
        if epsilon is not None and not clean:
            raise FieldError(f"field {obj.child('epsilon')} is {epsilon!r} without a clean final round; expected null")
        return cls(obj.num("level"), rounds, clean, tuple(per_round), obj.count("n"), epsilon,
                   obj.num("beta", 0.0, 1.0, strict_lo=True, strict_hi=True),
                   obj.num("beta_union", 0.0, 1.0, strict_lo=True, strict_hi=True),
                   None if volume is None else Volume.from_json(volume, where), obj.text("note", default=""),
                   obj.text("method", default=cls.method))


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
    def from_json(cls, data: Any, samples_from_box_rollouts: int = 0, path: str = "learned_set") -> LearnedSet:
        """Checked field by field (``FieldError`` naming the field)."""
        allowed = {f.name for f in dataclasses.fields(cls)} | {"level", "conformal"}
        obj = _Obj(data, path, allowed, required=("k", "n", "epsilon", "beta"))
        n = obj.count("n", 1)
        k = obj.count("k", hi=n)
        obj.num("level", 0.0, 0.0, default=0.0)
        obj.mapping("conformal", default={})
        return cls(k, n, obj.num("epsilon", 0.0, 1.0), obj.num("beta", 0.0, 1.0, strict_lo=True, strict_hi=True),
                   obj.count("nonfinite", hi=k, default=0),
                   obj.count("samples_from_box_rollouts", hi=n, default=samples_from_box_rollouts))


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
    def from_json(cls, data: Mapping, path: str = "sweep[0]") -> SweepRow:
        """Checked field by field (``FieldError`` naming the field)."""
        obj = _Obj(data, path, {f.name for f in dataclasses.fields(cls)},
                   required=("level", "k", "n", "epsilon", "volume"))
        n = obj.count("n")
        k = obj.count("k", hi=n)
        low, volume, high = (obj.num("volume_low", 0.0, 1.0, null=True, default=None), obj.num("volume", 0.0, 1.0),
                             obj.num("volume_high", 0.0, 1.0, null=True, default=None))
        _check_order(obj, low, volume, high, "volume_low, volume, volume_high")
        return cls(obj.num("level"), k, n, obj.num("epsilon", 0.0, 1.0), volume, low, high)


#: The two forms of a whole-tube certificate (``TubeCertificate.form``).
TUBE_FORMS = ("pooled", "per_slice")


@dataclasses.dataclass(frozen=True)
class TubeSlice:
    """One time-to-go slice of a per-slice tube certificate.

    Attributes:
        time: the slice's time-to-go ``t_i`` (s), a multiple of ``dt``.
        certificate: the slice's certificate of ``S_level`` of ``V(t_i, .)`` at ``beta / m``.
        learned_volume: the volume of the learned slice ``S_0`` of ``V(t_i, .)``.
        learned_k, learned_n: violations among the ``n`` rollouts from the learned slice.
    """

    time: float
    certificate: Certificate
    learned_volume: Volume
    learned_k: int
    learned_n: int

    def to_json(self) -> dict:
        return {"time": self.time, "certificate": self.certificate.to_json(),
                "learned_volume": self.learned_volume.to_json(), "learned_k": self.learned_k,
                "learned_n": self.learned_n}

    @classmethod
    def from_json(cls, data: Mapping, path: str = "tube.slices[0]") -> TubeSlice:
        """Checked field by field (``FieldError`` naming the field)."""
        obj = _Obj(data, path, {f.name for f in dataclasses.fields(cls)},
                   required=tuple(f.name for f in dataclasses.fields(cls)))
        n = obj.count("learned_n")
        return cls(obj.num("time", 0.0, strict_lo=True), Certificate.from_json(data["certificate"],
                                                                               obj.child("certificate"), 2),
                   Volume.from_json(data["learned_volume"], obj.child("learned_volume")),
                   obj.count("learned_k", hi=n), n)


@dataclasses.dataclass(frozen=True)
class TubeCertificate:
    """What a whole-tube ``verify(..., times=...)`` certified (docs/method.md, "Whole-tube certificates").

    Attributes:
        form: ``"pooled"``: one certificate of the tube ``{(t, x): x in S_level of V(t, .)}`` under
            the uniform measure on (Euler-grid time-to-go ``t`` in ``[t_min, t_max]``) x (test
            box), held in ``Verification.certificate``; ``"per_slice"``: one certificate per
            listed time-to-go (``slices``), each at ``beta / m``.
        times: pooled: ``(t_min, t_max)`` after snapping ``t_min`` up to the Euler grid;
            per_slice: ``t_1 < ... < t_m`` (s).
        dt: the Euler step (s); every time-to-go is a multiple of it.
        grid_times: pooled: how many Euler-grid times ``t_min, t_min + dt, ..., t_max`` the
            pairs are drawn from, uniformly; per_slice: ``m``.
        correction: ``"none"`` (pooled: one test) or ``"bonferroni"`` (per slice: ``beta / m``
            each, so all ``m`` claims hold together with confidence ``1 - beta``).
        beta: the family-wise confidence parameter; ``beta_each`` the one each test ran at.
        slices: per_slice: the ``m`` slices in time order; pooled: empty.
    """

    form: str
    times: tuple[float, ...]
    dt: float
    grid_times: int
    correction: str
    beta: float
    beta_each: float
    slices: tuple[TubeSlice, ...] = ()

    def __post_init__(self):
        if self.form not in TUBE_FORMS:
            raise ValueError(f"form must be one of {TUBE_FORMS}; got {self.form!r}")

    @property
    def guarantee(self) -> str:
        """The claim in words, naming the time-to-go range (what ``results.json`` records too)."""
        if self.form == "pooled":
            t_min, t_max = self.times
            return (f"with confidence at least 1 - beta = 1 - {self.beta:g}: of the pairs (t, x) in the certified "
                    f"tube (x in S_level of V(t, .)), t uniform over the {self.grid_times} Euler-grid times-to-go "
                    f"{t_min:g}, {t_min:g} + {self.dt:g}, ..., {t_max:g} s and x uniform in the test box, at most "
                    "a fraction epsilon violates when rolled out for time-to-go t; this bounds the average over "
                    "(t, x), not any single slice")
        times = ", ".join(f"{t:g}" for t in self.times)
        return (f"with confidence at least 1 - beta = 1 - {self.beta:g} for all {len(self.times)} slices together "
                f"(Bonferroni: each at beta / {len(self.times)} = {self.beta_each:g}): for each time-to-go t_i in "
                f"{{{times}}} s, at most a fraction epsilon_i of the certified slice (S_level_i of V(t_i, .)) "
                "violates when rolled out for time-to-go t_i; nothing is claimed between the listed times")

    def to_json(self) -> dict:
        return {"form": self.form, "times": list(self.times), "dt": self.dt, "grid_times": self.grid_times,
                "correction": self.correction, "beta": self.beta, "beta_each": self.beta_each,
                "slices": [s.to_json() for s in self.slices], "guarantee": self.guarantee}

    @classmethod
    def from_json(cls, data: Mapping, path: str = "tube") -> TubeCertificate:
        """Checked field by field (``FieldError`` naming the field)."""
        keys = ("form", "times", "dt", "grid_times", "correction", "beta", "beta_each", "slices", "guarantee")
        obj = _Obj(data, path, set(keys), required=keys[:-1])
        form = obj.text("form")
        if form not in TUBE_FORMS:
            raise FieldError(f"field {obj.child('form')} is {form!r}; expected one of {', '.join(TUBE_FORMS)}")
        times = tuple(_Obj({"t": t}, f"{obj.child('times')}[{i}]", {"t"}).num("t", 0.0, strict_lo=True)
                      for i, t in enumerate(obj.items("times")))
        slices = tuple(TubeSlice.from_json(s, f"{obj.child('slices')}[{i}]")
                       for i, s in enumerate(obj.items("slices")))
        return cls(form, times, obj.num("dt", 0.0, strict_lo=True), obj.count("grid_times", 1),
                   obj.text("correction"), obj.num("beta", 0.0, 1.0, strict_lo=True, strict_hi=True),
                   obj.num("beta_each", 0.0, 1.0, strict_lo=True, strict_hi=True), slices)
#: The entries of a ``SettingsRecord`` that come from the ``RolloutSettings`` (the others are the
#: ``VerifySettings`` fields and whatever else a caller recorded).
ROLLOUT_KEYS = ("dt", "horizon", "chunk_size")


@dataclasses.dataclass(frozen=True, eq=False)
class SettingsRecord(Mapping):
    """The settings a verification ran with, as ``results.json`` records them (``settings``).

    A read-only mapping of the JSON entries: the ``VerifySettings`` fields, the rollout ``dt``
    (seconds), ``horizon`` (the resolved horizon, seconds) and ``chunk_size`` (``ROLLOUT_KEYS``),
    and any other entry, kept as it is (an older file's ``system``, ``checkpoint``, ...; a newer
    reachjax's additions). The properties read the entries every verification records; the
    settings objects come back with ``reachjax.verification.VerifySettings.from_record`` and
    ``reachjax.simulate.RolloutSettings.from_record``. Compares equal to a dict of the same entries.
    """

    entries: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.entries, Mapping) or not all(isinstance(k, str) for k in self.entries):
            raise ValueError(f"settings must be a JSON object with string keys; got {_show(self.entries)}")
        object.__setattr__(self, "entries", dict(self.entries))

    def __getitem__(self, key: str) -> Any:
        return self.entries[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.entries)

    def __len__(self) -> int:
        return len(self.entries)

    def __repr__(self) -> str:
        return f"SettingsRecord({self.entries!r})"

    def _typed(self, key: str, kind: type) -> Any:
        if key not in self.entries:
            raise KeyError(f"this settings record has no {key!r} entry (it holds {sorted(self.entries)})")
        return kind(self.entries[key])

    @property
    def n(self) -> int:
        """Rollouts from ``S_0`` for the sweep."""
        return self._typed("n", int)

    @property
    def epsilon(self) -> float:
        """The target bound on the unsafe fraction."""
        return self._typed("epsilon", float)

    @property
    def beta(self) -> float:
        """The confidence parameter."""
        return self._typed("beta", float)

    @property
    def selection(self) -> str:
        """The final-certificate procedure asked for (``"auto"`` or a ``PROCEDURES`` name)."""
        return self._typed("selection", str)

    @property
    def seed(self) -> int:
        """The base of every random stream."""
        return self._typed("seed", int)

    @property
    def dt(self) -> float:
        """The rollouts' Euler step, seconds."""
        return self._typed("dt", float)

    @property
    def horizon(self) -> float:
        """The rollouts' resolved horizon, seconds."""
        return self._typed("horizon", float)

    def with_entries(self, **entries: Any) -> SettingsRecord:
        """This record with ``entries`` added (or replaced)."""
        return SettingsRecord({**self.entries, **entries})

    def to_json(self) -> dict:
        """The entries as a dict (a deep copy: editing it leaves the record as it was)."""
        return copy.deepcopy(dict(self.entries))

    @classmethod
    def from_json(cls, data: Any, path: str = "settings") -> SettingsRecord:
        """Checked: a JSON object whose recorded ``n``, ``epsilon``, ``beta``, ``dt``, ``horizon``
        have the right type (a ``FieldError`` naming the field); every entry is kept."""
        obj = _Obj(data, path, set(data) if isinstance(data, Mapping) else set())
        for key in ("n", "seed", "chunk_size"):
            obj.count(key, null=True, default=None)
        for key in ("epsilon", "beta"):
            obj.num(key, 0.0, 1.0, strict_lo=True, strict_hi=True, null=True, default=None)
        for key in ("dt", "horizon"):
            obj.num(key, 0.0, strict_lo=True, null=True, default=None)
        obj.text("selection", null=True, default=None)
        return cls(data)


@dataclasses.dataclass(frozen=True, eq=False)
class Verification:
    """What ``verify`` returns; ``to_json`` is the content of ``results.json``.

    Attributes:
        system, mode: the problem certified.
        settings: the verification and rollout settings (a ``SettingsRecord``: the JSON of
            ``VerifySettings`` and ``RolloutSettings`` with any further entries; a mapping given
            here is checked and wrapped).
        learned_volume: volume of ``S_0`` from the uniform samples.
        learned_set: the scenario bound of ``S_0`` (None when ``S_0`` is empty).
        sweep: the per-level sweep (Figs. 1-2).
        certificate: the valid final certificate of ``settings.selection``.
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
        tube: a whole-tube certificate (``verify(..., times=...)``), else None; pooled, the
            top-level fields describe the (t, x) tube; per slice, the largest listed time-to-go.
        samples / counterexamples: in memory only (``samples.npz`` / ``counterexamples.npz``).
    """

    system: str
    mode: Mode
    settings: SettingsRecord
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
    tube: TubeCertificate | None = None
    samples: Mapping[str, np.ndarray] | None = dataclasses.field(default=None, repr=False)
    counterexamples: Any = dataclasses.field(default=None, repr=False)

    def __post_init__(self):
        if not isinstance(self.settings, SettingsRecord):
            object.__setattr__(self, "settings", SettingsRecord.from_json(self.settings))

    @property
    def empty(self) -> bool:
        """Whether the learned set held none of the uniform samples (nothing to certify)."""
        return self.empty_note is not None

    def replace(self, **changes) -> Verification:
        return dataclasses.replace(self, **changes)

    @property
    def disturbance(self) -> Mapping[str, Any]:
        """The disturbance model of the rollouts (``settings["disturbance"]``: ``model``, its settings,
        ``reproducible``); a file that predates the record: the learned ``d*``."""
        return self.settings.get("disturbance") or {"model": "learned", "reproducible": True}

    def guarantee(self) -> str:
        """The certificate in one sentence: the set, ``epsilon`` and ``beta``, the time-to-go range of
        the rollouts and the disturbance model they ran under (docs/method.md §9)."""
        cert = self.certificate
        horizon, dt = self.settings.get("horizon"), self.settings.get("dt")
        span = (f"rollouts of the learned policy from time-to-go {horizon:g} s down to 0 s (Euler steps of {dt:g} s)"
                if horizon is not None and dt is not None else "rollouts of the learned policy")
        under = f"{span}, {disturbance_phrase(self.disturbance)}"
        if not cert.certified or cert.level is None or cert.epsilon is None:
            return f"Not certified (certified volume 0) under {under}."
        return (f"With confidence at least 1 - {cert.beta:g}, the unsafe fraction of the set "
                f"{{{self.mode.set_name(cert.level)}}} (volume {cert.volume.estimate:.4g}) is at most "
                f"{cert.epsilon:.4g} under {under}.")

    def to_json(self) -> dict:
        return {
            "schema_version": SCHEMA_VERSION, "system": self.system, "mode": str(self.mode),
            "settings": self.settings.to_json(), "learned_volume": self.learned_volume.to_json(),
            "learned_set": None if self.learned_set is None else self.learned_set.to_json(),
            "sweep": [row.to_json() for row in self.sweep], "certificate": self.certificate.to_json(),
            "per_level_selection": None if self.per_level_selection is None else self.per_level_selection.to_json(),
            "diagnostics": {name: c.to_json() for name, c in self.diagnostics.items()},
            "baseline": None if self.baseline is None else self.baseline.to_json(),
            "sample_size_curves": dict(self.sample_size_curves),
            "falsification": None if self.falsification is None else dict(self.falsification),
            "provenance": dict(self.provenance), "timings": dict(self.timings), "empty_note": self.empty_note,
            **({} if self.tube is None else {"tube": self.tube.to_json()}),
            "guarantee": self.guarantee(),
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
        except FieldError as err:
            raise ValueError(f"{source} is not a schema-{version} results file: {err}") from None
        except (KeyError, TypeError, ValueError, OverflowError) as err:
            raise ValueError(f"{source} is not a schema-{version} results file ({type(err).__name__}: {err})") from None


_V2_KEYS = ("schema_version", "system", "mode", "settings", "learned_volume", "learned_set", "sweep", "certificate",
            "per_level_selection", "diagnostics", "baseline", "sample_size_curves", "falsification", "provenance",
            "timings", "empty_note", "tube", "guarantee")
_V1_KEYS = ("schema_version", "system", "mode", "settings", "learned_volume", "samples_from_box_rollouts",
            "learned_set", "sweep", "per_level_selection", "certified", "procedures", "iterative_baseline",
            "sample_size_curves", "wall_time_s", "falsification", "empty_set")


def disturbance_phrase(record: Mapping[str, Any]) -> str:
    """How a ``Verification.disturbance`` record reads in the guarantee's sentence."""
    model = record.get("model", "learned")
    reduced = (f" (the system has no disturbance: the requested {record['requested']!r} reduces to the learned d*)"
               if record.get("requested") not in (None, model) else "")
    if model == "sampled":
        return (f"with the disturbance drawn uniformly from its bounds, redrawn every {record.get('hold_steps', 1)} "
                f"Euler step(s) (seed {record.get('seed')}); the confidence is over those draws too")
    if model == "adversarial":
        return (f"with the disturbance searched per state (a signal of {record.get('segments')} pieces, "
                f"{record.get('restarts')} restarts x {record.get('iterations')} gradient steps, seed "
                f"{record.get('seed')}) as well as the learned d*: safe against this search only, a lower bound "
                "on the worst case, not a proof")
    if model == "policy":
        return (f"with the disturbance played by the policy {record.get('callable')} (a user's callable, not "
                "reproducible from this file)")
    return f"with the disturbance played by the learned value's own d*(x, grad V){reduced}"


def _mode(obj: _Obj) -> Mode:
    text = obj.text("mode")
    try:
        return Mode.parse(text)
    except ValueError:
        raise FieldError(f"field mode is {text!r}; expected one of {', '.join(str(m) for m in Mode)}") from None


def _sweep(obj: _Obj) -> tuple[SweepRow, ...]:
    return tuple(SweepRow.from_json(r, f"sweep[{i}]") for i, r in enumerate(obj.items("sweep", default=())))


def _certificates(obj: _Obj, key: str, schema: int) -> dict[str, Certificate]:
    table = obj.mapping(key, null=True, default={}) or {}
    return {str(name): Certificate.from_json(c, f"{key}.{name}", schema) for name, c in table.items()
            if not (schema == 1 and c is None)}


def _timings(obj: _Obj) -> dict[str, float]:
    table = obj.mapping("timings", default={})
    times = _Obj(table, "timings", set(table))
    return {str(k): times.num(k, 0.0) for k in table}


def _from_v2(data: Mapping) -> Verification:
    obj = _Obj(data, "", set(_V2_KEYS), required=("system", "mode", "settings", "learned_volume", "certificate"))
    learned, baseline = data.get("learned_set"), data.get("baseline")
    per_level, tube = data.get("per_level_selection"), data.get("tube")
    return Verification(
        obj.text("system"), _mode(obj), SettingsRecord.from_json(data["settings"]),
        Volume.from_json(data["learned_volume"], "learned_volume"),
        None if learned is None else LearnedSet.from_json(learned), _sweep(obj),
        Certificate.from_json(data["certificate"], "certificate", 2),
        None if per_level is None else Certificate.from_json(per_level, "per_level_selection", 2),
        _certificates(obj, "diagnostics", 2), None if baseline is None else IterativeBaseline.from_json(baseline),
        obj.mapping("sample_size_curves", default={}), obj.mapping("falsification", null=True, default=None),
        obj.mapping("provenance", default={}), _timings(obj), obj.text("empty_note", null=True, default=None),
        None if tube is None else TubeCertificate.from_json(tube))


def _from_v1(data: Mapping) -> Verification:
    """The dict layout of schema 1 (``certified``, ``procedures``, ``iterative_baseline``...)."""
    obj = _Obj(data, "", set(_V1_KEYS), required=("system", "mode", "learned_volume", "certified"))
    settings = obj.mapping("settings", default={})
    versions = settings.pop("versions", None)
    empty = obj.flag("empty_set", default=False)
    learned = obj.mapping("learned_volume")
    box = obj.count("samples_from_box_rollouts", default=0)
    baseline, per_level = data.get("iterative_baseline"), data.get("per_level_selection")
    wall = obj.num("wall_time_s", 0.0, default=None)
    return Verification(
        obj.text("system"), _mode(obj), SettingsRecord.from_json(settings),
        Volume.from_json({k: v for k, v in learned.items() if k != "note"}, "learned_volume"),
        None if empty else LearnedSet.from_json(data.get("learned_set"), box),
        _sweep(obj), Certificate.from_json(data["certified"], "certified", 1),
        None if per_level is None else Certificate.from_json(per_level, "per_level_selection", 1),
        _certificates(obj, "procedures", 1),
        None if baseline is None else IterativeBaseline.from_json(baseline, "iterative_baseline", 1),
        obj.mapping("sample_size_curves", default={}), obj.mapping("falsification", null=True, default=None),
        {"versions": versions} if versions else {}, {} if wall is None else {"wall_time_s": wall},
        learned.get("note") if empty else None)


# Strict reading: every field checked for type and range, the file refused by field otherwise.


class FieldError(ValueError):
    """A field of a results file that does not fit its schema (``path`` names it)."""


_MISSING = object()


class _Obj:
    """One JSON object of a results file at ``path`` (``"certificate.volume"``), with typed,
    range-checked getters; unknown keys and (with ``required``) missing ones are refused."""

    def __init__(self, data, path: str, allowed, required=()):
        if not isinstance(data, Mapping):
            raise FieldError(f"field {path} is {_show(data)}; expected a JSON object")
        self.data, self.path = data, path
        for key in data:
            if key not in allowed:
                raise FieldError(f"field {self._at(key)} is not a key of this schema (expected only "
                                 f"{', '.join(sorted(allowed))})")
        for key in required:
            if key not in data:
                raise FieldError(f"field {self._at(key)} is missing (a required field)")

    def _at(self, key) -> str:
        return f"{self.path}.{key}" if self.path else str(key)

    def _get(self, key, default):
        if key not in self.data:
            if default is _MISSING:
                raise FieldError(f"field {self._at(key)} is missing (a required field)")
            return default, True
        return self.data[key], False

    def _bad(self, key, value, expected) -> FieldError:
        return FieldError(f"field {self._at(key)} is {_show(value)}; expected {expected}")

    def num(self, key, lo=-math.inf, hi=math.inf, *, null=False, default=_MISSING, strict_lo=False,
            strict_hi=False) -> Any:  # None only where null or default allow it
        """A finite JSON number in ``[lo, hi]`` (open ends with ``strict_*``); ``null`` allows None."""
        value, absent = self._get(key, default)
        if absent or (value is None and null):
            return value
        brackets = f"{'(' if strict_lo else '['}{lo}, {hi}{')' if strict_hi else ']'}"
        expected = f"a finite number in {brackets}" + (" or null" if null else "")
        if not _is_number(value) or not math.isfinite(value):
            raise self._bad(key, value, expected)
        if value < lo or value > hi or (strict_lo and value == lo) or (strict_hi and value == hi):
            raise self._bad(key, value, expected)
        return float(value)

    def count(self, key, lo=0, hi=None, *, null=False, default=_MISSING) -> Any:  # None where null allows it
        """A whole JSON number ``>= lo`` (and ``<= hi``); ``null`` allows None."""
        value, absent = self._get(key, default)
        if absent or (value is None and null):
            return value
        expected = f"an integer >= {lo}" + (f" and <= {hi}" if hi is not None else "") + (" or null" if null else "")
        if isinstance(value, np.integer):  # in memory (a result not yet written)
            value = int(value)
        if _is_number(value) and math.isfinite(value) and float(value).is_integer() and abs(value) < 2 ** 53:
            value = int(value)
        if type(value) is not int or value < lo or (hi is not None and value > hi):
            raise self._bad(key, value, expected)
        return value

    def flag(self, key, default=_MISSING) -> Any:  # None only where null or default allow it
        value, absent = self._get(key, default)
        if not absent and not isinstance(value, (bool, np.bool_)):
            raise self._bad(key, value, "true or false")
        return bool(value)

    def text(self, key, *, null=False, default=_MISSING) -> Any:  # None only where null or default allow it
        value, absent = self._get(key, default)
        if absent or (value is None and null):
            return value
        if not isinstance(value, str):
            raise self._bad(key, value, "a string" + (" or null" if null else ""))
        return value

    def mapping(self, key, *, null=False, default=_MISSING) -> Any:  # None only where null or default allow it
        value, absent = self._get(key, default)
        if absent or (value is None and null):
            return None if value is None else dict(value)
        if not isinstance(value, Mapping):
            raise self._bad(key, value, "a JSON object" + (" or null" if null else ""))
        return dict(value)

    def items(self, key, default=_MISSING) -> Any:  # None only where null or default allow it
        value, absent = self._get(key, default)
        if absent:
            return list(value or ())
        if not isinstance(value, list):
            raise self._bad(key, value, "a JSON list")
        return value

    def child(self, key) -> str:
        return self._at(key)


def _is_number(value) -> bool:
    """A real number that is not a bool: JSON's int and float, and numpy's in memory."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _show(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _check_order(obj: _Obj, low: float | None, mid: float | None, high: float | None, what: str) -> None:
    if (low is not None and mid is not None and low > mid) or (mid is not None and high is not None and mid > high):
        raise FieldError(f"field {obj.path}: {what} are {low!r} <= {mid!r} <= {high!r} out of order")


def _check_kn(obj: _Obj, k: int | None, n: int | None) -> None:
    if k is not None and n is not None and k > n:
        raise FieldError(f"field {obj.child('k')} is {k}, more than {obj.child('n')} = {n}; expected k <= n")
