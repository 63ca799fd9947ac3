"""Run directories: orbax checkpoints of any state pytree, and the rules for reusing a directory.

A run directory holds ``config.json`` (what was trained), ``metrics.jsonl`` (one JSON
object a line) and ``checkpoints/<step>/`` (orbax); ``reachjax.training.runner`` writes them.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import jax

from reachjax.util.files import to_json
from reachjax.util.fingerprint import package_versions

__all__ = ["CheckpointDamaged", "CheckpointStore", "RunDirectoryError", "check_run_dir", "check_system_source",
           "config_differences", "run_config", "system_source"]

#: ``config.json`` sections that describe a run without defining it (not compared on resume).
INFORMATIVE_SECTIONS = ("versions", "system_source")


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
        """Save ``state`` as checkpoint ``step`` (asynchronously; ``wait`` to be sure it landed).

        A NamedTuple state is stored as its dict of fields."""
        self.directory.mkdir(parents=True, exist_ok=True)
        self._manager.save(int(step), args=self._ocp.args.StandardSave(_as_dict(state)), force=True)

    def restore(self, step: int, like):
        """Checkpoint ``step`` with the tree structure, shapes and dtypes of ``like``."""
        abstract = jax.tree.map(self._ocp.utils.to_shape_dtype_struct, _as_dict(like))
        restored = self._manager.restore(int(step), args=self._ocp.args.StandardRestore(abstract))
        return type(like)(**restored) if hasattr(like, "_asdict") else restored

    def restore_latest(self, like) -> tuple[int, Any]:
        """``(step, state)`` of the newest checkpoint that can be read. A damaged one (unreadable
        metadata or arrays) is skipped with a warning naming it; none readable raises
        ``CheckpointDamaged``."""
        damaged = []
        for step in reversed(self.steps()):
            try:
                state = self._restore_quietly(step, like)
            except Exception as err:  # orbax and tensorstore raise bare Exceptions
                damaged.append(f"step {step} ({_first_line(err)})")
                continue
            if damaged:
                import warnings

                warnings.warn(f"damaged checkpoint {', '.join(damaged)} in {self.directory}; using the previous "
                              f"good one, step {step}", RuntimeWarning, stacklevel=2)
            return step, state
        raise CheckpointDamaged(f"no checkpoint in {self.directory} can be read: {'; '.join(damaged) or 'none saved'}")

    def restore_step(self, step: int, like):
        """Checkpoint ``step`` as ``restore`` does, or ``CheckpointDamaged`` naming it."""
        try:
            return self._restore_quietly(step, like)
        except Exception as err:  # orbax and tensorstore raise bare Exceptions
            raise CheckpointDamaged(f"checkpoint step {step} in {self.directory} cannot be read "
                                    f"({_first_line(err)})") from None

    def _restore_quietly(self, step: int, like):
        import logging

        absl = logging.getLogger("absl")  # orbax logs each parse failure before raising it
        level, hook = absl.level, sys.unraisablehook
        absl.setLevel(logging.CRITICAL)
        _ignore_closed_loop_callbacks()  # kept after a failure: late callbacks come after it
        try:
            state = self.restore(step, like)
        finally:
            absl.setLevel(level)
        sys.unraisablehook = hook
        return state

    def set_aside(self, step: int) -> Path:
        """Rename checkpoint ``step`` to ``<step>.damaged`` (kept for inspection, no longer a step)."""
        target = self.directory / f"{step}.damaged"
        n = 1
        while target.exists():
            target, n = self.directory / f"{step}.damaged.{n}", n + 1
        (self.directory / str(step)).rename(target)
        self._manager.reload()
        return target

    def wait(self) -> None:
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class CheckpointDamaged(ValueError):
    """A checkpoint (or every checkpoint) of a run directory cannot be read."""


def _ignore_closed_loop_callbacks() -> None:
    """When a restore fails, tensorstore reads still in flight call back into the event loop
    orbax has closed, each reporting ``RuntimeError('Event loop is closed')`` as unraisable:
    drop exactly those reports (every other one still reaches the previous hook)."""
    previous = sys.unraisablehook
    if getattr(previous, "drops_closed_loop_callbacks", False):
        return

    def hook(unraisable):
        err = unraisable.exc_value
        if not (isinstance(err, RuntimeError) and str(err) == "Event loop is closed"):
            previous(unraisable)

    hook.drops_closed_loop_callbacks = True  # type: ignore[attr-defined]  # a marker on the function
    sys.unraisablehook = hook


def _first_line(err: BaseException, limit: int = 300) -> str:
    text = (str(err).strip().splitlines() or [type(err).__name__])[0]
    return text if len(text) <= limit else text[:limit] + " ..."


# ---------------------------------------------------------------------------- run directories


class RunDirectoryError(ValueError):
    """The output directory belongs to another run, or would be overwritten."""


def _as_dict(state):
    return state._asdict() if hasattr(state, "_asdict") else state


def run_config(system: dict, settings: dict, **extra) -> dict:
    """``config.json`` contents: the system and settings (JSON-normalised), package versions
    and any ``extra`` sections."""
    return to_json({"system": system, "settings": settings, **extra, "versions": package_versions()})


def config_differences(old: dict, new: dict, *, ignore=()) -> list[str]:
    """``"section.key: old in config.json, new now"`` for each entry that differs, in every
    section but the ``INFORMATIVE_SECTIONS``; ``ignore`` names ``settings`` keys that may differ."""
    diffs = []
    skip = set(INFORMATIVE_SECTIONS)
    for section in [s for s in new if s not in skip] + sorted(set(old) - set(new) - skip):
        a, b = old.get(section, {}), new.get(section, {})
        if not (isinstance(a, dict) and isinstance(b, dict)):
            a, b = {"": a}, {"": b}
        for k in sorted(set(a) | set(b)):
            if section == "settings" and k in ignore:
                continue
            if a.get(k, "<missing>") != b.get(k, "<missing>"):
                where = f"{section}.{k}" if k else section
                diffs.append(f"{where}: {a.get(k, '<missing>')!r} in config.json, {b.get(k, '<missing>')!r} now")
    return diffs


def check_run_dir(out: Path, config: dict, store: CheckpointStore, resume: bool, *, resumable=(),
                  kind: str = "run") -> None:
    """Raise ``RunDirectoryError`` unless ``config`` may (re)start in ``out``.

    Refused: another run's ``config.json`` (settings in ``resumable`` may differ), checkpoints
    or metrics without a ``config.json``, and checkpoints when ``resume`` is false. ``kind``
    names the run in the messages.
    """
    cfg_path = out / "config.json"
    steps = store.steps()
    if cfg_path.is_file():
        diffs = config_differences(json.loads(cfg_path.read_text()), config, ignore=resumable)
        if diffs:
            raise RunDirectoryError(f"{out} holds a {kind} made with other settings (a different {kind}: "
                                    f"{'; '.join(diffs)}); choose another --out or delete that directory")
    elif steps or (out / "metrics.jsonl").exists():
        raise RunDirectoryError(f"{out} has checkpoints or metrics but no config.json: not a reachjax run; "
                                "choose another --out")
    if steps and not resume:
        raise RunDirectoryError(f"{out} already holds checkpoints (latest step {steps[-1]}); pass --resume "
                                "(resume=True) to continue that run, or choose another --out")


def _sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def system_source(cls: type) -> dict | None:
    """Where a user's system class comes from, for ``config.json``: its ``import_path``, the
    module's file (absolute) and SHA-256, and ``pythonpath``, the folder that must be on
    ``PYTHONPATH`` to import it by that path. None for a class shipped with reachjax. Warns
    (``UserWarning``) for a class no other process can import (defined in ``__main__``, or in
    a module without a file)."""
    import warnings

    from reachjax.systems import import_path, is_shipped

    if is_shipped(cls):
        return None
    module = sys.modules.get(cls.__module__)
    file = getattr(module, "__file__", None)
    where = import_path(cls)
    if cls.__module__ == "__main__" or file is None or not Path(file).is_file():
        warnings.warn(f"the run records its system as {where}, which no other process can import (it is defined in "
                      f"{'a script or notebook' if cls.__module__ == '__main__' else 'a module without a file'}): "
                      f"loading the run elsewhere needs {cls.__qualname__} defined there and registered first; to "
                      "load it anywhere, define the class in a module of its own and install it (pip install -e) or "
                      "put its folder on PYTHONPATH", UserWarning, stacklevel=3)
        return {"import_path": where, "module_file": None, "module_sha256": None, "pythonpath": None}
    path = Path(file).resolve()
    root = path.parent if path.name != "__init__.py" else path.parent.parent
    for _ in range(cls.__module__.count(".")):  # a package module: the folder above the top package
        root = root.parent
    return {"import_path": where, "module_file": str(path), "module_sha256": _sha256(path), "pythonpath": str(root)}


def check_system_source(recorded: dict | None, cls: type | None, where: object) -> str | None:
    """Compare a run's recorded ``system_source`` with the class imported now: a warning line when
    the module's file differs from the one it was trained with (None when it is the same or
    nothing is recorded). ``cls`` None: the hint to give when the class cannot be imported."""
    if not isinstance(recorded, dict) or not recorded.get("import_path"):
        return None
    file, root = recorded.get("module_file"), recorded.get("pythonpath")
    if cls is None:
        if file is None:
            return (f"{where} was trained with {recorded['import_path']} defined in a script or notebook; define "
                    "and register that class before loading the run")
        return (f"{where} was trained with {recorded['import_path']} from {file} (sha256 "
                f"{str(recorded.get('module_sha256'))[:12]}...); to load it here, put {root} on PYTHONPATH "
                "or install that module")
    module = sys.modules.get(cls.__module__)
    now = getattr(module, "__file__", None)
    if file is None or now is None or not Path(now).is_file():
        return None
    if _sha256(Path(now)) != recorded.get("module_sha256"):
        same = Path(now).resolve() == Path(file)
        return (f"{where} was trained with {recorded['import_path']} from {file} (sha256 "
                f"{str(recorded.get('module_sha256'))[:12]}...), but {'that file has changed since' if same else now} "
                f"{'' if same else 'is imported now and differs'}".rstrip()
                + "; the value function was not trained for this code")
    return None
