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
from reachjax.outlier_adjusted import Refit, RetrainSettings, cost_labels, retrain
from reachjax.procedures import PROCEDURES, Samples, certify
from reachjax.result_files import load_verification, save_verification
from reachjax.results import Certificate, IterativeBaseline, LearnedSet, Verification, Volume
from reachjax.rollout import RolloutSettings, rollout
from reachjax.systems import ControlAffineSystem, System, check_system, make_system, register_system
from reachjax.training import TrainResult, TrainSettings, train
from reachjax.value import NeuralValue, Value, ValueBase, ValueFunction, ValueModel
from reachjax.verification import VerifySettings, verify

try:
    __version__ = _metadata.version("reachjax")
except _metadata.PackageNotFoundError:  # a source checkout run with PYTHONPATH=.
    __version__ = "0.1.0"

__all__ = [
    "PROCEDURES", "Certificate", "ControlAffineSystem", "Falsification", "FalsifySettings", "IterativeBaseline",
    "LearnedSet", "Mode", "NeuralValue", "Refit", "RetrainSettings", "RolloutSettings", "Samples", "System",
    "TrainResult", "TrainSettings", "Value", "ValueBase", "ValueFunction", "ValueModel", "Verification",
    "VerifySettings", "Volume", "__version__", "certify", "check_system", "compare", "conformal_epsilon",
    "cost_labels", "early_exit_rollout", "falsify", "grid_value_function", "iterative_sample_size",
    "load_value_model", "load_verification", "make_system", "max_violations", "min_samples", "register_system",
    "retrain", "rollout", "save_verification", "scenario_epsilon", "solve_ground_truth", "train", "verify",
]
