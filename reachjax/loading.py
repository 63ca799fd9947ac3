"""One loader for value functions: a reachjax training run or a DeepReach ``.pth`` file."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from reachjax.systems import System, system_to_dict
from reachjax.value import ValueModel

__all__ = ["load_value_model"]


def load_value_model(path, system: System | None = None) -> tuple[ValueModel, Any]:
    """``(ValueModel, params)`` from a reachjax run directory (or one of its
    ``checkpoints/<step>`` folders) or a DeepReach ``.pth`` file.

    A ``.pth`` holds no system: pass ``system``; the SIREN size is read from the tensors.
    For a run directory, ``system`` (if given) must equal the one it was trained for.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if path.is_file():
        if system is None:
            raise ValueError(f"{path}: a DeepReach checkpoint does not record its system; pass system=...")
        from reachjax.deepreach_io import load_deepreach_model

        return load_deepreach_model(path, system)
    from reachjax.training import load_trained

    model, params = load_trained(path)
    if system is not None and system != model.system:
        raise ValueError(f"{path} was trained for {system_to_dict(model.system)}, not {system_to_dict(system)}")
    return model, params
