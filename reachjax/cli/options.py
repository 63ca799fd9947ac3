"""What several commands share: the choices (plain copies of the library's, so parsing imports
no JAX; ``tests/test_startup.py`` pins them), argument types, the system and checkpoint options,
and the JSON printer."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Callable, Mapping
from typing import Any

#: ``reachjax.systems.SHIPPED_SYSTEMS`` (the shipped systems), without importing JAX.
SYSTEM_NAMES = ("air3d", "dubins3d", "dubins3d_wind", "dubins_pair", "multivehicle", "rocket_landing",
                "rocket_landing_nogo")
#: ``reachjax.certificates.procedures.FINAL_CERTIFICATES``.
FINAL_CERTIFICATES = ("auto", "sequence_or_bonferroni", "fixed_sequence", "adaptive_sequence", "split", "bonferroni",
                      "best_of", "recertify")
#: ``reachjax.search.falsifier.FALSIFY_METHODS``.
FALSIFY_METHODS = ("gradient", "finite_difference", "cross_entropy", "uniform")
#: ``reachjax.training.deepreach.TRAIN_PRESETS``.
TRAIN_PRESETS = ("quick", "paper")
#: ``reachjax.value.base.BOUNDARIES``.
BOUNDARIES = ("soft", "exact")
#: ``reachjax.grid.solve.ACCURACIES``.
ACCURACIES = ("low", "medium", "high", "very_high")
#: ``reachjax.systems.ENTRY_POINT_GROUP``.
ENTRY_POINT_GROUP = "reachjax.systems"
#: ``reachjax.modes.Mode`` values.
MODES = ("avoid", "reach", "reach_avoid")

CHECKPOINT_HELP = ("DeepReach .pth file, a reachjax training run directory, or pretrained:NAME for a network "
                   "shipped with reachjax (see 'python -m reachjax pretrained')")
SYSTEM_HELP = (f"reachability problem: a shipped system ({', '.join(SYSTEM_NAMES)}; paper parameters as "
               "defaults), a name an installed package registers (entry points 'reachjax.systems'), or your "
               "own System subclass as package.module:ClassName (checked with reachjax.check_system)")
TRUST_HELP = ("import the system that the checkpoint's files name by import path (module:Class); without it "
              "only shipped names, installed entry points and the --system you give are resolved from files")


@dataclasses.dataclass(frozen=True)
class Option:
    """One ``add_argument`` call: its ``flags`` (``("--n",)``) and keyword ``options``."""

    flags: tuple[str, ...]
    options: Mapping[str, Any]

    def add_to(self, parser: argparse.ArgumentParser) -> None:
        parser.add_argument(*self.flags, **self.options)


def option(*flags: str, **options: Any) -> Option:
    """``option("--seed", type=int, default=0, help=...)``: an ``add_argument`` call kept as data."""
    return Option(flags, options)


def add_options(parser: argparse.ArgumentParser, options: tuple[Option, ...]) -> None:
    """Add ``options`` to ``parser`` in their order (the order ``--help`` lists them in)."""
    for opt in options:
        opt.add_to(parser)


def parse_count(text: str, name: str) -> int:
    """An integer count written as ``100``, ``1e7`` or ``3684118.0``, parsed exactly (no float)."""
    import decimal

    try:
        value = decimal.Decimal(text.strip())
    except decimal.InvalidOperation:
        value = decimal.Decimal("NaN")
    if not value.is_finite() or value != value.to_integral_value():
        raise ValueError(f"{name} must be an integer count; got {text!r}")
    return int(value)


def count_arg(name: str) -> Callable[[str], int]:
    """argparse type: an integer count written as ``200000`` or ``1e6`` (``parse_count``)."""
    def parse(text):
        try:
            return parse_count(text, name)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None
    return parse


def positive_float(name: str) -> Callable[[str], float]:
    """argparse type: a positive finite number; the error names ``name``."""
    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number; got {text!r}") from None
        if not (value > 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"{name} must be a positive finite number; got {text}")
        return value
    return parse


def tube_times_arg(text: str) -> tuple[str, tuple[float, ...]]:
    """``--times``'s value: ``T_MIN:T`` (pooled) or ``T1,T2,...`` (per slice), as ``(form, times)``."""
    try:
        if ":" in text:
            low, high = text.split(":")
            return "pooled", (float(low), float(high))
        return "per_slice", tuple(float(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected T_MIN:T (pooled) or T1,T2,... (per slice) in seconds; "
                                         f"got {text!r}") from None


def devices_arg(text: str) -> int | str:
    """``--devices``'s value: a positive integer or ``all`` (an argparse ``type``)."""
    if text == "all":
        return text
    try:
        count = int(text)
    except ValueError:
        count = 0
    if count < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer or 'all'; got {text!r}")
    return count


def checkpoint_arg(text: str) -> str:
    """``--checkpoint`` as given; a ``pretrained:NAME`` must name a shipped network."""
    from reachjax.zoo import resolve_checkpoint

    try:
        resolve_checkpoint(text)
    except (ValueError, FileNotFoundError) as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text


def add_trust_argument(parser: argparse.ArgumentParser) -> None:
    """``--trust-run``."""
    parser.add_argument("--trust-run", action="store_true", help=TRUST_HELP)


def add_system_arguments(parser: argparse.ArgumentParser, *, checkpoint: bool = True) -> None:
    """``--system``, ``--mode``, ``--angle-alpha-factor`` and (optionally) ``--checkpoint``."""
    recorded = "; default: the one the checkpoint records" if checkpoint else ""
    parser.add_argument("--system", default=None, metavar="NAME|MODULE:CLASS",
                        help=SYSTEM_HELP + (recorded + " (required for a .pth without settings)" if checkpoint
                                            else " (required)"))
    parser.add_argument("--mode", default=None, choices=MODES,
                        help="problem type; default: " + ("the checkpoint's, else " if checkpoint else "")
                             + "the system's first supported mode")
    parser.add_argument("--angle-alpha-factor", type=float, default=None, metavar="A",
                        help="network normalisation: angles are normalised by A*pi in the network input "
                             "(DeepReach 'expert' models: 1.2, 'poor': 1.0); default: the checkpoint's "
                             "settings, else the system's")
    if checkpoint:
        parser.add_argument("--checkpoint", required=True, metavar="PATH", type=checkpoint_arg, help=CHECKPOINT_HELP)
        add_trust_argument(parser)


def print_json(data) -> None:
    """``data`` (``to_json``-able) as indented JSON on stdout."""
    from reachjax.util.files import to_json

    print(json.dumps(to_json(data), indent=2))
