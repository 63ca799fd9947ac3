"""One loader for value functions: a reachjax training run or a DeepReach ``.pth`` file.

A DeepReach ``.pth`` holds tensors only. Its system and normalisation (``Normalisation``:
input scaling and value scaling) are read from a settings file when one is present:
``<file>.json`` beside it, or ``settings.json`` in its folder keyed by the file name (the
format of the shipped checkpoints). A given system or normalisation that disagrees with
those settings is refused, naming the field; without settings the loader warns that the
given (or the system's default) normalisation is assumed. A reachjax run records both in
its ``config.json`` (its system by registry name, and by import path for a system not shipped
with reachjax); ``recorded_system`` reads what either kind of checkpoint records.
``pretrained:NAME`` names a shipped network (``reachjax.zoo``).

Checkpoints are data: a system recorded by import path (``"module:Class"``) is imported
only with ``trust=True`` (``--trust-run``), when the given ``system`` is of that class, or
when its module is imported already (``reachjax.systems.allow_recorded_imports``); shipped
names and installed entry points need no consent.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

from reachjax.systems import System, allow_recorded_imports, make_system, system_to_dict
from reachjax.systems.registry import recorded_spec_class
from reachjax.types import PathLike
from reachjax.value.base import NeuralValue
from reachjax.value.normalisation import Normalisation, default_normalisation, normalisation_from_settings
from reachjax.zoo import check_shipped, pretrained_path, resolve_checkpoint

__all__ = ["CheckpointSettingsError", "checkpoint_settings", "load_value_model", "pretrained", "recorded_system",
           "run_system", "system_from_settings"]

#: Settings-file names of system fields that reachjax spells otherwise.
_ALIASES = {"goal_radius": "radius", "collision_radius": "radius"}


class CheckpointSettingsError(ValueError):
    """A checkpoint's settings file disagrees with the system it is loaded with; ``field``,
    ``recorded`` (the settings' value) and ``source`` (the settings file) say where."""

    def __init__(self, message: str, *, field: str | None = None, recorded: object = None,
                 source: PathLike | None = None) -> None:
        super().__init__(message)
        self.field, self.recorded, self.source = field, recorded, source


def checkpoint_settings(path: PathLike) -> tuple[dict, Path] | None:
    """``(settings, settings_file)`` of a DeepReach ``.pth``, or ``None`` when there is none."""
    path = resolve_checkpoint(path)
    for candidate, key in ((path.with_name(path.name + ".json"), None), (path.with_suffix(".json"), None),
                           (path.parent / "settings.json", path.name)):
        if not candidate.is_file():
            continue
        check_shipped(candidate)
        try:
            data = json.loads(candidate.read_text())
        except json.JSONDecodeError as err:
            raise CheckpointSettingsError(f"{candidate} is not valid JSON ({err})") from None
        entry = data.get(key) if key is not None else data
        if isinstance(entry, dict):
            return entry, candidate
    return None


def system_from_settings(path: PathLike, *, trust: bool = False) -> System | None:
    """The system a DeepReach ``.pth`` was trained for, from its settings file (``None``
    without one): registry name, mode and every system field the settings give. A system
    named by import path is imported only with ``trust`` (module docstring)."""
    path = resolve_checkpoint(path)
    found = checkpoint_settings(path)
    if found is None:
        return None
    settings, source = found
    if "system" not in settings:
        raise CheckpointSettingsError(f"{source}: the entry for {Path(path).name} names no 'system'")
    try:
        with allow_recorded_imports(trust=trust):
            recorded_spec_class(settings["system"])  # an import path only with consent
    except ValueError as err:
        raise CheckpointSettingsError(f"{source}: the entry for {Path(path).name}: {err}") from None
    base = make_system(settings["system"], settings.get("mode"))
    fields = {_ALIASES.get(k, k): v for k, v in settings.items()}
    params = {k: fields[k] for k in system_to_dict(base) if k not in ("name", "mode") and k in fields}
    system = make_system(settings["system"], settings.get("mode"), **params)
    check_against_settings(system, None, settings, source, Path(path).name)
    return system


def _run_config_file(path: Path) -> Path:
    """``config.json`` of a run directory or of the run of a ``checkpoints/<step>`` folder."""
    if (path / "config.json").is_file():
        return path / "config.json"
    if path.name.isdigit() and path.parent.name == "checkpoints" and (path.parent.parent / "config.json").is_file():
        return path.parent.parent / "config.json"
    raise FileNotFoundError(f"{path} is neither a run directory (with config.json) nor one of its "
                            "checkpoints/<step> folders")


def run_system(run_dir: PathLike, *, trust: bool = False) -> System:
    """The system a reachjax training run (or one of its ``checkpoints/<step>`` folders) was
    trained for, rebuilt from its ``config.json`` (a user system from its import path, only
    with ``trust``: module docstring)."""
    config_file = _run_config_file(Path(run_dir))
    try:
        config = json.loads(config_file.read_text())
        described = config["system"]
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"{config_file} is not a reachjax training config ({type(err).__name__}: {err})") from None
    from reachjax.training.deepreach import rebuild_run_system

    with allow_recorded_imports(trust=trust):
        return rebuild_run_system(described, config.get("system_source"), config_file.parent)


