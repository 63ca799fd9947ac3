"""The studies' presets by name: a thin lookup of the settings classes' named constructors
(``VerifySettings.quick(study)``, ``RetrainSettings.paper()``, ``FalsifySettings.smoke()``, ...),
where every preset value lives. ``smoke`` (seconds), ``quick`` (2 CPU cores), ``paper`` (GPU) and
``paper-eps`` (the paper's epsilon and beta on a CPU: a long run, resumable after every step)."""

from __future__ import annotations

from reachjax.search.falsifier import FalsifySettings
from reachjax.search.pairwise import pairwise_resolution as pairwise_resolution
from reachjax.simulate.rollouts import RolloutSettings
from reachjax.training.deepreach import SMOKE_TRAIN_OVERRIDES
from reachjax.training.refit import GATE as GATE
from reachjax.training.refit import PAPER_EPS_LABELS as PAPER_EPS_LABELS
from reachjax.training.refit import QUICK_LABELS, RetrainSettings
from reachjax.util.presets import STUDY_PRESETS as STUDY_PRESETS
from reachjax.verification import ITERATIVE_ROUNDS as ITERATIVE_ROUNDS
from reachjax.verification import PAPER_EPS_BETA as PAPER_EPS_BETA
from reachjax.verification import PAPER_EPS_EPSILON as PAPER_EPS_EPSILON
from reachjax.verification import PAPER_EPS_N as PAPER_EPS_N
from reachjax.verification import QUICK_BETA as QUICK_BETA
from reachjax.verification import QUICK_EPSILON as QUICK_EPSILON
from reachjax.verification import QUICK_N, VerifySettings

#: A study's ``train_overrides`` at ``smoke`` (``TrainSettings.smoke``: the quick settings shrunk).
SMOKE_TRAIN = SMOKE_TRAIN_OVERRIDES
#: ``quick`` sizes per study: ``VerifySettings.quick``'s ``n`` and ``RetrainSettings.quick``'s labels.
QUICK_SIZES = {study: dict(n=QUICK_N[study], num_labels=QUICK_LABELS[study]) for study in QUICK_N}


def verify_settings(preset: str, study: str, **overrides) -> VerifySettings:
    """``VerifySettings.preset(preset, study, **overrides)``."""
    return VerifySettings.preset(preset, study, **overrides)


def retrain_settings(preset: str, study: str, **overrides) -> RetrainSettings:
    """``RetrainSettings.preset(preset, study, **overrides)``."""
    return RetrainSettings.preset(preset, study, **overrides)


def rollout_settings(preset: str) -> RolloutSettings:
    """``RolloutSettings.preset(preset)``."""
    return RolloutSettings.preset(preset)


def falsify_settings(preset: str, seed: int = 0) -> FalsifySettings:
    """``FalsifySettings.preset(preset, seed=seed)``: the falsifier run on each tube after its certificate."""
    return FalsifySettings.preset(preset, seed=seed)
