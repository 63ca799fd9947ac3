"""How a value network sees a system: DeepReach's input normalisation and value scaling.

docs/method.md §1. The network takes ``(t, (x - state_mean) / state_var, 0 ...)`` (``t`` raw,
``extra_inputs`` constant zeros appended) and its raw output ``o`` becomes
``V = o * value_var / value_normto + value_mean`` (``+ b(x)`` instead of ``value_mean`` with
``diff_model``). This belongs to the value model (``ValueModel.normalisation``) and to the
checkpoint that was trained with it (``settings.json`` of a DeepReach file, ``config.json``
of a reachjax run), not to the system: a system is physics only.

``default_normalisation(system)`` gives the scaling a system is trained with when nothing
else is said: the training box is the test box (``state_mean`` its centre, ``state_var`` its
half-width) with angle coordinates at ``0 +- angle_alpha_factor * pi``, and the value scaling
of DeepReach's examples. The shipped systems keep DeepReach's choices (``alpha = 1.2``; the
rockets' ``diff_model`` scaling and extra input); any other system gets ``alpha = 1``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from reachjax.systems import Air3D, Dubins3D, DubinsPair, MultiVehicle, RocketLanding, RocketLandingNoGo, System

__all__ = ["NORMALISATION_FIELDS", "Normalisation", "default_normalisation", "normalisation_from_settings",
           "split_legacy_system_dict"]

#: Names of the ``Normalisation`` fields, as checkpoint settings spell them.
NORMALISATION_FIELDS = ("state_mean", "state_var", "value_mean", "value_var", "value_normto", "diff_model",
                        "extra_inputs", "angle_alpha_factor")


def _positive(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0


@dataclasses.dataclass(frozen=True)
class Normalisation:
    """DeepReach's scaling between a system's states and values and a network's inputs and output.

    Attributes:
        state_mean, state_var: the network input is ``(x - state_mean) / state_var`` (centre and
            half-width of the training box, ``(state_dim,)`` each).
        value_mean, value_var, value_normto: ``V = o * value_var / value_normto + value_mean``.
        diff_model: add ``b(x)`` (``l``, or ``max(l, -g)`` for reach-avoid) instead of ``value_mean``.
        extra_inputs: constant-zero network inputs appended after the state (DeepReach's rocket).
        angle_alpha_factor: the ``alpha`` whose ``alpha * pi`` gave the angle entries of
            ``state_var`` (``None`` when ``state_var`` was given directly); recorded and checked
            against checkpoint settings. Build another with ``default_normalisation(system,
            angle_alpha_factor=...)`` (``dataclasses.replace`` would leave ``state_var`` as it is).
    """

    state_mean: tuple[float, ...]
    state_var: tuple[float, ...]
    value_mean: float = 0.25
    value_var: float = 0.5
    value_normto: float = 0.02
    diff_model: bool = False
    extra_inputs: int = 0
    angle_alpha_factor: float | None = None

    def __post_init__(self):
        mean = tuple(float(v) for v in np.asarray(self.state_mean, np.float64).reshape(-1))
        var = tuple(float(v) for v in np.asarray(self.state_var, np.float64).reshape(-1))
        if len(mean) != len(var) or not mean:
            raise ValueError(f"state_mean and state_var must have one entry per state coordinate; got "
                             f"{len(mean)} and {len(var)}")
        if not all(math.isfinite(v) for v in mean) or not all(_positive(v) for v in var):
            raise ValueError(f"state_mean must be finite and state_var positive and finite; got state_mean={mean}, "
                             f"state_var={var}")
        for name in ("value_var", "value_normto"):
            if not _positive(getattr(self, name)):
                raise ValueError(f"{name} must be a positive finite number; got {getattr(self, name)!r}")
        if not (isinstance(self.value_mean, (int, float)) and math.isfinite(self.value_mean)):
            raise ValueError(f"value_mean must be a finite number; got {self.value_mean!r}")
        if not (isinstance(self.extra_inputs, int) and not isinstance(self.extra_inputs, bool)
                and self.extra_inputs >= 0):
            raise ValueError(f"extra_inputs must be a non-negative integer; got {self.extra_inputs!r}")
        alpha = self.angle_alpha_factor
        if alpha is not None and not _positive(alpha):
            raise ValueError(f"angle_alpha_factor must be a positive finite number (angles are normalised by "
                             f"angle_alpha_factor * pi); got {alpha!r}")
        for name, value in (("state_mean", mean), ("state_var", var), ("value_mean", float(self.value_mean)),
                            ("value_var", float(self.value_var)), ("value_normto", float(self.value_normto)),
                            ("diff_model", bool(self.diff_model)),
                            ("angle_alpha_factor", None if alpha is None else float(alpha))):
            object.__setattr__(self, name, value)

    @property
    def state_dim(self) -> int:
        return len(self.state_mean)

    def normalise(self, x: jax.Array) -> jax.Array:
        """Network input for one state: ``(x - state_mean) / state_var`` in ``x``'s dtype."""
        return (x - jnp.asarray(self.state_mean, x.dtype)) / jnp.asarray(self.state_var, x.dtype)

    def check_system(self, system: System) -> None:
        """ValueError unless this normalisation has one entry per coordinate of ``system``."""
        if self.state_dim != system.state_dim:
            raise ValueError(f"the normalisation has {self.state_dim} state coordinates (state_mean, state_var) "
                             f"but {system.name} has state_dim {system.state_dim}")

    def to_dict(self) -> dict:
        """JSON-ready fields (lists for tuples); inverse of ``from_dict``."""
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v
                for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data: dict) -> Normalisation:
        """A normalisation from ``to_dict`` output (a ValueError names unknown keys)."""
        if not isinstance(data, dict):
            raise ValueError(f"a normalisation is a dict of {', '.join(NORMALISATION_FIELDS)}; got "
                             f"{type(data).__name__}")
        unknown = sorted(set(data) - set(NORMALISATION_FIELDS))
        if unknown:
            raise ValueError(f"unknown normalisation fields {unknown}; expected {list(NORMALISATION_FIELDS)}")
        return cls(**data)


