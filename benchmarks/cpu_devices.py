"""One XLA CPU device per core against one device with a two-thread pool.

``jax_num_cpu_devices = 2`` gives JAX two CPU devices on this machine's two cores. Rollouts
can then run two chunks at once, one per device (``parallel.sharded_rollout`` with
``per_device_chunk = B / 2``: the same chunk program on each device, so its costs are
bitwise those of ``rollout`` with ``chunk_size = B / 2``); work that runs on one device
(a training step) gets only that device's share of the thread pool. Each configuration
runs in a process of its own (the setting is fixed when the backend starts), the processes
alternating round by round:

- ``rollout``: multivehicle 3x512, dt 0.0025, ``--steps`` steps, the first ``B`` reference
  states; 1 device with ``rollout(chunk_size=B)`` (as ``benchmarks.peer_torch``) against
  2 devices with ``sharded_rollout(per_device_chunk=B/2)``;
- ``training``: one fused HJB-VI Adam step (``benchmarks.training_throughput.ours_step``) on
  1 device, with 1 and with 2 devices configured.

Per round the fastest of 3 calls; reported: median and min-max over rounds of seconds and of
the ratio ``one device / two devices`` (> 1: two devices are faster), and for rollouts how
many costs differ from the 1-device run.

Usage: ``python -m benchmarks.cpu_devices [--rounds 4] [--steps 100] [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

WORKLOADS = ("rollout:256", "rollout:2048", "training:512x8000", "training:128x4000")


def _fastest(fn, calls: int = 3) -> float:
    fn()
    best = float("inf")
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def worker(devices: int, workload: str, steps: int, costs_path: str) -> dict:
    """Time one workload in this process with ``devices`` CPU devices; rollout costs to ``costs_path``."""
    import jax

    jax.config.update("jax_num_cpu_devices", devices)
    import numpy as np

    kind, size = workload.split(":")
    if kind == "rollout":
        from benchmarks.peer_torch import REFERENCE
        from benchmarks.rollout_throughput import CHECKPOINT
        from reachjax.loading import load_value_model
        from reachjax.parallel import sharded_rollout
        from reachjax.rollout import RolloutSettings, rollout

        batch = int(size)
        model, params = load_value_model(CHECKPOINT)
        states = np.load(REFERENCE)["states"][:batch].astype(np.float32)
        settings = RolloutSettings(dt=0.0025, horizon=steps * 0.0025, chunk_size=batch)
        if devices == 1:
            def run():
                return rollout(model, params, states, settings)["costs"]
        else:
            def run():
                return sharded_rollout(model, params, states, settings, per_device_chunk=batch // devices)["costs"]
        np.save(costs_path, run())
        return {"seconds": _fastest(run)}
    from benchmarks.training_throughput import ours_step, workload_batch
    from reachjax.systems import make_system
    from reachjax.value import ValueModel

    hidden, points = (int(v) for v in size.split("x"))
    system = make_system("dubins3d")
    model = ValueModel(system, hidden_features=hidden, num_hidden_layers=3)
    step = ours_step(system, model, model.init(jax.random.PRNGKey(0)), *workload_batch(system, points))
    return {"seconds": _fastest(lambda: jax.block_until_ready(step()))}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--steps", type=int, default=100, help="rollout Euler steps of dt 0.0025")
    parser.add_argument("--workloads", default=",".join(WORKLOADS))
    parser.add_argument("--quick", action="store_true", help="rollout:256 and training:128x4000, 20 steps, 1 round")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "cpu_devices.json")
    parser.add_argument("--worker", nargs=4, metavar=("DEVICES", "WORKLOAD", "STEPS", "COSTS"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(int(args.worker[0]), args.worker[1], int(args.worker[2]), args.worker[3])))
        return {}
    if args.quick:
        args.rounds, args.steps, args.workloads = 1, 20, "rollout:256,training:128x4000"
    import numpy as np

    from benchmarks._machine import write_report
    from benchmarks._timing import spread

    load, results = os.getloadavg(), {}
    with tempfile.TemporaryDirectory() as tmp:
        for workload in args.workloads.split(","):
            seconds, differ = {1: [], 2: []}, []
            for _ in range(args.rounds):
                costs = {}
                for devices in (1, 2):
                    path = str(Path(tmp) / f"costs_{devices}.npy")
                    out = subprocess.run([sys.executable, "-m", "benchmarks.cpu_devices", "--worker", str(devices),
                                          workload, str(args.steps), path], check=True, capture_output=True, text=True)
                    seconds[devices].append(json.loads(out.stdout.strip().splitlines()[-1])["seconds"])
                    if workload.startswith("rollout"):
                        costs[devices] = np.load(path)
                if costs:
                    differ.append(int(np.sum(costs[1] != costs[2])))
            ratio = [a / b for a, b in zip(seconds[1], seconds[2])]
            results[workload] = {"one_device_s": spread(seconds[1]), "two_devices_s": spread(seconds[2]),
                                 "one_over_two": spread(ratio), **({"costs_differing": differ} if differ else {})}
            print(f"{workload:18s} 1 device {statistics.median(seconds[1]):.3f} s, 2 devices "
                  f"{statistics.median(seconds[2]):.3f} s, one/two {statistics.median(ratio):.3f} "
                  f"({min(ratio):.3f}-{max(ratio):.3f})" + (f", costs differing {differ}" if differ else ""),
                  flush=True)
    return write_report(args.out, {"benchmark": "cpu_devices", "rounds": args.rounds, "steps": args.steps,
                                   "results": results}, load_before=load)


if __name__ == "__main__":
    main()
