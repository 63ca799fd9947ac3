"""The refit gate replayed on given cost labels: which checkpoint it keeps and what each tube certifies.

Runs the study's refit and certificate steps (docs/method.md §7) of today's code on a cost-label
file written by an earlier run, so an earlier run's outcome can be compared with today's rule on
the very same labels: the starting tube certified at ``beta / 2`` (its sweep samples and first
iterative round from the labels, as in a study), the refit (only refit checkpoints compete,
selected on the labels' validation split, stopped by patience or the step budget), the refit tube
certified at ``beta / 2`` on fresh samples, and the two-tube choice at ``beta``. The streams of
the certificates are today's ``(seed, stream name)`` streams of ``--seed``.

Usage: ``python -m benchmarks.gate_replay --labels runs/seed2/labels.npz [--study multivehicle]
[--preset quick] [--seed 2] [--work runs/gate_replay] [--out benchmarks/results/gate_replay.json]``. The held-out
seed-2 labels (checksum ``d5b546a1c9fe``) are written by ``make multivehicle SEED=2`` at commit
``1b904fd`` (its ``runs/multivehicle_seed2/labels.npz``; the run may be stopped once that file
exists).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from experiments.targets import STUDY_TARGETS
from reachjax.study import steps as study_steps
from reachjax.study.pipeline import policy_for, tree_checksum
from reachjax.training import refit as outlier_adjusted
from reachjax.util.safe_load import load_npz
from reachjax.verification import verify


def read_labels(path: Path) -> tuple[outlier_adjusted.Labels, str | None]:
    """The four label arrays of a study's ``labels.npz`` and its ``meta`` entry (as stored, or None).

    Read with the bounded loader (no pickles, no inflation past its limit). Unlike a study's own
    labels step, the stored settings are not compared with today's: the point is to replay labels
    an earlier commit wrote, whose settings may differ. What identifies them is the checksum of
    the arrays (``tree_checksum``), and the report records it beside the stored ``meta``."""
    data = load_npz(path, outlier_adjusted.LABEL_FIELDS, what="cost labels file")
    meta = str(data["meta"]) if "meta" in data else None
    arrays = {name: np.asarray(data[name]) for name in outlier_adjusted.LABEL_FIELDS}
    return outlier_adjusted.Labels.from_dict(arrays), meta


def certificate_row(result, beta: float) -> dict:
    """Level, ``k``, ``n``, epsilon and the certified volume with its interval of one verification."""
    cert = result.certificate
    volume = cert.volume
    return {"certified": cert.certified, "level": cert.level, "k": cert.k, "n": cert.n, "epsilon": cert.epsilon,
            "beta": beta,
            "volume": volume.estimate, "volume_interval": [volume.low, volume.high],
            "learned_volume": result.learned_volume.estimate}


def main(argv=None) -> dict:
    from benchmarks._machine import write_report

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--labels", type=Path, required=True, help="a study's labels.npz")
    parser.add_argument("--study", choices=sorted(STUDY_TARGETS), default="multivehicle")
    parser.add_argument("--preset", choices=["smoke", "quick"], default="quick", help="the study's sizes")
    parser.add_argument("--seed", type=int, default=2, help="the study seed of the certificates' streams")
    parser.add_argument("--work", type=Path, default=Path("runs/gate_replay"), help="refit checkpoints (resumable)")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "gate_replay.json")
    args = parser.parse_args(argv)
    started = time.time()
    study = STUDY_TARGETS[args.study].build(args.preset).with_seed(args.seed)
    labels, labels_meta = read_labels(args.labels)
    policy = policy_for(study, args.work, progress=False)
    half = study_steps.half_beta(study.verify)
    seconds = {}

    t0 = time.perf_counter()
    baseline = verify(policy, half, set_value=policy, rollout_settings=study.rollout,
                      box_rollouts=study_steps.box_rollouts(study, labels))
    seconds["verify_baseline"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    refit = outlier_adjusted.retrain(policy, labels, study.retrain, args.work / "retrain")
    seconds["retrain"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    adjusted = verify(policy, dataclasses.replace(half, iterative_rounds=0), set_value=refit.value,
                      rollout_settings=study.rollout)
    seconds["verify_adjusted"] = time.perf_counter() - t0
    choice = study_steps.two_tube_choice(baseline, adjusted, study.verify.beta)

    report = {
        "benchmark": "gate_replay", "study": args.study, "preset": args.preset,
        "seed": args.seed, "labels": str(args.labels),
        "labels_checksum": tree_checksum(labels.as_dict())[:12], "labels_meta": labels_meta,
        "num_train": len(labels.train_costs),
        "num_val": len(labels.val_costs), "retrain_settings": dataclasses.asdict(study.retrain),
        "verify_settings_per_tube": dataclasses.asdict(half),
        "refit": {"selected_step": refit.selected_step, "steps_run": refit.steps_run, "stopped": refit.stopped,
                  "history": refit.history},
        "baseline": certificate_row(baseline, half.beta), "adjusted": certificate_row(adjusted, half.beta),
        "reported": choice,
        "step_seconds": {k: round(v, 1) for k, v in seconds.items()},
    }
    report = write_report(args.out, report, started=started)
    print(f"{args.study} seed {args.seed}, labels {report['labels_checksum']}: refit kept step "
          f"{refit.selected_step} of {refit.steps_run} ({refit.stopped}); baseline "
          f"{report['baseline']['volume']:.4f} (k {report['baseline']['k']} / n {report['baseline']['n']}), "
          f"refit {report['adjusted']['volume']:.4f} (k {report['adjusted']['k']} / n {report['adjusted']['n']}) "
          f"at beta/2 each; reported: the {choice['tube']} tube", flush=True)
    return report


if __name__ == "__main__":
    main()
