"""Sharded rollouts and counts: bitwise independent of device and process count.

Device counts are simulated with ``--xla_force_host_platform_device_count``, which must be
set before jax is imported, so each configuration runs ``tests/parallel_worker.py`` in a
subprocess (1, 2 and 4 devices; 2 processes of 2 devices on loopback through
``jax.distributed``). The in-process tests compare the sharded paths with ``rollout``.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from reachjax.cli import main
from reachjax.simulate.early_exit import early_exit_rollout
from reachjax.simulate.parallel import device_mesh, sample_and_count, sharded_early_exit_rollout, sharded_rollout
from reachjax.simulate.rollouts import RolloutSettings, rollout
from reachjax.systems import make_system
from reachjax.value.base import ValueModel

pytestmark = pytest.mark.slow  # every test here runs the pipeline or several processes


WORKER = Path(__file__).resolve().parents[1] / "parallel_worker.py"


TIMEOUT_S = 150


def _env():
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    env["PYTHONPATH"] = os.pathsep.join([str(WORKER.parents[1]), env.get("PYTHONPATH", "")])
    return env


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_workers(tmp_path, tag, devices, num_processes=1):
    out = tmp_path / f"{tag}.npz"
    params = tmp_path / "params.npz"
    port = _free_port()
    procs = []
    for pid in range(num_processes):
        cmd = [sys.executable, str(WORKER), "--devices", str(devices), "--params", str(params),
               "--out", str(out)]
        if num_processes > 1:
            cmd += ["--num-processes", str(num_processes), "--process-id", str(pid), "--port", str(port)]
        procs.append(subprocess.Popen(cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                      text=True))
    logs = []
    try:
        for p in procs:
            logs.append(p.communicate(timeout=TIMEOUT_S)[0])
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        pytest.fail(f"{tag}: workers did not finish within {TIMEOUT_S} s")
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, f"{tag} worker failed:\n{log[-4000:]}"
    with np.load(out) as data:
        return {**{name: data[name] for name in data.files}, "cache_root": np.asarray(str(out.with_suffix("")))}


@pytest.fixture(scope="module")
def worker_results(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("parallel")
    sys.path.insert(0, str(WORKER.parent))
    try:
        import parallel_worker
    finally:
        sys.path.remove(str(WORKER.parent))
    parallel_worker.save_params(tmp / "params.npz")
    return {
        "1 device": _run_workers(tmp, "d1", 1),
        "2 devices": _run_workers(tmp, "d2", 2),
        "4 devices": _run_workers(tmp, "d4", 4),
        "2 processes x 2 devices": _run_workers(tmp, "p2", 2, num_processes=2),
    }


def test_results_independent_of_device_and_process_count(worker_results):
    base = worker_results["1 device"]
    assert int(base["device_count"]) == 1
    for tag, res in worker_results.items():
        assert set(res) == set(base), tag
        for name in base:
            if name in ("device_count", "process_count", "verify/served_by", "cache_root") or name.endswith("_files"):
                continue
            np.testing.assert_array_equal(res[name], base[name], err_msg=f"{tag}: {name}")
    assert int(worker_results["4 devices"]["device_count"]) == 4
    multi = worker_results["2 processes x 2 devices"]
    assert int(multi["process_count"]) == 2 and int(multi["device_count"]) == 4
    for prefix in ("air3d_avoid", "rocket_landing_nogo_reach_avoid"):
        k = int(base[f"{prefix}/k"])
        assert 0 < k < 45  # both outcomes occur: the comparison can see a wrong count
        assert k == int(base[f"{prefix}/unsafe"].sum()) == int(base[f"{prefix}/k_counts_only"])
    assert int(base["air3d_avoid/k_early_exit"]) == int(base["air3d_avoid/k"])
    np.testing.assert_array_equal(base["air3d_avoid/unsafe_early_exit"], base["air3d_avoid/unsafe"])


def test_verify_is_the_same_on_every_device_and_process_count(worker_results):
    """The whole ``verify`` (samples, early-exit rollouts, sweep, certificates, iterative
    round) on 1, 2, 4 devices and 2 processes: the same result, saying what served it; a
    rerun resumes from the cache that only process 0 wrote."""

    served = {tag: json.loads(str(res["verify/served_by"])) for tag, res in worker_results.items()}
    assert [(s["devices"], s["processes"]) for s in served.values()] == [(1, 1), (2, 1), (4, 1), (4, 2)]
    assert all(s["engine"] == "sharded" for s in served.values())
    base_json = worker_results["1 device"]["verify/fresh"]
    base = json.loads(str(base_json))
    cert = base["certificate"]
    assert cert["certified"] and cert["k"] >= 1 and base["baseline"]["rounds"] == 1
    for tag, res in worker_results.items():
        assert str(res["verify/fresh"]) == str(res["verify/resumed"]) == str(base_json), tag
        # process 0 wrote the cache (the results come from it); process 1's directory stays empty
        assert int(res["verify/fresh_cache_files"]) == int(res["verify/resumed_cache_files"]) > 0, tag
    cache = Path(str(worker_results["2 processes x 2 devices"]["cache_root"]))
    assert list((cache / "p1").glob("*.npz")) == [] and list((cache / "p0").glob("*.npz"))


@pytest.fixture(scope="module")
def small():
    system = make_system("dubins3d", "reach")
    model = ValueModel(system, hidden_features=32, num_hidden_layers=2)
    value = model.bind(model.init(jax.random.PRNGKey(1)))
    return value, RolloutSettings(dt=0.01, horizon=0.3, chunk_size=8)


def test_sharded_paths_match_rollout_bitwise(small):
    value, settings = small
    system = value.system
    key = jax.random.PRNGKey(7)
    out = sample_and_count(value, key, 45, settings)
    expected_states = np.stack([np.asarray(system.sample_test_box(jax.random.fold_in(key, i), 1)[0])
                                for i in range(45)])
    np.testing.assert_array_equal(out.states, expected_states)
    np.testing.assert_array_equal(out.indices, np.arange(45))
    full = rollout(value, out.states, settings)
    for name in ("values", "costs", "unsafe"):
        np.testing.assert_array_equal(getattr(out, name), getattr(full, name))
    assert out.k == int(full.unsafe.sum()) and 0 < out.k < 45
    sharded = sharded_rollout(value, out.states, settings, per_device_chunk=8)
    for name in ("values", "costs", "unsafe"):
        np.testing.assert_array_equal(getattr(sharded, name), getattr(full, name))
    exits = sharded_early_exit_rollout(value, out.states, settings, prune_unreachable=True)
    plain = early_exit_rollout(value, out.states, settings, prune_unreachable=True)
    for name in ("unsafe", "steps", "cost_bounds"):
        np.testing.assert_array_equal(getattr(exits, name), getattr(plain, name))
    np.testing.assert_array_equal(exits.unsafe, full.unsafe)
    # a continued stream: samples 45.. equal the tail of a longer run
    more = sample_and_count(value, key, 60, settings)
    tail = sample_and_count(value, key, 15, settings, start_index=45)
    np.testing.assert_array_equal(tail.costs, more.costs[45:])
    assert out.k + tail.k == more.k


def test_rejection_sampling_of_level_set(small):
    value, settings = small
    key = jax.random.PRNGKey(3)
    delta = 0.0
    out = sample_and_count(value, key, 20, settings, delta=delta)
    cand = sample_and_count(value, key, out.num_candidates, settings)
    inside = value.system.mode.in_safe_set(cand.values, delta)
    assert inside[-1] and inside.sum() == 20 and out.num_candidates > 20  # first 20 accepted, in order
    np.testing.assert_array_equal(out.indices, np.flatnonzero(inside))
    np.testing.assert_array_equal(out.costs, cand.costs[inside])
    assert out.k == int(cand.unsafe[inside].sum())
    with pytest.raises(ValueError, match="fell in S_delta"):
        sample_and_count(value, key, 5, settings, delta=-1e9, max_candidates=50)


def test_bad_arguments(small):
    value, settings = small
    with pytest.raises(ValueError, match="per_device_chunk"):
        sharded_rollout(value, np.zeros((3, 3)), settings, per_device_chunk=0)
    with pytest.raises(ValueError, match=r"shape \(n, 3\)"):
        sharded_rollout(value, np.zeros((3, 4)), settings)
    with pytest.raises(ValueError, match="non-negative"):
        sample_and_count(value, jax.random.PRNGKey(0), -1, settings)
    with pytest.raises(ValueError, match="early_exit"):
        sample_and_count(value, jax.random.PRNGKey(0), 3, settings, prune_unreachable=True)
    assert device_mesh().axis_names == ("batch",)
    empty = sample_and_count(value, jax.random.PRNGKey(0), 0, settings)
    assert empty.k == 0 and empty.states.shape == (0, 3)


DUBINS = ["--system", "dubins3d", "--mode", "avoid"]


def _verify_args(out, *extra):
    return ["verify", *DUBINS, "--checkpoint", "pretrained:dubins3d_expert_avoid", "--n", "10", "--epsilon", "0.1",
            "--beta", "0.1", "--volume-samples", "2000", "--iterative-rounds", "0", "--no-figures",
            "--no-progress", "--out", str(out), *extra]


def _closed_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # closed again when the block ends: nothing listens there


def test_a_process_without_its_coordinator_says_what_it_waits_for_and_times_out(tmp_path, capsys, monkeypatch):
    import time

    port = _closed_port()
    monkeypatch.setenv("REACHJAX_COORDINATOR", f"127.0.0.1:{port}")
    monkeypatch.setenv("REACHJAX_NUM_PROCESSES", "2")
    monkeypatch.setenv("REACHJAX_PROCESS_ID", "1")
    started = time.monotonic()
    assert main(_verify_args(tmp_path / "v", "--distributed", "--distributed-timeout", "1")) == 2
    assert time.monotonic() - started < 30
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0] == (f"verify: process 1 of 2: waiting up to 1 s for the coordinator (process 0) to listen at "
                      f"127.0.0.1:{port}")
    assert err[1] == (f"error: process 1 of 2: no coordinator listened at 127.0.0.1:{port} within 1 s; start "
                      "process 0 (the coordinator) first, or check REACHJAX_COORDINATOR"), err
    assert len(err) == 2 and not (tmp_path / "v").exists()
