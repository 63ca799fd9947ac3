"""``results.json`` (and ``samples.npz``, ``counterexamples.npz``) on disk: written atomically,
read strictly (a tampered or foreign file is a ValueError naming it)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from reachjax.certificates.results import Verification

#: A file-system path (``reachjax.types`` imports JAX; this package must not).
PathLike = str | os.PathLike

__all__ = ["load_verification", "save_verification"]


def save_verification(result: Verification, out_dir: PathLike, *, prefix: str = "") -> Path:
    """Write ``result`` as strict JSON to ``out_dir/<prefix>results.json`` (with ``schema_version``),
    its samples (if any) to ``<prefix>samples.npz`` and its counterexamples (if any), each
    atomically; returns the JSON's path. Figures are separate (``plotting.verification_figures``)."""
    from reachjax.util.files import atomic_save_npz, atomic_write_json

    if not isinstance(result, Verification):
        raise ValueError(f"result must be a Verification (what rj.verify returns); got {type(result).__name__}")
    out = Path(out_dir)
    if result.counterexamples is not None:
        result.counterexamples.save(out, prefix=prefix)
    if result.samples is not None:
        atomic_save_npz(out / f"{prefix}samples.npz",
                        **{k: np.asarray(v) for k, v in result.samples.items() if v is not None})
    return atomic_write_json(out / f"{prefix}results.json", result.to_json())


def load_verification(out_dir: PathLike, *, prefix: str = "") -> Verification:
    """Read back what ``save_verification`` wrote (schema 2, or a schema-1 file of an earlier
    reachjax), with ``samples`` when ``samples.npz`` is there."""
    from reachjax.util.safe_load import load_npz, read_json_object

    out = Path(out_dir)
    path = out / f"{prefix}results.json" if out.is_dir() or not out.name.endswith(".json") else out
    if not path.is_file():
        raise FileNotFoundError(f"no {path.name} in {path.parent}")
    result = Verification.from_json(read_json_object(path, what="results file"), source=f"results file {path}")
    samples = path.parent / f"{prefix}samples.npz"
    if samples.is_file():
        result = result.replace(samples=load_npz(samples, what="samples file"))
    return result
