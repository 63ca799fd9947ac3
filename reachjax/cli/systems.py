"""Which system a command works on: ``--system`` (a shipped name, an installed entry point or
``package.module:ClassName``), ``--mode`` and ``--angle-alpha-factor``, or the system a checkpoint
records; a class that is not shipped is checked with ``reachjax.check_system`` first."""

from __future__ import annotations

import math

from reachjax.cli.options import ENTRY_POINT_GROUP, SYSTEM_NAMES


def check_system_arguments(args) -> None:
    """Refuse an unknown ``--system`` name, a malformed import path and a non-positive
    ``--angle-alpha-factor`` (one line each), without importing JAX."""
    spec = getattr(args, "system", None)
    if spec is not None:
        module, sep, qualname = spec.partition(":")
        if sep:
            if not all(part.isidentifier() for part in module.split(".") + qualname.split(".")):
                raise ValueError(f"--system {spec!r} is not an import path; write package.module:ClassName")
        elif spec not in SYSTEM_NAMES and spec not in _installed_system_names():
            installed = sorted(set(_installed_system_names()) - set(SYSTEM_NAMES))
            raise ValueError(f"--system: unknown system {spec!r}; shipped systems: {', '.join(SYSTEM_NAMES)}"
                             + (f"; installed: {', '.join(installed)}" if installed else "")
                             + "; or give your own System subclass as package.module:ClassName")
    alpha = getattr(args, "angle_alpha_factor", None)
    if alpha is not None and not (math.isfinite(alpha) and alpha > 0):
        raise ValueError("--angle-alpha-factor: angle_alpha_factor must be a positive finite number (angles are "
                         f"normalised by angle_alpha_factor * pi); got {alpha}")


def _installed_system_names() -> tuple[str, ...]:
    from importlib.metadata import entry_points

    return tuple(ep.name for ep in entry_points(group=ENTRY_POINT_GROUP))


def _system_class(spec: str):
    from reachjax.systems import system_class

    try:
        return system_class(spec)
    except ValueError as err:
        raise ValueError(f"--system {err}" if str(err).startswith(spec) else f"--system {spec}: {err}") from None


def checked_system(system, spec: str | None):
    """``system``, after ``check_system`` when its class is not shipped with reachjax."""
    from reachjax.systems import check_system, import_path, is_shipped

    if is_shipped(type(system)):
        return system
    try:
        check_system(system)
    except Exception as err:  # a user's class may fail anywhere: one line naming it
        first = (str(err).strip().splitlines() or [""])[0]
        raise ValueError(f"{spec or import_path(type(system))} fails reachjax.check_system: "
                         f"{type(err).__name__}: {first}") from None
    return system


def system_from_args(args):
    """The system ``--system`` / ``--mode`` / ``--angle-alpha-factor`` describe (checked)."""

    from reachjax.modes import Mode

    if args.system is None:
        raise ValueError(f"--system is required here (one of {', '.join(SYSTEM_NAMES)}, or "
                         "package.module:ClassName)")
    cls = _system_class(args.system)
    params = {}
    if args.mode is not None:
        params["mode"] = Mode.parse(args.mode)
    try:
        system = cls(**params)
    except TypeError as err:  # a user class whose fields have no defaults
        raise ValueError(f"--system {args.system} cannot be built from the command line: {err}") from None
    normalisation_from_args(args, system)  # a bad --angle-alpha-factor is refused before any work
    return checked_system(system, args.system)


def describe_system(system) -> str:
    """A shipped system's name, else its class's import path."""
    from reachjax.systems import import_path, is_shipped

    return system.name if is_shipped(type(system)) else import_path(type(system))


def check_flags_against(args, system, where, *, flags=("system", "mode")) -> None:
    """A ``--system`` or ``--mode`` that contradicts ``system`` (what ``where`` records) is an
    error naming the flag and both values (a contradicting ``--angle-alpha-factor`` is refused by
    ``load_value_model``, which compares the normalisation with the checkpoint's)."""
    from reachjax.modes import Mode

    spec = getattr(args, "system", None)
    if "system" in flags and spec is not None and _system_class(spec) is not type(system):
        raise ValueError(f"--system {spec} contradicts {where}, which records the system {describe_system(system)}; "
                         "omit --system to use it")
    mode = getattr(args, "mode", None)
    if "mode" in flags and mode is not None and Mode.parse(mode) is not Mode.parse(system.mode):
        raise ValueError(f"--mode {mode} contradicts {where}, which records mode {Mode.parse(system.mode)}; "
                         "omit --mode to use it")


def checkpoint_system(args):
    """The system of ``--checkpoint``: the one it records (the flags must agree with it), or,
    for a DeepReach ``.pth`` without settings, the one the flags describe."""
    from reachjax.training.loading import recorded_system
    from reachjax.zoo import resolve_checkpoint

    path = resolve_checkpoint(args.checkpoint)
    if not path.exists():
        raise FileNotFoundError(f"--checkpoint {path} does not exist")
    found = recorded_system(path)
    if found is None:
        if args.system is None:
            raise ValueError(f"--checkpoint {path} is a DeepReach .pth without a settings file, which does not "
                             "record its system; pass --system (and --mode, --angle-alpha-factor)")
        return system_from_args(args)
    system, where = found
    check_flags_against(args, system, where)
    return checked_system(system, None)


def normalisation_from_args(args, system):
    """The network normalisation ``--angle-alpha-factor`` asks for (``None`` without the flag:
    the checkpoint's own, or the system's default)."""
    if getattr(args, "angle_alpha_factor", None) is None:
        return None
    from reachjax.value.normalisation import default_normalisation

    return default_normalisation(system, angle_alpha_factor=args.angle_alpha_factor)


def consent(args):
    """Import paths that files record are imported with ``--trust-run``, or when ``--system``
    gives the same path (``reachjax.systems.allow_recorded_imports``)."""
    import contextlib

    spec = getattr(args, "system", None)
    trust, paths = bool(getattr(args, "trust_run", False)), (spec,) if spec and ":" in spec else ()
    if not (trust or paths):
        return contextlib.nullcontext()  # the default; imports no JAX
    from reachjax.systems.registry import allow_recorded_imports

    return allow_recorded_imports(trust=trust, paths=paths)
