"""reachjax: Hamilton-Jacobi reachability with neural value functions in JAX, certified.

The public API (``import reachjax as rj``); ``reachjax.plotting`` (needs the ``plots``
extra) and the modules themselves stay importable for everything else.

Names are imported on first use (``rj.verify`` imports ``reachjax.verification``), so that
``python -m reachjax --help`` and ``certify`` start without JAX.
"""

import sys as _sys
import types as _types
from importlib import import_module as _import_module
from importlib import metadata as _metadata

#: Public name -> the module defining it, imported on first access.
_EXPORTS = {
    **dict.fromkeys(("conformal_epsilon", "iterative_sample_size", "max_violations", "min_samples",
                     "scenario_epsilon"), "reachjax.certificates"),
    "early_exit_rollout": "reachjax.early_exit",
    "Engine": "reachjax.engine",
    **dict.fromkeys(("Falsification", "FalsifySettings", "falsify"), "reachjax.falsify"),
    "compare": "reachjax.grid_metrics",
    "grid_value_function": "reachjax.grid_value",
    "solve_ground_truth": "reachjax.ground_truth",
    **dict.fromkeys(("load_value_model", "pretrained"), "reachjax.loading"),
    "Mode": "reachjax.modes",
    **dict.fromkeys(("Normalisation", "default_normalisation"), "reachjax.normalisation"),
    **dict.fromkeys(("Refit", "RetrainSettings", "cost_labels", "retrain"), "reachjax.outlier_adjusted"),
    **dict.fromkeys(("PROCEDURES", "Samples", "certify"), "reachjax.procedures"),
    **dict.fromkeys(("load_verification", "save_verification"), "reachjax.result_files"),
    **dict.fromkeys(("Certificate", "IterativeBaseline", "LearnedSet", "Verification", "Volume"), "reachjax.results"),
    **dict.fromkeys(("RolloutSettings", "rollout"), "reachjax.rollout"),
    **dict.fromkeys(("ControlAffineSystem", "System", "check_system", "make_system", "register_system"),
                    "reachjax.systems"),
    **dict.fromkeys(("TrainResult", "TrainSettings", "train"), "reachjax.training"),
    **dict.fromkeys(("NeuralValue", "Value", "ValueBase", "ValueFunction", "ValueModel"), "reachjax.value"),
    **dict.fromkeys(("VerifySettings", "verify"), "reachjax.verification"),
    **dict.fromkeys(("pretrained_names", "pretrained_path"), "reachjax.zoo"),
}

try:
    __version__ = _metadata.version("reachjax")
except _metadata.PackageNotFoundError:  # a source checkout run with PYTHONPATH=.
    __version__ = "0.1.0"

__all__ = [
    "PROCEDURES", "Certificate", "ControlAffineSystem", "Engine", "Falsification", "FalsifySettings",
    "IterativeBaseline", "LearnedSet", "Mode", "NeuralValue", "Normalisation", "Refit", "RetrainSettings",
    "RolloutSettings", "Samples",
    "System", "TrainResult", "TrainSettings", "Value", "ValueBase", "ValueFunction", "ValueModel", "Verification",
    "VerifySettings", "Volume", "__version__", "certify", "check_system", "compare", "conformal_epsilon",
    "cost_labels", "default_normalisation", "early_exit_rollout", "falsify", "grid_value_function",
    "iterative_sample_size", "load_value_model", "load_verification", "make_system", "max_violations", "min_samples",
    "pretrained", "pretrained_names", "pretrained_path", "register_system", "retrain", "rollout", "save_verification",
    "scenario_epsilon", "solve_ground_truth", "train", "verify",
]


def __getattr__(name: str):
    """A public name from its module, or a submodule (``rj.value``), imported on first access."""
    if name in _EXPORTS:
        value = getattr(_import_module(_EXPORTS[name]), name)
    elif not name.startswith("__"):
        try:
            value = _import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as err:
            if err.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})


class _Package(_types.ModuleType):
    """Keeps ``rj.rollout`` and ``rj.falsify`` the functions: importing the submodules of the
    same names would otherwise set those attributes to the modules."""

    def __setattr__(self, name: str, value) -> None:
        if isinstance(value, _types.ModuleType) and name in _EXPORTS and _EXPORTS[name] == value.__name__:
            return
        super().__setattr__(name, value)


_sys.modules[__name__].__class__ = _Package
