"""The command line every study shares: ``python -m experiments.<study> [--preset P] [--seed S] ...``.

The pipeline itself is ``reachjax.study.pipeline.run_study``; a study module only builds its
``reachjax.study.pipeline.Study`` from presets.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import logging
import shlex
import sys
from pathlib import Path

from reachjax.cli import devices_arg, parse_count
from reachjax.study.pipeline import SliceSpec, Study, run_study
from reachjax.util.limits import check_refit_seeds
from reachjax.util.provenance import command_line

__all__ = ["SliceSpec", "Study", "study_main"]

REPO_ROOT = Path(__file__).resolve().parents[1]


def default_out_name(name: str, preset: str) -> str:
    """``runs/<name>`` for ``quick`` and ``paper``, ``runs/<name>_<preset>`` for the others (so a
    ``smoke`` or ``paper-eps`` run never resumes into a quick run's directory)."""
    return name if preset in ("quick", "paper") else f"{name}_{preset}"


def _log_to_stdout() -> None:
    """The study's messages (INFO: progress notes and the summary table) on stdout, warnings on stderr."""
    logger = logging.getLogger("reachjax")
    if not logger.handlers:
        out = logging.StreamHandler(sys.stdout)
        out.addFilter(lambda record: record.levelno < logging.WARNING)
        err = logging.StreamHandler(sys.stderr)
        err.setLevel(logging.WARNING)
        err.setFormatter(logging.Formatter("warning: %(message)s"))
        logger.addHandler(out)
        logger.addHandler(err)
        logger.setLevel(logging.INFO)


def _command_line(build, argv) -> str | None:
    """``python -m experiments.<study> <arguments>``: what ran, for the study's summary (None if unknown)."""
    spec = getattr(sys.modules["__main__"], "__spec__", None)
    if argv is None and spec is not None:  # run as ``python -m experiments.<study>``: what ran
        return command_line(spec.name, None)
    if argv is None and sys.argv[0].endswith(".py"):  # run as ``python experiments/<study>.py``
        return shlex.join(["python", *sys.argv])
    # called from Python: the module that defines ``build``; a partial or a callable object has none
    if not inspect.isfunction(build) or build.__module__ == "__main__":
        return None
    return command_line(build.__module__, argv)


def study_main(build, argv=None):
    """Command line of one study: ``--preset quick|paper|paper-eps|smoke``, ``--out``, ``--checkpoint``, ``--seed``."""
    parser = argparse.ArgumentParser(description=build.__doc__)
    parser.add_argument("--preset", choices=["quick", "paper", "paper-eps", "smoke"], default="quick")
    parser.add_argument("--out", default=None, help="output directory (default runs/<study>)")
    parser.add_argument("--checkpoint", default=None,
                        help="start from this DeepReach .pth or reachjax run instead of the default")
    parser.add_argument("--seed", type=int, default=None,
                        help="seed of every random stream: labels, refit, verifications, falsifier "
                             "(default: the preset's, 0)")
    parser.add_argument("--no-falsify", action="store_true", help="skip the counterexample search")
    parser.add_argument("--falsifier-labels", action="store_true",
                        help="refit on the falsifier's counterexamples too, in place of as many uniform labels")
    parser.add_argument("--refit-seeds", default=None, metavar="K",
                        help="refit the same labels K times (refit seeds 0..K-1) and certify each adjusted tube: "
                             "the adjusted volume's mean and range (default 1)")
    parser.add_argument("--devices", default=None, type=devices_arg, metavar="N|all",
                        help="run verifications, labels and the falsifier's confirmations on the first N local "
                             "devices or on all (default: the default device); results do not depend on it")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    refit_seeds = None
    if args.refit_seeds is not None:  # refused before the study is built
        try:
            refit_seeds = check_refit_seeds(parse_count(args.refit_seeds, "--refit-seeds"), name="--refit-seeds")
        except ValueError as err:
            parser.error(str(err))
    study = build(args.preset, checkpoint=args.checkpoint)
    if args.seed is not None:
        study = study.with_seed(args.seed)
    if args.refit_seeds is not None:
        study = dataclasses.replace(study, refit_seeds=refit_seeds)
    if args.devices is not None:
        study = dataclasses.replace(study, devices=args.devices)
    if args.no_falsify:
        study = dataclasses.replace(study, falsify=None)
    if args.falsifier_labels:
        if study.falsify is None:
            parser.error("--falsifier-labels needs the falsifier (drop --no-falsify)")
        study = dataclasses.replace(study, falsifier_labels=True)
    out = args.out or str(REPO_ROOT / "runs" / default_out_name(study.name, args.preset))
    try:
        _log_to_stdout()
        run_study(study, out, progress=not args.no_progress, command=_command_line(build, argv))
    except KeyboardInterrupt:
        print(f"interrupted: every finished step is saved in {out}; rerun the same command to resume",
              file=sys.stderr)
        raise SystemExit(130) from None
    except ValueError as err:  # bad settings, a directory in use, another run's files
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None
