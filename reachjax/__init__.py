"""reachjax: Hamilton-Jacobi reachability with neural value functions in JAX, certified.

The public API (``import reachjax as rj``); ``reachjax.plotting`` (needs the ``plots``
extra) and the modules themselves stay importable for everything else.
"""

from importlib import metadata as _metadata

from reachjax.certificates import (
    conformal_epsilon,
    iterative_sample_size,
    max_violations,
    min_samples,
    scenario_epsilon,
)
from reachjax.early_exit import early_exit_rollout
from reachjax.falsify import Falsification, FalsifySettings, falsify
from reachjax.ground_truth import compare, grid_value_function, solve_ground_truth
from reachjax.loading import load_value_model
from reachjax.modes import Mode
from reachjax.outlier_adjusted import RetrainSettings, cost_labels, retrain
from reachjax.rollout import RolloutSettings, rollout
from reachjax.systems import ControlAffineSystem, System, check_system, make_system, register_system
from reachjax.training import TrainSettings, train
from reachjax.value import ValueFunction, ValueModel
from reachjax.verification import Verification, VerifySettings, load_verification, save_results, verify

try:
    __version__ = _metadata.version("reachjax")
except _metadata.PackageNotFoundError:  # a source checkout run with PYTHONPATH=.
    __version__ = "0.1.0"

__all__ = [
    "Verification", "load_verification", "falsify", "FalsifySettings", "Falsification",
    "check_system", "compare", "conformal_epsilon", "ControlAffineSystem", "cost_labels", "early_exit_rollout",
    "grid_value_function", "iterative_sample_size", "load_value_model", "make_system", "max_violations",
    "min_samples", "Mode",
    "register_system", "retrain", "RetrainSettings", "rollout", "RolloutSettings", "save_results",
    "scenario_epsilon", "solve_ground_truth", "System", "train", "TrainSettings", "ValueFunction", "ValueModel",
    "verify", "VerifySettings", "__version__",
]
