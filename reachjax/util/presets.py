"""Names of the study presets that the settings classes' named constructors build
(``VerifySettings.quick``, ``RetrainSettings.quick``, ``FalsifySettings.quick``, ...).

``smoke`` runs a whole study in seconds, ``quick`` fits two CPU cores, ``paper`` is GPU scale and
``paper-eps`` holds the paper's epsilon and beta on a CPU (a long run, resumable after every step).
"""

from __future__ import annotations

from collections.abc import Mapping

__all__ = ["STUDY_PRESETS", "check_preset", "check_study"]

#: The study presets, in order of size.
STUDY_PRESETS = ("smoke", "quick", "paper", "paper-eps")


def check_preset(preset: str) -> str:
    """``preset`` itself when it names a study preset; a ValueError naming them otherwise."""
    if preset not in STUDY_PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {STUDY_PRESETS}")
    return preset


def check_study(study: str, known: Mapping[str, object]) -> str:
    """``study`` itself when ``known`` (a mapping by study name) has it; a ValueError naming them otherwise."""
    if study not in known:
        raise ValueError(f"unknown study {study!r}; expected one of {sorted(known)}")
    return study
