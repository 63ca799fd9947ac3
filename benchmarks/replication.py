"""The pre-registered replication's endpoint (docs/replication.md) from the run summaries.

Reads ``runs/<study>_seed<s>/results.json`` for each study and seed (``make <study> SEED=s
REFIT_SEEDS=3``), computes ``reachjax.study.replication.endpoint`` and writes one JSON with
every seed's row, the mean paired difference, its one-sided 95% lower bound, the paired
t-test and the sign test.

Usage: ``python -m benchmarks.replication [--runs runs] [--seeds 10-17]
[--studies multivehicle,dubins3d,rocket_landing,rocket_landing_nogo]
[--out benchmarks/results/replication.json]``; ``--table docs/runs`` prints the table rows of the
summaries there (docs/replication.md's table of completed runs) and stops.
"""

from __future__ import annotations

import argparse
import time

from experiments.targets import STUDY_TARGETS, study_target
from reachjax.study.replication import endpoint, read_summaries, seed_row


def _seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def _volume(row: dict) -> str:
    if row.get("k") is None:  # nothing certified or an empty set
        return f"{row['volume']:.4f}"
    return f"{row['volume']:.4f} (k {row['k']} / n {row['n']:,})"


def table_row(summary: dict, link: str) -> str:
    """One run's row of docs/replication.md's table of completed runs (markdown), from its
    ``results.json`` summary: the starting tube, each refit seed's adjusted tube with their mean,
    ``D_s``, the two-tube report and the summary's link."""
    row = seed_row(summary)
    spread = summary.get("adjusted_spread")
    adjusted = ", ".join(f"{v:.4f}" for v in row.adjusted)
    if spread:
        adjusted += f" (mean {row.adjusted_mean:.4f})"
    reported = summary.get("reported") or {}
    pick = {"baseline": "the starting tube", "adjusted": "the refit tube"}.get(reported.get("tube"), "?")
    return (f"| {summary['study']} | {row.seed} | {_volume(summary['baseline'])} | {adjusted} | "
            f"{row.difference:+.4f} | {pick}, {reported.get('volume', float('nan')):.4f} | [`{link}`]({link}) |")


def main(argv=None) -> dict:
    from benchmarks._machine import command_line, write_report
    from reachjax.util.provenance import cpu_model

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", default="runs")
    parser.add_argument("--seeds", default="10-17")
    parser.add_argument("--studies", default=",".join(STUDY_TARGETS))
    parser.add_argument("--out", default="benchmarks/results/replication.json")
    parser.add_argument("--table", metavar="DIR", default=None,
                        help="print the markdown rows of the run summaries DIR/<target>_seed<s>.json that exist "
                             "(docs/runs), with no endpoint, and stop")
    args = parser.parse_args(argv)
    targets = {}
    for study in args.studies.split(","):  # every name checked before any study is read
        try:
            targets[study] = study_target(study)
        except ValueError as error:
            raise SystemExit(f"error: --studies: {error}") from None
    if args.table is not None:
        rows = []
        for target in targets.values():
            for s in _seeds(args.seeds):
                path = target.run_dir(args.table, s).with_suffix(".json")  # docs/runs/<target>_seed<s>.json
                if path.is_file():
                    rows.append(table_row(read_summaries([path])[0], f"runs/{path.name}"))
        print("\n".join(rows))
        return {"rows": rows}
    started = time.time()
    paths = {study: [target.run_dir(args.runs, s) / "results.json" for s in _seeds(args.seeds)]
             for study, target in targets.items()}
    for study, study_paths in paths.items():  # every summary found before any endpoint is printed
        missing = [str(p) for p in study_paths if not p.is_file()]
        if missing:
            raise SystemExit(f"error: missing run summaries for {study}: {', '.join(missing)}")
    results = {}
    for study, study_paths in paths.items():
        result = endpoint(study, read_summaries(study_paths))
        results[study] = result.to_json()
        print(f"{study}: mean difference {result.mean_difference:+.4f} (one-sided 95% lower bound "
              f"{result.lower_bound:+.4f}; t-test p {result.t_p_value:.3g}; sign test {result.sign_positive}+ / "
              f"{result.sign_negative}- p {result.sign_p_value:.3g}); gain shown: {result.gain_shown}")
    report = {"command": command_line("benchmarks.replication", argv), "settings": vars(args),
              "endpoints": results, "cpu_model": cpu_model()}
    return write_report(args.out, report, started=started)


if __name__ == "__main__":
    main()
