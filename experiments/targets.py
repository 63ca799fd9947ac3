"""The paper studies' entry points in one place: each study's name (its ``results.json``
``study``), its module (``python -m experiments.<module>``) and its Makefile target (``make
<target> SEED=s`` writes ``runs/<target>_seed<s>``). The benchmarks that replay or summarise
the studies read this table instead of keeping their own."""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path


@dataclasses.dataclass(frozen=True)
class StudyTarget:
    """One study: ``study`` (its name, also its module under ``experiments``), ``make_target``."""

    study: str
    make_target: str

    @property
    def module(self) -> str:
        """The study's module under ``experiments`` (``python -m experiments.<module>``)."""
        return self.study

    def build(self, preset: str):
        """The study at ``preset`` (``experiments.<module>.build(preset)``)."""
        return importlib.import_module(f"experiments.{self.module}").build(preset)

    def run_dir(self, runs: str | Path, seed: int, preset: str = "quick") -> Path:
        """Where ``make <target> SEED=seed [PRESET=preset]`` writes: ``runs/<target>[_<preset>]_seed<seed>``."""
        suffix = "" if preset == "quick" else f"_{preset}"
        return Path(runs) / f"{self.make_target}{suffix}_seed{seed}"


#: the paper's four studies by name, in the order the docs list them
STUDY_TARGETS = {target.study: target for target in (
    StudyTarget("multivehicle", "multivehicle"),
    StudyTarget("dubins3d", "dubins3d"),
    StudyTarget("rocket_landing", "rocket"),
    StudyTarget("rocket_landing_nogo", "rocket-nogo"),
)}


def study_target(study: str) -> StudyTarget:
    """The entry of ``study``; a clear error naming the known studies otherwise."""
    try:
        return STUDY_TARGETS[study]
    except KeyError:
        raise ValueError(f"study must be one of {', '.join(STUDY_TARGETS)}; got {study!r}") from None
