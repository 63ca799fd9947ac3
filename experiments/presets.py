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


#: the disturbed studies (``experiments/air3d.py``): the quick training preset shortened for two
#: shared CPU cores (a 3x64 SIREN, 5,000 points, 200 pretraining + 1,300 curriculum + 100 steps)
DISTURBED_QUICK_TRAIN = (("numpoints", 5000), ("pretrain_iters", 200), ("counter_end", 1300), ("num_steps", 1600),
                         ("num_src_samples", 500), ("hidden_features", 64), ("checkpoint_every", 200))
#: the disturbed studies' certificate sizes per preset: (n, epsilon, beta, volume samples)
DISTURBED_VERIFY = {"smoke": dict(n=300, epsilon=0.1, beta=0.01, volume_samples=4096),
                    "quick": dict(n=3_000, epsilon=1e-2, beta=1e-6, volume_samples=100_000)}
#: per-slice tube certificate sizes per preset (at beta / m per slice)
DISTURBED_TUBE_VERIFY = {"smoke": dict(n=200, epsilon=0.1, beta=0.01, volume_samples=4096),
                         "quick": dict(n=3_000, epsilon=1e-2, beta=1e-6, volume_samples=50_000)}
#: the adversarial search's effort per preset (``reachjax.search.adversary.AdversarySettings``)
DISTURBED_ADVERSARY = {"smoke": dict(segments=2, restarts=1, iterations=2),
                       "quick": dict(segments=4, restarts=2, iterations=8)}


def disturbed_verify_settings(preset: str, tube: bool = False) -> VerifySettings:
    """Certificate (or, with ``tube``, per-slice tube certificate) sizes of a disturbed study."""
    table = DISTURBED_TUBE_VERIFY if tube else DISTURBED_VERIFY
    if preset not in table:
        raise ValueError(f"unknown preset {preset!r} for a disturbed study; expected one of {sorted(table)}")
    return VerifySettings(**table[preset], iterative_rounds=0, sample_size_fractions=(1.0,))
