"""Where the DeepReach networks shipped with reachjax lie (package data, MIT licence).

``reachjax.pretrained("multivehicle_avoid")`` (in ``reachjax.training.loading``) loads one, its system and
normalisation read from the ``settings.json`` beside the ``.pth`` files. Anywhere a checkpoint
path is taken (``load_value_model``, ``--checkpoint``), ``pretrained:NAME`` names one of them.
This module needs no JAX.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

__all__ = ["PRETRAINED", "PRETRAINED_PREFIX", "pretrained_dir", "pretrained_names", "pretrained_path",
           "resolve_checkpoint"]

#: The shipped networks (``<name>.pth`` in the data folder, keyed ``<name>.pth`` in its settings.json).
PRETRAINED = ("multivehicle_avoid", "dubins3d_expert_avoid", "dubins3d_expert_reach", "dubins3d_poor_avoid")
#: ``pretrained:NAME`` stands for ``pretrained_path(NAME)`` wherever a checkpoint path is taken.
PRETRAINED_PREFIX = "pretrained:"


def pretrained_names() -> tuple[str, ...]:
    """Names of the shipped DeepReach networks."""
    return PRETRAINED


def pretrained_dir() -> Path:
    """The package-data folder holding the shipped ``.pth`` files, ``settings.json`` and ``LICENSE``."""
    return Path(str(resources.files("reachjax") / "data" / "deepreach_checkpoints"))


def pretrained_path(name: str) -> Path:
    """Path of the shipped network ``name`` (one of ``pretrained_names()``)."""
    if name not in PRETRAINED:
        raise ValueError(f"unknown pretrained network {name!r}; expected one of: {', '.join(PRETRAINED)}")
    path = pretrained_dir() / f"{name}.pth"
    if not path.is_file():
        raise FileNotFoundError(f"pretrained network {name!r} is missing at {path}: reachjax was installed "
                                "without its package data")
    return path


def resolve_checkpoint(path: str | os.PathLike) -> Path:
    """``path`` as a ``Path``, with ``pretrained:NAME`` resolved to ``pretrained_path(NAME)``."""
    if isinstance(path, str) and path.startswith(PRETRAINED_PREFIX):
        return pretrained_path(path[len(PRETRAINED_PREFIX):])
    return Path(path)
