"""``--checkpoint``: loading the value model it names and recording what it was (path, SHA-256)."""

from __future__ import annotations

import hashlib


def load_model(path, system, normalisation=None):
    """The value model at ``path`` (a ``.pth`` needs ``system``; a run directory knows its own);
    an ``--angle-alpha-factor`` that contradicts the checkpoint's is one line naming both."""
    from reachjax.training.loading import CheckpointSettingsError, load_value_model
    from reachjax.zoo import resolve_checkpoint

    path = resolve_checkpoint(path)
    if not path.exists():
        raise FileNotFoundError(f"--checkpoint {path} does not exist")
    # a .pth needs the command line's system; a run directory knows its own
    try:
        return load_value_model(path, system if path.is_file() else None, normalisation=normalisation)
    except CheckpointSettingsError as err:
        recorded = getattr(err, "recorded", None)
        if normalisation is None or recorded is None or err.field != "angle_alpha_factor":
            raise
        raise ValueError(f"--angle-alpha-factor {normalisation.angle_alpha_factor:g} contradicts {err.source}, which "
                         f"records angle_alpha_factor {recorded:g}; omit --angle-alpha-factor to use it") from None


def checkpoint_provenance(checkpoint) -> dict:
    """The checkpoint's path and the SHA-256 of its content (of every file, for a run directory)."""
    from reachjax.zoo import resolve_checkpoint

    path = resolve_checkpoint(checkpoint)
    digest = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for file in files:
        digest.update(str(file.relative_to(path) if path.is_dir() else file.name).encode())
        with open(file, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    out: dict[str, object] = {"checkpoint": str(checkpoint), "checkpoint_sha256": digest.hexdigest()}
    if path.is_dir():  # a training run (or one of its checkpoints): the step whose weights were loaded
        from reachjax.training.deepreach import restored_step

        out["training_step"] = restored_step(path)
    return out
