"""``reachjax.simulate.engine``: where verify's work runs. A simulated device count must be set before
jax is imported, so the multi-device runs are ``python -m reachjax verify`` subprocesses
(4 simulated CPU devices; 2 processes on loopback through ``--distributed``)."""

import argparse
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import reachjax as rj
from reachjax.cli import devices_arg
from reachjax.simulate.engine import Engine
from reachjax.value.base import chunked_values

ROOT = Path(__file__).resolve().parents[1]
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
