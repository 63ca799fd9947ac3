"""The parser of ``python -m reachjax`` and ``main``: one command run, its errors turned into
one ``error:`` line and an exit status (0 ok, 1 training diverged, 2 user error, 130 interrupted)."""

from __future__ import annotations

import argparse
import logging
import sys

from reachjax.cli.certify import add_certify_parser
from reachjax.cli.export import add_export_parser
from reachjax.cli.grid import add_compare_parser, add_ground_truth_parser
from reachjax.cli.pretrained import add_pretrained_parser
from reachjax.cli.rollout import add_rollout_parser
from reachjax.cli.systems import check_system_arguments, consent
from reachjax.cli.train import add_train_parser
from reachjax.cli.verify import add_verify_parser

#: The sub-commands, in the order ``--help`` lists them.
COMMANDS = (add_rollout_parser, add_certify_parser, add_verify_parser, add_train_parser, add_ground_truth_parser,
            add_compare_parser, add_pretrained_parser, add_export_parser)


def _os_error(err: OSError) -> str:
    """``No space left on device: PATH (ENOSPC)``: one line naming the file where known."""
    import errno

    what = err.strerror or str(err) or type(err).__name__
    where = f": {err.filename}" if err.filename else ""
    name = None if err.errno is None else errno.errorcode.get(err.errno)
    code = f" ({name})" if name else ""
    return f"{what}{where}{code}".replace("\n", " ")


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one ``error:`` line (exit status 2), no usage dump."""

    def error(self, message):
        self.exit(2, f"error: {self.prog}: {message} (see {self.prog} --help)\n".replace("\n", " ").rstrip() + "\n")


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command (``args.run(args)`` runs the chosen one)."""
    parser = _Parser(
        prog="python -m reachjax",
        description="Neural Hamilton-Jacobi reachability with scenario/conformal guarantees.")
    from reachjax import __version__

    parser.add_argument("--version", action="version", version=f"reachjax {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)
    for add in COMMANDS:
        add(sub)
    return parser


def _training_diverged() -> tuple[type[BaseException], ...]:
    """``(reachjax.training.runner.TrainingDiverged,)`` once a command has imported it, else ``()``
    (evaluated when an exception is matched, so that parsing imports no JAX)."""
    runner = sys.modules.get("reachjax.training.runner")
    return (runner.TrainingDiverged,) if runner is not None else ()


class _StderrHandler(logging.Handler):
    """The library's warnings as ``warning: ...`` lines on the current ``sys.stderr``."""

    def emit(self, record: logging.LogRecord) -> None:
        print(f"{record.levelname.lower()}: {record.getMessage()}", file=sys.stderr)


def _log_to_stderr() -> None:
    logger = logging.getLogger("reachjax")
    if not any(isinstance(h, _StderrHandler) for h in logger.handlers):
        logger.addHandler(_StderrHandler(logging.WARNING))


def main(argv=None) -> int:
    """Run one command; returns the exit status (0 ok, 1 training diverged, 2 user error)."""
    _log_to_stderr()
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        check_system_arguments(args)
        with consent(args):
            status = args.run(args)
    except _training_diverged() as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except (ValueError, FileNotFoundError, ImportError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # a full disk, a refused permission: nothing half-written is left
        print(f"error: {_os_error(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted: what was done is saved; rerun with --resume to continue ({args.command})",
              file=sys.stderr)
        return 130
    return status if isinstance(status, int) else 0
