"""``reachjax.simulate.engine``: where verify's work runs. A simulated device count must be set before
jax is imported, so the multi-device runs are ``python -m reachjax verify`` subprocesses
(4 simulated CPU devices; 2 processes on loopback through ``--distributed``)."""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reachjax as rj
from reachjax.cli import devices_arg
from reachjax.simulate.engine import Engine
from reachjax.systems import make_system
from reachjax.value.base import chunked_values

ROOT = Path(__file__).resolve().parents[2]


VERIFY = ["-m", "reachjax", "verify", "--checkpoint", "pretrained:dubins3d_poor_avoid", "--n", "400",
          "--epsilon", "0.05", "--beta", "0.001", "--volume-samples", "8192", "--iterative-rounds", "1",
          "--seed", "5", "--dt", "0.02", "--chunk-size", "128", "--no-figures", "--no-progress"]


def test_engine_on_checks_its_argument():
    assert Engine.on(None).describe() == {"engine": "default_device", "devices": 1, "processes": 1,
                                          "device_kind": jax.devices()[0].device_kind}
    assert Engine.on(1).sharded and Engine.on("all").device_count == len(jax.devices())
    for bad in (0, -2, True, "two", 1.0):
        with pytest.raises(ValueError, match="devices must be a positive integer or 'all'"):
            Engine.on(bad)
    with pytest.raises(ValueError, match=r"only \d+ are available"):
        Engine.on(len(jax.devices()) + 1)
    assert devices_arg("all") == "all" and devices_arg("3") == 3
    for bad in ("0", "x", "-1"):
        with pytest.raises(argparse.ArgumentTypeError, match="positive integer or 'all'"):
            devices_arg(bad)


def test_sharded_values_equal_the_default_path_bitwise():
    value = rj.pretrained("dubins3d_poor_avoid")
    states = np.asarray(value.system.sample_test_box(jax.random.PRNGKey(3), 1000))
    plain = chunked_values(value, 1.0, states)
    for engine in (Engine.on(1), Engine.on(1, per_device_chunk=96)):  # the last call padded
        np.testing.assert_array_equal(engine.values(value, 1.0, states), plain)


def _env(devices: int, **extra) -> dict:
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}", **extra}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    return env


def _verify(out: Path, devices: int, *flags, env=None) -> dict:
    done = subprocess.run([sys.executable, *VERIFY, "--out", str(out), *flags], env=env or _env(devices),
                          capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads((out / "results.json").read_text())


def _certificate(results: dict) -> tuple:
    c = results["certificate"]
    return c["method"], c["level"], c["k"], c["n"], c["epsilon"], c["volume"]


@pytest.mark.slow
def test_verify_on_1_and_on_4_devices_gives_the_same_certificate(tmp_path):
    one = _verify(tmp_path / "one", 1)
    four = _verify(tmp_path / "four", 4, "--devices", "4")
    assert _certificate(one) == _certificate(four) and one["certificate"]["certified"]
    assert one["learned_set"] == four["learned_set"] and one["sweep"] == four["sweep"]
    assert one["baseline"] == four["baseline"]
    assert one["provenance"]["served_by"]["engine"] == "default_device"
    assert four["provenance"]["served_by"] == {"engine": "sharded", "devices": 4, "processes": 1,
                                               "device_kind": "cpu"}


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_distributed_verify_of_two_processes_matches_one_and_only_process_0_writes(tmp_path):
    """The documented multi-host command, on loopback: two processes of two devices each."""
    single = _verify(tmp_path / "single", 1)
    port, procs = _free_port(), []
    for pid in range(2):
        env = _env(2, REACHJAX_COORDINATOR=f"127.0.0.1:{port}", REACHJAX_NUM_PROCESSES="2",
                   REACHJAX_PROCESS_ID=str(pid))
        out = tmp_path / ("multi" if pid == 0 else "other")
        procs.append(subprocess.Popen([sys.executable, *VERIFY, "--out", str(out), "--distributed"], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    logs = [p.communicate(timeout=300)[0] for p in procs]
    for p, log in zip(procs, logs, strict=True):
        assert p.returncode == 0, log[-3000:]
    multi = json.loads((tmp_path / "multi" / "results.json").read_text())
    assert _certificate(multi) == _certificate(single) and multi["sweep"] == single["sweep"]
    assert multi["provenance"]["served_by"]["devices"] == 4 and multi["provenance"]["served_by"]["processes"] == 2
    assert not (tmp_path / "other" / "results.json").exists()  # process 1 computed and wrote nothing
    assert not list((tmp_path / "other").rglob("*.npz"))


DUBINS_AVOID = make_system("dubins3d", "avoid")


def test_devices_past_the_cpu_count_name_the_xla_flag():
    import jax

    from reachjax.simulate.engine import Engine

    n = len(jax.devices()) + 1
    with pytest.raises(ValueError, match=f"XLA_FLAGS=--xla_force_host_platform_device_count={n}"):
        Engine.on(n)


@pytest.mark.slow
def test_the_sharded_engine_shrinks_its_pool_to_a_small_job(monkeypatch):
    from reachjax.simulate import parallel
    from reachjax.simulate.rollouts import RolloutSettings, rollout
    from reachjax.value.base import ValueFunction

    value = ValueFunction(DUBINS_AVOID, lambda p, t, x: jnp.linalg.norm(x[:2]) - 0.3)
    states = np.asarray(DUBINS_AVOID.sample_test_box(__import__("jax").random.PRNGKey(3), 5))
    settings = RolloutSettings(dt=0.05, chunk_size=65536)
    mesh = parallel.device_mesh(__import__("jax").devices()[:1])
    sizes = []
    real = parallel.chunked_map
    monkeypatch.setattr(parallel, "chunked_map",
                        lambda fn, x, size, **kw: sizes.append(size) or real(fn, x, size, **kw))
    full = parallel.sharded_rollout(value, states, settings, mesh=mesh)
    assert sizes == [8]  # 5 states: a batch of 8, not of 65,536
    early = parallel.sharded_early_exit_rollout(value, states, settings, mesh=mesh)
    steps = settings.num_steps(settings.resolve_horizon(DUBINS_AVOID.t_max))
    assert early.slot_steps <= 16 * steps  # 8 slots (blocks of steps round up), not 65,536
    reference = rollout(value, states, RolloutSettings(dt=0.05))
    np.testing.assert_array_equal(full.unsafe, reference.unsafe)
    np.testing.assert_array_equal(early.unsafe, reference.unsafe)
