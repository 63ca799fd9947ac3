"""Sizes shared by the studies: ``smoke`` (seconds), ``quick`` (2 CPU cores), ``paper`` (GPU) and
``paper-eps`` (the paper's epsilon and beta on a CPU: a long run, resumable after every step)."""

from __future__ import annotations

from reachjax.certificates.scenario import iterative_sample_size
from reachjax.search.falsifier import FalsifySettings
from reachjax.simulate.rollouts import RolloutSettings
from reachjax.training.refit import RetrainSettings
from reachjax.verification import VerifySettings

STUDY_PRESETS = ("smoke", "quick", "paper", "paper-eps")

#: ``paper-eps``: the paper's epsilon 1e-4 at beta 1e-16 with n = 1,000,000 rollouts from the
#: learned set (up to k = 29 violations can still certify epsilon; n = 600,000 would allow 8),
#: early-exit rollouts, the labels at least one iterative round at epsilon 1e-4 (368,396).
PAPER_EPS_EPSILON, PAPER_EPS_BETA, PAPER_EPS_N = 1e-4, 1e-16, 1_000_000
PAPER_EPS_LABELS = 400_000

#: tiny network and sample sizes: the whole pipeline in well under a minute.
SMOKE_TRAIN = (("numpoints", 256), ("pretrain_iters", 5), ("counter_end", 10), ("num_steps", 20),
               ("num_src_samples", 32), ("hidden_features", 16), ("num_hidden_layers", 1),
               ("checkpoint_every", 10), ("log_every", 5), ("lr", 1e-3))


#: ``quick`` sizes per study, each chosen so that its whole study fits in 30 minutes on 2 CPU
#: cores (measured wall times in docs/results.md). eps 1e-3 at beta 1e-16 needs
#: ``min_samples(1e-3, 1e-16)`` samples even with no violation. Multivehicle: the original
#: tube's samples are the labels inside S_0, so its n needs no rollouts beyond the labels for
#: the baseline. The smaller networks roll out faster and get larger n.
#: the quick preset's target and confidence
QUICK_EPSILON, QUICK_BETA = 1e-3, 1e-16
#: one round of the iterative baseline: the exact k = 0 size, 36,823 at (1e-3, 1e-16)
_ONE_ROUND = int(iterative_sample_size(QUICK_EPSILON, QUICK_BETA))
#: labels of the refit (at least one whole-box iterative round, which they double as)
_LABELS = 75_000
#: the iterative baseline's cap on rounds: it repeats until a round of fresh samples is clean
#: (ICRA 2023), each round moving the level past the worst violator of the one before
ITERATIVE_ROUNDS = 10
QUICK_SIZES = {
    "multivehicle": dict(n=60_000, num_labels=_LABELS),
    "dubins3d": dict(n=1_000_000, num_labels=_LABELS),
    "rocket_landing": dict(n=200_000, num_labels=150_000),
    "rocket_landing_nogo": dict(n=150_000, num_labels=_LABELS),
}


def _quick_size(study, key):
    if study not in QUICK_SIZES:
        raise ValueError(f"unknown study {study!r}; expected one of {sorted(QUICK_SIZES)}")
    return QUICK_SIZES[study][key]


def verify_settings(preset: str, study: str, **overrides) -> VerifySettings:
    """Verification settings of ``preset`` (``quick`` sizes per ``study``, see QUICK_SIZES)."""
    base = {
        "smoke": dict(n=200, epsilon=0.1, beta=0.01, volume_samples=4096, iterative_rounds=1,
                      sample_size_fractions=(0.5, 1.0)),
        "quick": dict(n=_quick_size(study, "n"), epsilon=QUICK_EPSILON, beta=QUICK_BETA, volume_samples=200_000,
                      iterative_rounds=ITERATIVE_ROUNDS),
        "paper": dict(n=3_684_118, epsilon=1e-4, beta=1e-16, volume_samples=1_000_000,
                      iterative_rounds=ITERATIVE_ROUNDS),
        "paper-eps": dict(n=PAPER_EPS_N, epsilon=PAPER_EPS_EPSILON, beta=PAPER_EPS_BETA, volume_samples=1_000_000,
                          iterative_rounds=ITERATIVE_ROUNDS, early_exit=True),
    }[_check(preset)]
    return VerifySettings(**{**base, **overrides})


#: the refit gate of ``quick`` and ``paper-eps``
GATE = dict(selection="certified_fraction", selection_k=16, patience=4)


def retrain_settings(preset: str, study: str, **overrides) -> RetrainSettings:
    """Outlier-adjustment settings of ``preset`` (``quick`` label count per ``study``)."""
    base = {
        "smoke": dict(num_labels=200, num_steps=10, batch_size=64, eval_every=5, lr=1e-3,
                      selection="recoverable_volume", patience=1),
        # the labels double as the iterative baseline's whole-box round: at least its size
        # the gate (docs/method.md §7): refit checkpoints only, certified_fraction at k = 16
        # (benchmarks/refit_gate_variance.py: about 0.6x the spread of k = 0), until 4 evaluations
        # without improvement or the budget
        "quick": dict(num_labels=_quick_size(study, "num_labels"), num_steps=1_200, batch_size=2048,
                      eval_every=50, lr=2e-5, **GATE),
        "paper": dict(num_labels=1_000_000, num_steps=20_000, batch_size=65_000, eval_every=500,
                      lr=2e-5, selection="recoverable_volume"),
        "paper-eps": dict(num_labels=PAPER_EPS_LABELS, num_steps=4_000, batch_size=4096, eval_every=100,
                          lr=2e-5, **GATE),
    }[_check(preset)]
    return RetrainSettings(**{**base, **overrides})


def rollout_settings(preset: str) -> RolloutSettings:
    return RolloutSettings(dt=0.02, chunk_size=128) if _check(preset) == "smoke" else RolloutSettings()


def _check(preset: str) -> str:
    if preset not in STUDY_PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {STUDY_PRESETS}")
    return preset


def falsify_settings(preset: str, seed: int = 0) -> FalsifySettings:
    """Falsifier budget of ``preset`` (run on each tube after its certificate)."""
    base = {"smoke": dict(budget=64, batch=16), "quick": dict(budget=4096, batch=64),
            "paper": dict(budget=65_536, batch=1024), "paper-eps": dict(budget=4096, batch=64)}[_check(preset)]
    return FalsifySettings(**base, seed=seed)


def pairwise_resolution(preset: str) -> tuple[int, int, int]:
    """Grid of the multi-vehicle pair tube (``reachjax.search.pairwise``) for ``preset``."""
    return {"smoke": (21, 21, 16), "quick": (61, 61, 48), "paper": (101, 101, 80),
            "paper-eps": (61, 61, 48)}[_check(preset)]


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