#: DeepReach's choices for the shipped systems (looked up along the class's MRO, so subclasses inherit them).
_DEEPREACH = {"angle_alpha_factor": 1.2}
_ROCKET = {"angle_alpha_factor": 1.2, "value_mean": 0.0, "value_var": 1.0, "value_normto": 0.02, "diff_model": True}
_DEFAULTS: dict[type, dict] = {
    Dubins3D: _DEEPREACH, Air3D: _DEEPREACH, DubinsPair: _DEEPREACH, MultiVehicle: _DEEPREACH,
    RocketLanding: {**_ROCKET, "extra_inputs": 1}, RocketLandingNoGo: {**_ROCKET, "extra_inputs": 0},
}


def angle_var(alpha: float) -> float:
    """``alpha * pi``: the half-width of an angle coordinate's training range."""
    return float(alpha * np.pi)


def default_normalisation(system: System, **overrides: Any) -> Normalisation:
    """The normalisation ``system`` is trained and loaded with when none is given.

    ``state_mean`` / ``state_var`` are the centre and half-width of the test box, with angle
    coordinates (``angle_dims``) at ``0 +- angle_alpha_factor * pi``; the value scaling is
    DeepReach's (``value_mean = 0.25, value_var = 0.5, value_normto = 0.02``). The shipped
    systems use ``angle_alpha_factor = 1.2`` (the rockets: ``value_mean = 0, value_var = 1``,
    ``diff_model``, and one extra input for ``rocket_landing``); any other system ``1.0``.
    ``overrides`` set any ``Normalisation`` field (``angle_alpha_factor`` rescales the angles).
    """
    unknown = sorted(set(overrides) - set(NORMALISATION_FIELDS))
    if unknown:
        raise TypeError(f"default_normalisation got unknown fields {unknown}; expected {list(NORMALISATION_FIELDS)}")
    overrides = {k: v for k, v in overrides.items() if not (k == "angle_alpha_factor" and v is None)}
    defaults = next((_DEFAULTS[k] for k in type(system).__mro__ if k in _DEFAULTS), {"angle_alpha_factor": 1.0})
    if "state_var" in overrides and "angle_alpha_factor" not in overrides:
        overrides["angle_alpha_factor"] = _inferred_alpha(system, overrides["state_var"])
    fields = {**defaults, **overrides}
    lo, hi = np.asarray(system.state_test_range, np.float64).T
    angles = list(system.angle_dims)
    if "state_mean" not in fields:
        mean = (lo + hi) / 2
        mean[angles] = 0.0
        fields["state_mean"] = tuple(mean.tolist())
    if "state_var" not in fields:
        alpha = fields["angle_alpha_factor"]
        if not _positive(alpha):
            raise ValueError(f"angle_alpha_factor must be a positive finite number (angles are normalised by "
                             f"angle_alpha_factor * pi); got {alpha!r}")
        var = (hi - lo) / 2
        var[angles] = angle_var(alpha)
        fields["state_var"] = tuple(var.tolist())
    if not system.angle_dims and "angle_alpha_factor" not in overrides:
        fields["angle_alpha_factor"] = None  # no angle coordinate: nothing was scaled by it
    return Normalisation(**fields)


def _inferred_alpha(system: System, state_var) -> float | None:
    """The ``alpha`` of ``state_var``'s angle entries when they are all one ``alpha * pi``."""
    angles = [float(state_var[i]) for i in system.angle_dims if i < len(state_var)]
    if not angles or any(a != angles[0] for a in angles):
        return None
    alpha = round(angles[0] / np.pi, 12)
    return alpha if math.isclose(angle_var(alpha), angles[0], rel_tol=1e-12) else None


def normalisation_from_settings(system: System, settings: dict) -> Normalisation | None:
    """The normalisation recorded in a checkpoint's settings (``settings.json`` entry or run
    ``config.json`` section), completed from ``default_normalisation`` for the fields it does not
    give; ``None`` when it gives none."""
    given = {k: settings[k] for k in NORMALISATION_FIELDS if k in settings}
    if not given:
        return None
    return default_normalisation(system, **given)


def split_legacy_system_dict(data: dict, cls: type | None = None) -> tuple[dict, dict]:
    """``(system description, normalisation fields)`` of a description written when normalisation
    was part of the system (its ``angle_alpha_factor``); a current description is returned
    unchanged with no normalisation fields. ``cls`` (when known) keeps its own fields."""
    own = {f.name for f in dataclasses.fields(cls)} if cls is not None and dataclasses.is_dataclass(cls) else set()
    legacy = {k: data[k] for k in NORMALISATION_FIELDS if k in data and k not in own}
    return {k: v for k, v in data.items() if k not in legacy}, legacy