def recorded_system(path: PathLike, *, trust: bool = False) -> tuple[System, Path] | None:
    """``(system, where)``: the system a checkpoint records and the file that records it (a
    run's ``config.json``, a DeepReach ``.pth``'s settings file), or ``None`` for a ``.pth``
    without settings. A recorded import path is imported only with ``trust``."""
    path = resolve_checkpoint(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if path.is_dir():
        return run_system(path, trust=trust), _run_config_file(path)
    found = checkpoint_settings(path)
    system = None if found is None else system_from_settings(path, trust=trust)
    return None if found is None or system is None else (system, found[1])


def _differs(a, b) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) != len(b) or any(_differs(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, bool) or isinstance(b, bool):
        return bool(a) != bool(b)
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return not math.isclose(float(a), float(b), rel_tol=1e-6, abs_tol=1e-9)
    return a != b


def check_against_settings(system: System, normalisation: Normalisation | None, settings: dict, source: PathLike,
                           name: str) -> None:
    """Raise ``CheckpointSettingsError`` naming the first field where ``system`` (or, when given,
    ``normalisation``) disagrees with a checkpoint's ``settings``."""
    ours = {**system_to_dict(system), "system": system.name}
    whose = dict.fromkeys(ours, "system")
    if normalisation is not None:
        norm = {k: v for k, v in normalisation.to_dict().items() if v is not None}
        ours.update(norm)
        whose.update(dict.fromkeys(norm, "normalisation"))
    for key, theirs in settings.items():
        field = _ALIASES.get(key, key)
        if field in ("training", "name") or key.startswith("_") or field not in ours:
            continue
        if field == "t_max":  # the trained horizon: any horizon up to it is within the network's domain
            if ours["t_max"] > float(theirs) * (1 + 1e-9):
                raise CheckpointSettingsError(f"{name}: the given system's t_max {ours['t_max']} exceeds the "
                                              f"trained horizon {theirs} in {source}")
            continue
        if _differs(ours[field], theirs):
            raise CheckpointSettingsError(
                f"{name}: {field} is {theirs!r} in {source}, but the given {whose[field]} has {ours[field]!r} "
                f"(load it with that {field}, or pass {whose[field]}=None to use the settings)",
                field=field, recorded=theirs, source=source)


def load_value_model(path: PathLike, system: System | None = None, *,
                     normalisation: Normalisation | None = None, trust: bool = False) -> NeuralValue:
    """The ``NeuralValue`` (SIREN, normalisation and parameters) of a reachjax run directory (or
    one of its ``checkpoints/<step>`` folders) or of a DeepReach ``.pth`` file.

    A ``.pth`` is read with its settings file when there is one (module docstring): the
    system and the normalisation come from it when ``system`` / ``normalisation`` are None,
    and a given one must agree with it (``CheckpointSettingsError`` names the field). Without
    settings ``system`` is required and a warning names the normalisation assumed (the given
    one, or ``default_normalisation(system)``). The SIREN size is read from the tensors. For a
    run directory, a given ``system`` and ``normalisation`` must equal the ones it was trained
    with. ``path`` may be ``pretrained:NAME`` for a shipped network
    (``reachjax.zoo.pretrained_names()``). A system the checkpoint records by import path is
    imported only with ``trust=True`` or when ``system`` is of that class (module docstring);
    a shipped file whose SHA-256 differs from the packaged one is refused.
    """
    from reachjax.systems import import_path

    allowed = () if system is None else (import_path(type(system)),)
    with allow_recorded_imports(trust=trust, paths=allowed):
        return _load_value_model(resolve_checkpoint(path), system, normalisation)


def _load_value_model(path: Path, system: System | None, normalisation: Normalisation | None) -> NeuralValue:
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if path.is_file():
        check_shipped(path)
        return _load_pth(path, system, normalisation)
    from reachjax.systems import UntrustedImportError
    from reachjax.training.deepreach import load_trained

    try:
        value = load_trained(path)
    except UntrustedImportError as err:
        raise UntrustedImportError(f"{_run_config_file(path)}: {err}") from None
    if system is not None and system != value.system:
        raise ValueError(f"{path} was trained for {system_to_dict(value.system)}, not {system_to_dict(system)}")
    if normalisation is not None and normalisation != value.model.normalisation:
        theirs, ours = value.model._normalisation.to_dict(), normalisation.to_dict()
        field = next(k for k in ("angle_alpha_factor", *theirs) if _differs(theirs[k], ours[k]))
        raise ValueError(f"{path}: {field} is {theirs[field]!r} in its config.json, but the given normalisation "
                         f"has {ours[field]!r} (pass normalisation=None to use the run's)")
    return value


def _load_pth(path: Path, system: System | None, normalisation: Normalisation | None) -> NeuralValue:
    from reachjax.value.deepreach_io import load_deepreach_model

    found = checkpoint_settings(path)
    if found is None:
        if system is None:
            raise ValueError(f"{path}: a DeepReach checkpoint does not record its system and no settings "
                             "file is beside it; pass system=...")
        assumed = normalisation if normalisation is not None else default_normalisation(system)
        warnings.warn(f"{path}: no settings file beside it; assuming the normalisation "
                      f"{'given' if normalisation is not None else 'default of ' + system.name} "
                      f"(state_var={tuple(round(v, 6) for v in assumed.state_var)}, value_var={assumed.value_var}, "
                      f"value_normto={assumed.value_normto})", UserWarning, stacklevel=3)
        return load_deepreach_model(path, system, assumed)
    settings, source = found
    if system is None:
        system = system_from_settings(path)
        assert system is not None  # the settings file was found above
    recorded = normalisation_from_settings(system, settings)
    loaded = load_deepreach_model(path, system, normalisation if normalisation is not None else recorded)
    check_against_settings(system, normalisation, settings, source, path.name)  # after the tensors' shape check
    if normalisation is not None and recorded is not None and normalisation != recorded:
        theirs, ours = recorded.to_dict(), normalisation.to_dict()
        field = next(k for k in ("angle_alpha_factor", *theirs) if _differs(theirs[k], ours[k]))
        raise CheckpointSettingsError(f"{path.name}: {field} is {theirs[field]!r} by the settings in {source} (with "
                                      f"the defaults for what they leave out), but the given normalisation has "
                                      f"{ours[field]!r} (pass normalisation=None to use the settings)",
                                      field=field, recorded=theirs[field], source=source)
    return loaded


def pretrained(name: str) -> NeuralValue:
    """The shipped DeepReach network ``name`` (one of ``pretrained_names()``), loaded with its
    settings: ``load_value_model(pretrained_path(name))``."""
    return load_value_model(pretrained_path(name))
