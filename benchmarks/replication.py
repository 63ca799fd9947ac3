"""The pre-registered replication's endpoint (docs/replication.md) from the run summaries.

Reads ``runs/<study>_seed<s>/results.json`` for each study and seed (``make <study> SEED=s
REFIT_SEEDS=3``), computes ``reachjax.study.replication.endpoint`` and writes one JSON with
every seed's row, the mean paired difference, its one-sided 95% lower bound, the paired
t-test and the sign test.

Usage: ``python -m benchmarks.replication [--runs runs] [--seeds 10-17]
[--studies multivehicle,dubins3d,rocket_landing,rocket_landing_nogo]
[--out benchmarks/results/replication.json]``.
"""

from __future__ import annotations

import argparse
import time

from experiments.targets import STUDY_TARGETS, study_target
from reachjax.study.replication import endpoint, read_summaries


def _seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def main(argv=None) -> dict:
    from benchmarks._machine import write_report
    from reachjax.util.provenance import cpu_model

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", default="runs")
    parser.add_argument("--seeds", default="10-17")
    parser.add_argument("--studies", default=",".join(STUDY_TARGETS))
    parser.add_argument("--out", default="benchmarks/results/replication.json")
    args = parser.parse_args(argv)
    started = time.time()
    results = {}
    for study in args.studies.split(","):
        try:
            target = study_target(study)
        except ValueError as error:
            raise SystemExit(f"error: --studies: {error}") from None
        paths = [target.run_dir(args.runs, s) / "results.json" for s in _seeds(args.seeds)]
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            raise SystemExit(f"error: missing run summaries for {study}: {', '.join(missing)}")
        result = endpoint(study, read_summaries(paths))
        results[study] = result.to_json()
        print(f"{study}: mean difference {result.mean_difference:+.4f} (one-sided 95% lower bound "
              f"{result.lower_bound:+.4f}; t-test p {result.t_p_value:.3g}; sign test {result.sign_positive}+ / "
              f"{result.sign_negative}- p {result.sign_p_value:.3g}); gain shown: {result.gain_shown}")
    report = {"command": "python -m benchmarks.replication " + " ".join(argv or []), "settings": vars(args),
              "endpoints": results, "cpu_model": cpu_model()}
    return write_report(args.out, report, started=started)


if __name__ == "__main__":
    main()
