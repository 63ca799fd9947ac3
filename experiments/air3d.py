"""Disturbed systems against their grid game: ``make air3d`` (Air3D) and ``make dubins3d-wind``.

``python -m experiments.air3d [--system air3d|dubins3d_wind] [--preset quick|smoke] [--seed S] [--out DIR]``;
``python -m experiments.air3d --table SUMMARY.json ...`` prints the results table of docs/results.md.
trains the value (the shortened quick training preset), solves the grid game's truth, certifies
under each disturbance model, checks every certified set against the grid truth on
20,000 uniform states (quick), certifies the tube per slice and draws the certified sets over the
grid BRT; ``DIR/summary.json`` holds the results (``reachjax.study.disturbed``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from experiments.common import REPO_ROOT, _log_to_stdout
from reachjax.study.disturbed import (
    DISTURBANCE_MODELS,
    DISTURBED_PRESETS,
    DISTURBED_SLICES,
    DisturbedStudy,
    run_disturbed_study,
)


def build(preset: str, system: str = "air3d", checkpoint: str | None = None,
          disturbances: tuple[str, ...] = ("learned", "adversarial")) -> DisturbedStudy:
    """The study of ``system`` at ``preset`` (``smoke``: seconds; ``quick``: two CPU cores)."""
    return DisturbedStudy.preset(preset, system, checkpoint, disturbances)


def table(paths) -> str:
    """The markdown table of docs/results.md from run summaries (``summary.json`` files)."""
    lines = ["| system | seed | disturbance | certified level | k / n | epsilon | certified volume | "
             "truly unsafe (grid) | 95% interval | learned set: truly unsafe |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for path in paths:
        data = json.loads(Path(path).read_text())
        seed = data["settings"]["verify"]["seed"]
        for row in data["rows"]:
            c, u, l0 = row["certificate"], row["truly_unsafe"], row["learned_set_truly_unsafe"]
            level = "nothing certified" if not c["certified"] else f"{c['level']:.4f}"
            counts = "-" if not c["certified"] else f"{c['k']} / {c['n']:,}"
            eps = "-" if c["epsilon"] is None else f"{c['epsilon']:g}"
            truth = "-" if u is None else f"{u['count']:,} / {u['n']:,} = {u['fraction']:.2e}"
            interval = "-" if u is None else f"[{u['lower']:.2e}, {u['upper']:.2e}]"
            learned = "-" if l0 is None else f"{l0['count']:,} / {l0['n']:,} = {l0['fraction']:.2e}"
            lines.append(f"| {data['study']} | {seed} | {row['disturbance']} | {level} | {counts} | {eps} | "
                         f"{c['volume']['estimate']:.4f} | {truth} | {interval} | {learned} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    if argv is None and sys.argv[1:2] == ["--table"]:
        print(table(sys.argv[2:]))
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--system", choices=sorted(DISTURBED_SLICES), default="air3d")
    parser.add_argument("--preset", choices=sorted(DISTURBED_PRESETS), default="quick")
    parser.add_argument("--seed", type=int, default=None, help="seed of the certificates and the truth check")
    parser.add_argument("--disturbances", default="learned,adversarial",
                        help=f"comma-separated disturbance models, of {', '.join(DISTURBANCE_MODELS)}")
    parser.add_argument("--checkpoint", default=None, help="certify this run or .pth instead of training")
    parser.add_argument("--out", default=None, help="output directory (default runs/<system>[_smoke])")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    try:
        study = build(args.preset, args.system, args.checkpoint, tuple(args.disturbances.split(",")))
    except ValueError as err:
        parser.error(str(err))
    if args.seed is not None:
        study = study.with_seed(args.seed)
    out = args.out or str(REPO_ROOT / "runs" / (args.system if args.preset == "quick" else f"{args.system}_smoke"))
    _log_to_stdout()
    try:
        result = run_disturbed_study(study, out, progress=not args.no_progress)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for row in result.rows:
        c, u = row.certificate, row.truly_unsafe
        truth = "-" if u is None else f"{u.count}/{u.n} = {u.fraction:.2e} [{u.lower:.2e}, {u.upper:.2e}]"
        print(f"{row.disturbance}: certified {c.certified} level {c.level} k {c.k} n {c.n} epsilon {c.epsilon} "
              f"volume {c.volume.estimate:.4f}; truly unsafe {truth}")
    print(f"summary: {out}/summary.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
