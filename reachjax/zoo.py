"""Where the DeepReach networks shipped with reachjax lie (package data, MIT licence).

``reachjax.pretrained("multivehicle_avoid")`` (in ``reachjax.training.loading``) loads one, its system and
normalisation read from the ``settings.json`` beside the ``.pth`` files. Anywhere a checkpoint
path is taken (``load_value_model``, ``--checkpoint``), ``pretrained:NAME`` names one of them.
``SHA256SUMS`` in that folder holds the SHA-256 of every packaged file; ``check_shipped``
compares a shipped file with it before it is read (a mismatch is an error naming the file).
This module needs no JAX.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

__all__ = ["PRETRAINED", "PRETRAINED_PREFIX", "SHA256SUMS", "ShippedFileError", "check_shipped",
           "pretrained_dir", "pretrained_names", "pretrained_path",
           "resolve_checkpoint"]

#: The shipped networks (``<name>.pth`` in the data folder, keyed ``<name>.pth`` in its settings.json).
PRETRAINED = ("multivehicle_avoid", "dubins3d_expert_avoid", "dubins3d_expert_reach", "dubins3d_poor_avoid")
#: ``pretrained:NAME`` stands for ``pretrained_path(NAME)`` wherever a checkpoint path is taken.
PRETRAINED_PREFIX = "pretrained:"
#: The checksum file of the shipped folder (``sha256sum`` format: ``<hex>  <file name>``).
SHA256SUMS = "SHA256SUMS"


class ShippedFileError(ValueError):
    """A file of the shipped folder whose content is not the one reachjax was packaged with."""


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


def _shipped_sums() -> dict[str, str]:
    sums_file = pretrained_dir() / SHA256SUMS
    if not sums_file.is_file():
        raise ShippedFileError(f"{sums_file} is missing: reachjax was installed without the checksums of its "
                               "shipped networks; reinstall it")
    sums = {}
    for number, line in enumerate(sums_file.read_text().splitlines(), 1):
        digest, sep, name = line.partition("  ")
        if not sep or len(digest) != 64 or not name:
            raise ShippedFileError(f"{sums_file} line {number} is not '<sha256>  <file name>'; reinstall reachjax")
        sums[name] = digest.lower()
    return sums


def _in_shipped_dir(path: Path) -> bool:
    try:
        return Path(os.path.realpath(path)).parent == Path(os.path.realpath(pretrained_dir()))
    except OSError:
        return False


def check_shipped(path: str | os.PathLike) -> None:
    """For a file of the shipped folder (a ``.pth``, ``settings.json``): raise
    ``ShippedFileError`` naming it when its SHA-256 is not the packaged one, or when the
    folder's ``SHA256SUMS`` does not list it. Files elsewhere are left alone."""
    import hashlib

    path = Path(path)
    if not _in_shipped_dir(path) or not path.is_file():
        return
    expected = _shipped_sums().get(path.name)
    if expected is None:
        raise ShippedFileError(f"{path} lies in the shipped folder but is not one of its packaged files "
                               f"(not in {SHA256SUMS}); move it elsewhere to load it")
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    if digest.hexdigest() != expected:
        raise ShippedFileError(f"shipped file {path} was changed: its SHA-256 is {digest.hexdigest()}, not the "
                               f"packaged {expected} ({SHA256SUMS}); reinstall reachjax")
