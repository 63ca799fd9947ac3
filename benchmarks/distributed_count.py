"""Sharded violation count (``reachjax.parallel.distributed_count``), one or many processes.

Draws ``n`` test-box samples of the multivehicle problem by per-sample ``fold_in`` keys,
rolls them out on every device of every process and counts violations (``psum`` over
the mesh). Process 0 writes the JSON summary (counts, throughput, device and process
counts) and, with ``--samples-out``, the per-sample arrays (npz).

Single process: ``python -m benchmarks.distributed_count [--quick]``.

Several processes (each runs the same command):

- SLURM: ``srun --ntasks=P [--ntasks-per-node=...] python -m benchmarks.distributed_count --distributed``
  (``jax.distributed.initialize()`` reads ``SLURM_*``; coordinator is the first node);
- by hand: ``REACHJAX_COORDINATOR=host0:12345 REACHJAX_NUM_PROCESSES=P REACHJAX_PROCESS_ID=i
  python -m benchmarks.distributed_count --distributed`` on each host ``i = 0..P-1``.

Simulated CPU devices per process: ``XLA_FLAGS=--xla_force_host_platform_device_count=D``.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from reachjax.zoo import pretrained_path

CHECKPOINT = pretrained_path("multivehicle_avoid")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path,
                        default=Path(__file__).parent / "results" / "distributed_count.json")
    parser.add_argument("--samples-out", type=Path, default=None, help="npz of per-sample arrays")
    parser.add_argument("--distributed", action="store_true",
                        help="call jax.distributed.initialize (SLURM or REACHJAX_* variables)")
    parser.add_argument("--n", type=int, default=2048)
    parser.add_argument("--per-device-chunk", type=int, default=256)
    parser.add_argument("--horizon", type=float, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--early-exit", action="store_true")
    parser.add_argument("--quick", action="store_true", help="n 128, chunk 64, 40 steps")
    args = parser.parse_args(argv)
    if args.quick:
        args.n, args.per_device_chunk, args.horizon = 128, 64, 0.1

    from reachjax import parallel

    if args.distributed:
        parallel.initialize_distributed()
    import jax

    from reachjax.io import atomic_write_json
    from reachjax.rollout import RolloutSettings
    from reachjax.systems import make_system
    from reachjax.value import ValueModel

    system = make_system("multivehicle")
    if CHECKPOINT.exists():
        from reachjax.deepreach_io import load_deepreach_model

        value = load_deepreach_model(CHECKPOINT, system)
    else:
        model = ValueModel(system, 512, 3)
        value = model.bind(model.init(jax.random.PRNGKey(0)))
    settings = RolloutSettings(horizon=args.horizon, chunk_size=args.per_device_chunk)
    key = jax.random.PRNGKey(args.seed)
    kwargs = dict(per_device_chunk=args.per_device_chunk, early_exit=args.early_exit,
                  return_arrays=args.samples_out is not None)
    # compile on a small stream (other indices), then time the real one
    parallel.distributed_count(value, key, args.per_device_chunk, settings, start_index=2 ** 31,
                               **kwargs)
    t0 = time.perf_counter()
    result = parallel.distributed_count(value, key, args.n, settings, out=args.samples_out, **kwargs)
    seconds = time.perf_counter() - t0
    report = {"benchmark": "distributed_count", "system": "multivehicle avoid", "n": result["n"],
              "k": result["k"], "seconds": seconds, "traj_per_s": args.n / seconds,
              "process_count": jax.process_count(), "device_count": jax.device_count(),
              "per_device_chunk": args.per_device_chunk, "early_exit": args.early_exit,
              "horizon": settings.resolve_horizon(system.t_max), "seed": args.seed,
              "loadavg": os.getloadavg()}
    if jax.process_index() == 0:
        atomic_write_json(args.out, report)
        print(f"k = {result['k']} of n = {result['n']} in {seconds:.1f} s on {jax.device_count()} devices "
              f"/ {jax.process_count()} processes; wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
