"""Worker for tests/simulate/test_parallel.py: one process of a (possibly multi-process) sharded run.

``python tests/parallel_worker.py --devices D --out OUT.npz [--num-processes P --process-id I
--port PORT]`` simulates ``D`` CPU devices in this process (the flag must be set before
jax is imported, hence a separate process), runs the fixed small problems below and a
``verify`` of a shipped dubins3d network on every device (twice: the second resumes from
the rollout cache that only process 0 writes, under ``CACHE/p<process id>``) and, on
process 0, writes every result array to ``OUT.npz``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

PROBLEMS = [("air3d", "avoid", 0.0), ("rocket_landing_nogo", "reach_avoid", None)]


def save_params(path) -> None:
    """Random 2x32 SIRENs for ``PROBLEMS``, made once by the test (flax init is slow per process)."""
    import jax
    import numpy as np

    from reachjax.systems import make_system
    from reachjax.value.base import ValueModel

    arrays = {}
    for name, mode, _ in PROBLEMS:
        params = ValueModel(make_system(name, mode), 32, 2).init(jax.random.PRNGKey(1))
        for layer, leaves in params["params"].items():
            for leaf, value in leaves.items():
                arrays[f"{name}_{mode}/{layer}/{leaf}"] = np.asarray(value)
    np.savez(path, **arrays)


def load_params(path, tag):
    import jax.numpy as jnp
    import numpy as np

    tree = {}
    with np.load(path) as data:
        for key in data.files:
            prefix, layer, leaf = key.split("/")
            if prefix == tag:
                tree.setdefault(layer, {})[leaf] = jnp.asarray(data[key])
    return {"params": tree}


def _verify_everywhere(cache) -> dict:
    """``verify`` on every device, from nothing and again from its rollout cache: the result's
    JSON without its provenance and timings, what served it, and the cache's file count."""
    import json

    import numpy as np

    import reachjax as rj

    value = rj.pretrained("dubins3d_poor_avoid")
    settings = rj.VerifySettings(n=300, epsilon=0.05, beta=1e-3, volume_samples=4096, iterative_rounds=1, seed=5)
    out = {}
    for run in ("fresh", "resumed"):
        result = rj.verify(value, settings, rollout_settings=rj.RolloutSettings(dt=0.02, chunk_size=64),
                           progress=False, engine=rj.Engine.on("all"), cache_dir=cache, cache_block=128)
        data = {k: v for k, v in result.to_json().items() if k not in ("provenance", "timings")}
        out[f"verify/{run}"] = np.asarray(json.dumps(data, sort_keys=True))
        out[f"verify/{run}_cache_files"] = np.int64(len(list(Path(cache).glob("*.npz"))))
    out["verify/served_by"] = np.asarray(json.dumps(result.provenance["served_by"], sort_keys=True))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--devices", type=int, default=1)
    parser.add_argument("--num-processes", type=int, default=1)
    parser.add_argument("--process-id", type=int, default=0)
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--params", required=True, help="npz of network parameters (see save_params)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.devices}"
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    import jax
    import numpy as np

    from reachjax.simulate import parallel
    from reachjax.simulate.rollouts import RolloutSettings
    from reachjax.systems import make_system
    from reachjax.value.base import ValueModel

    if args.num_processes > 1:
        parallel.initialize_distributed(f"127.0.0.1:{args.port}", args.num_processes, args.process_id,
                                        initialization_timeout=60)
    assert jax.device_count() == args.devices * args.num_processes, jax.devices()

    results = {"device_count": np.int64(jax.device_count()), "process_count": np.int64(jax.process_count())}
    settings = RolloutSettings(dt=0.01, horizon=0.3, chunk_size=8)
    key = jax.random.PRNGKey(7)
    for name, mode, delta in PROBLEMS:
        system = make_system(name, mode)
        model = ValueModel(system, hidden_features=32, num_hidden_layers=2)
        tag = f"{name}_{mode}"
        value = model.bind(load_params(args.params, tag))
        out = parallel.sample_and_count(value, key, 45, settings, delta=delta)
        for field, array in out.as_dict().items():
            results[f"{tag}/{field}"] = np.asarray(array)
        counts = parallel.sample_and_count(value, key, 45, settings, delta=delta, return_arrays=False)
        results[f"{tag}/k_counts_only"] = np.int64(counts.k)
        if delta is not None:  # the early-exit path (once: each path is one more compilation)
            ee = parallel.sample_and_count(value, key, 45, settings, delta=delta, early_exit=True,
                                           prune_unreachable=True)
            results[f"{tag}/k_early_exit"] = np.int64(ee.k)
            results[f"{tag}/unsafe_early_exit"] = ee.unsafe
    results.update(_verify_everywhere(Path(args.out).with_suffix("") / f"p{jax.process_index()}"))
    if jax.process_index() == 0:
        from reachjax.util.files import atomic_save_npz

        atomic_save_npz(args.out, **results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
