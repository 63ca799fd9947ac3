"""reachjax: Hamilton-Jacobi reachability with neural value functions in JAX, certified.

The public API (``import reachjax as rj``); ``reachjax.plotting`` (needs the ``plots``
extra) and the modules themselves stay importable for everything else.

Names are imported on first use (``rj.verify`` imports ``reachjax.verification``), so that
``python -m reachjax --help`` and ``certify`` start without JAX.
"""

from importlib import import_module as _import_module
from importlib import metadata as _metadata

#: Public name -> the package that re-exports it, imported on first access.
_EXPORTS = {
    **dict.fromkeys(("Certificate", "IterativeBaseline", "LearnedSet", "PROCEDURES", "Samples", "SettingsRecord",
        "SweepRow", "TubeCertificate", "TubeSlice", "Verification", "Volume", "certify", "conformal_epsilon",
        "iterative_sample_size", "load_verification", "max_violations", "min_samples", "save_verification",
        "scenario_epsilon", "select_certificate",),
        "reachjax.certificates"),
    **dict.fromkeys(("SafetyFilter", "export_filter", "filter_policy",), "reachjax.deploy"),
    **dict.fromkeys(("GroundTruth", "TubeMetrics", "compare", "grid_value_function", "solve_ground_truth",
        "tube_truth_check",),
        "reachjax.grid"),
    **dict.fromkeys(("Mode",), "reachjax.modes"),
    **dict.fromkeys(("AdversarySearch", "AdversarySettings", "Falsification", "FalsifySettings", "adversarial_rollout",
        "falsify",), "reachjax.search"),
    **dict.fromkeys(("Engine", "LearnedDisturbance", "PolicyDisturbance", "RolloutSettings", "Rollouts",
        "SampledDisturbance", "as_disturbance", "early_exit_rollout", "rollout",), "reachjax.simulate"),
    **dict.fromkeys(("SliceSpec", "Study", "StudyResult", "run_study",), "reachjax.study"),
    **dict.fromkeys(("ControlAffineSystem", "System", "SystemCheck", "check_system", "make_system", "register_system",),
        "reachjax.systems"),
    **dict.fromkeys(("Labels", "RefitResult", "RetrainSettings", "TrainResult", "TrainSettings", "cost_labels",
        "load_value_model", "pretrained", "retrain", "train",), "reachjax.training"),
    **dict.fromkeys(("NeuralValue", "Normalisation", "Value", "ValueFunction", "ValueModel",
        "default_normalisation",), "reachjax.value"),
    **dict.fromkeys(("TubeTimes", "VerifySettings", "verify",), "reachjax.verification"),
    **dict.fromkeys(("pretrained_names", "pretrained_path",), "reachjax.zoo"),
}

try:
    __version__ = _metadata.version("reachjax")
except _metadata.PackageNotFoundError:  # a source checkout run with PYTHONPATH=.
    __version__ = "0.1.0"

__all__ = [
    "PROCEDURES",
    "AdversarySearch",
    "AdversarySettings",
    "Certificate",
    "ControlAffineSystem",
    "Engine",
    "Falsification",
    "FalsifySettings",
    "GroundTruth",
    "IterativeBaseline",
    "Labels",
    "LearnedDisturbance",
    "LearnedSet",
    "Mode",
    "NeuralValue",
    "Normalisation",
    "PolicyDisturbance",
    "RefitResult",
    "RetrainSettings",
    "RolloutSettings",
    "Rollouts",
    "SafetyFilter",
    "SampledDisturbance",
    "Samples",
    "SettingsRecord",
    "SliceSpec",
    "Study",
    "StudyResult",
    "SweepRow",
    "System",
    "SystemCheck",
    "TrainResult",
    "TrainSettings",
    "TubeCertificate",
    "TubeMetrics",
    "TubeSlice",
    "TubeTimes",
    "Value",
    "ValueFunction",
    "ValueModel",
    "Verification",
    "VerifySettings",
    "Volume",
    "__version__",
    "adversarial_rollout",
    "as_disturbance",
    "certify",
    "check_system",
    "compare",
    "conformal_epsilon",
    "cost_labels",
    "default_normalisation",
    "early_exit_rollout",
    "export_filter",
    "falsify",
    "filter_policy",
    "grid_value_function",
    "iterative_sample_size",
    "load_value_model",
    "load_verification",
    "make_system",
    "max_violations",
    "min_samples",
    "pretrained",
    "pretrained_names",
    "pretrained_path",
    "register_system",
    "retrain",
    "rollout",
    "run_study",
    "save_verification",
    "scenario_epsilon",
    "select_certificate",
    "solve_ground_truth",
    "train",
    "tube_truth_check",
    "verify",
]


def __getattr__(name: str):
    """A public name from its package, or a sub-package (``rj.value``), imported on first access."""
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
