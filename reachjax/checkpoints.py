"""Run-directory plumbing: atomic JSON/text writes and orbax checkpoints of any state pytree.

A run directory holds ``config.json`` (what was trained), ``metrics.jsonl`` (one JSON
object a line) and ``checkpoints/<step>/`` (orbax). Writes of small files go through
a temporary file and ``os.replace`` so a killed process never leaves half a file.
"""

from __future__ import annotations

import json
import sys
from importlib import metadata
from pathlib import Path

import jax

from reachjax.io import atomic_write_bytes

__all__ = ["CheckpointStore", "RunDirectoryError", "check_run_dir", "config_differences", "read_jsonl", "run_config",
           "write_json_atomic", "write_text_atomic"]


def write_text_atomic(path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file in the same folder and ``os.replace``."""
    atomic_write_bytes(path, text.encode())


def write_json_atomic(path, data) -> None:
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def read_jsonl(path) -> list[dict]:
    """Records of a JSON-lines file; a torn last line (killed writer) is dropped."""
    path = Path(path)
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return records


class CheckpointStore:
    """Orbax ``CheckpointManager`` over one folder, saving and restoring a whole pytree per step.

    Args:
        directory: the ``checkpoints/`` folder (created on the first save).
        max_to_keep: newest checkpoints kept; older ones are deleted.
    """

    def __init__(self, directory, *, max_to_keep: int = 3):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.directory = Path(directory).absolute()
        self._manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=False))

    def steps(self) -> list[int]:
        return sorted(self._manager.all_steps()) if self.directory.is_dir() else []

    def latest_step(self) -> int | None:
        steps = self.steps()
        return steps[-1] if steps else None

    def save(self, step: int, state) -> None:
        """Save ``state`` as checkpoint ``step`` (asynchronously; ``wait`` to be sure it landed)."""
        self.directory.mkdir(parents=True, exist_ok=True)
        self._manager.save(int(step), args=self._ocp.args.StandardSave(state), force=True)

    def restore(self, step: int, like):
        """Checkpoint ``step`` with the tree structure, shapes and dtypes of ``like``."""
        abstract = jax.tree.map(self._ocp.utils.to_shape_dtype_struct, like)
        return self._manager.restore(int(step), args=self._ocp.args.StandardRestore(abstract))

    def wait(self) -> None:
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------- run directories


class RunDirectoryError(ValueError):
    """The output directory belongs to another run, or would be overwritten."""


def _versions() -> dict:
    out = {"python": sys.version.split()[0]}
    for pkg in ("reachjax", "jax", "jaxlib", "flax", "optax", "orbax-checkpoint"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def run_config(system: dict, settings: dict) -> dict:
    """``config.json`` contents: the system and settings (JSON-normalised) and package versions."""
    return json.loads(json.dumps({"system": system, "settings": settings, "versions": _versions()}))


def config_differences(old: dict, new: dict, *, ignore=()) -> list[str]:
    """``"section.key: old in config.json, new now"`` for each system/settings entry that differs."""
    diffs = []
    for section in ("system", "settings"):
        a, b = old.get(section, {}), new[section]
        for k in sorted(set(a) | set(b)):
            if section == "settings" and k in ignore:
                continue
            if a.get(k, "<missing>") != b.get(k, "<missing>"):
                diffs.append(f"{section}.{k}: {a.get(k, '<missing>')!r} in config.json, {b.get(k, '<missing>')!r} now")
    return diffs


def check_run_dir(out: Path, config: dict, store: CheckpointStore, resume: bool, *, resumable=()) -> None:
    """Raise ``RunDirectoryError`` unless ``config`` may (re)start in ``out``.

    Refused: another run's ``config.json`` (settings in ``resumable`` may differ), checkpoints
    or metrics without a ``config.json``, and checkpoints when ``resume`` is false.
    """
    cfg_path = out / "config.json"
    steps = store.steps()
    if cfg_path.is_file():
        diffs = config_differences(json.loads(cfg_path.read_text()), config, ignore=resumable)
        if diffs:
            raise RunDirectoryError(f"{out} holds a different run ({'; '.join(diffs)}); "
                                    "choose another --out or delete that directory")
    elif steps or (out / "metrics.jsonl").exists():
        raise RunDirectoryError(f"{out} has checkpoints or metrics but no config.json: not a reachjax run; "
                                "choose another --out")
    if steps and not resume:
        raise RunDirectoryError(f"{out} already holds checkpoints (latest step {steps[-1]}); pass --resume "
                                "(resume=True) to continue that run, or choose another --out")
