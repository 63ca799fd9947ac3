"""Quality and wall time of the ``quick`` training preset (issue 4's acceptance runs).

- ``dubins3d``: trains dubins3d avoid with the quick preset, soft and exact boundary, and
  compares each with the hj-reachability grid BRT (IoU, false-safe fraction, volumes);
- ``multivehicle``: trains the multivehicle quick preset and rolls out ``--rollouts``
  states drawn uniformly from its learned safe set ``{V >= 0}``: the violation rate.

Each training run lives in ``--runs/<name>`` and resumes (so an interrupted benchmark
continues); ``train_s`` is the wall time of this call's training (about 0 for a finished
run) and ``train_s_logged`` the ``elapsed_s`` of its last ``metrics.jsonl`` line, i.e. the
training call that finished it: the full training time for a run trained in one go. Long (about
45 minutes on 2 cores in total): not part of ``make bench``; run it alone, e.g.
``python -m benchmarks.training_quality --cases dubins3d``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

from reachjax.grid import metrics as grid_metrics
from reachjax.grid import solve as ground_truth
from reachjax.simulate.rollouts import rollout
from reachjax.simulate.sampling import SetSampler
from reachjax.systems import make_system
from reachjax.training.deepreach import preset_settings, train
from reachjax.util.files import atomic_write_json

HERE = Path(__file__).resolve().parent


def _train(system, settings, out):
    resumed = (out / "checkpoints").exists()
    start = time.perf_counter()
    result = train(system, settings, out, resume=True, progress=True)
    lines = (out / "metrics.jsonl").read_text().splitlines()
    logged = json.loads(lines[-1]).get("elapsed_s") if lines else None
    return result, {"train_s": round(time.perf_counter() - start, 1), "resumed": resumed,
                    # elapsed_s of the last logged step: the training call that finished the run
                    "train_s_logged": logged, "boundary": settings.boundary,
                    "steps": settings.num_steps, "numpoints": settings.numpoints,
                    "network": f"{settings.num_hidden_layers}x{settings.hidden_features}"}


def dubins3d_case(runs: Path, resolution: int) -> dict:
    system = make_system("dubins3d", "avoid")
    start = time.perf_counter()
    gt = ground_truth.solve_ground_truth(system, resolution)
    out = {"ground_truth": {"resolution": resolution, "solve_s": round(time.perf_counter() - start, 1),
                            "grid_brt_fraction": None}}
    for boundary in ("soft", "exact"):
        settings = dataclasses.replace(preset_settings("dubins3d", "avoid", "quick"), boundary=boundary)
        result, info = _train(system, settings, runs / f"dubins3d_quick_{boundary}")
        metrics = grid_metrics.compare(result.value, gt).to_json()
        out["ground_truth"]["grid_brt_fraction"] = metrics["grid_brt_fraction"]
        out[boundary] = {**info, **{k: metrics[k] for k in (
            "iou", "learned_brt_fraction", "grid_brt_fraction", "volume_error", "false_safe_fraction_of_box",
            "false_safe_fraction_of_grid_brt")}}
        print(f"dubins3d {boundary}: {out[boundary]}", flush=True)
    return out


def multivehicle_case(runs: Path, num_rollouts: int) -> dict:
    system = make_system("multivehicle")
    settings = preset_settings("multivehicle", None, "quick")
    result, info = _train(system, settings, runs / "multivehicle_quick")
    sampler = SetSampler(result.value, jax.random.PRNGKey(11), system.t_max)
    volume = float(np.mean(sampler.values(200_000) >= 0))
    states, _ = sampler.inside(0.0, num_rollouts, max_draws=100 * num_rollouts)
    start = time.perf_counter()
    unsafe = rollout(result.value, states, progress=True).unsafe
    out = {**info, "learned_volume": volume, "rollouts": num_rollouts, "violations": int(unsafe.sum()),
           "violation_rate": float(unsafe.mean()), "rollout_s": round(time.perf_counter() - start, 1)}
    print(f"multivehicle: {out}", flush=True)
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=HERE / "results" / "training_quality.json")
    parser.add_argument("--runs", type=Path, default=HERE.parent / "runs" / "training_quality")
    parser.add_argument("--cases", default="dubins3d,multivehicle", help="comma-separated: dubins3d, multivehicle")
    parser.add_argument("--resolution", type=int, default=101, help="grid points per axis of the ground truth")
    parser.add_argument("--rollouts", type=int, default=10_000, help="multivehicle rollouts from {V >= 0}")
    args = parser.parse_args(argv)
    cases = args.cases.split(",")
    unknown = sorted(set(cases) - {"dubins3d", "multivehicle"})
    if unknown:
        parser.error(f"unknown cases {unknown}; expected dubins3d and/or multivehicle")
    report = {"benchmark": "training_quality", "preset": "quick",
              "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "jax": jax.__version__,
                          "device": str(jax.devices()[0]), "loadavg_before": os.getloadavg()}}
    if args.out.exists():  # keep the other case's figures when only one is rerun
        report = {**json.loads(args.out.read_text()), **{k: report[k] for k in ("machine",)}}
    if "dubins3d" in cases:
        report["dubins3d"] = dubins3d_case(args.runs, args.resolution)
    if "multivehicle" in cases:
        report["multivehicle"] = multivehicle_case(args.runs, args.rollouts)
    report["machine"]["loadavg_after"] = os.getloadavg()
    atomic_write_json(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
