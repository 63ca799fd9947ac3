"""``benchmarks.gpu_run`` (``make gpu-run``): peak table, guards, and the tiny CPU run end to end;
``benchmarks.time_to_certificate``'s work-fraction helper."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from benchmarks import gpu_run
from benchmarks.time_to_certificate import work_fraction
from reachjax.certificates.files import load_verification
from reachjax.certificates.scenario import scenario_epsilon
from reachjax.simulate.early_exit import early_exit_rollout
from reachjax.simulate.rollouts import Rollouts, RolloutSettings
from reachjax.systems import make_system
from reachjax.value.base import ValueModel

REPO_ROOT = Path(__file__).resolve().parents[1]
#: what the device runner returns: names of letters, digits and ._- , at most $OUT/a/b/file, 8 files
RETURNABLE = re.compile(r"^[A-Za-z0-9._-]+$")


@pytest.mark.parametrize("kind,card,tflops", [
    ("NVIDIA H100 80GB HBM3", "H100 SXM", 67.0), ("NVIDIA H100 PCIe", "H100 PCIe", 51.0),
    ("NVIDIA H100 NVL", "H100 NVL", 60.0), ("NVIDIA H200", "H200 SXM", 67.0), ("NVIDIA H200 NVL", "H200 NVL", 60.0),
    ("Tesla T4", None, None), ("cpu", None, None)])
def test_card_peak_table(kind, card, tflops):
    peak = gpu_run.card_peak(kind)
    assert peak == {"card": card, "tflop_per_s": tflops, "source": "NVIDIA datasheet, FP32 (non-tensor)"}


@pytest.mark.parametrize("value,expected", [("1", True), ("yes", True), ("", False), ("0", False),
                                            ("false", False), (None, False)])
def test_tiny_flag_from_the_environment(value, expected):
    env = {} if value is None else {gpu_run.TINY_ENV: value}
    assert gpu_run.tiny_requested(env) is expected


def test_full_run_refuses_off_a_gpu(tmp_path, monkeypatch):
    assert jax.default_backend() != "gpu"  # the tests run on the CPU
    monkeypatch.delenv(gpu_run.TINY_ENV, raising=False)
    with pytest.raises(SystemExit, match=r"needs a GPU.*GPU_RUN_TINY=1"):
        gpu_run.main(["--out", str(tmp_path)])
    assert list(tmp_path.iterdir()) == []  # refused before writing anything


def test_baseline_rounds_dropped_when_they_overrun_the_budget():
    plan = gpu_run.FULL
    per_round = gpu_run.verify_rollouts(plan, 1) - plan.n
    assert per_round == 368_396  # iterative_sample_size(1e-4, 1e-16)
    # stage 1 at 400 steps and 20,000 trajectories/s: the sweep alone needs about 184 s
    entry = {"candidates": {"ours": {"traj_per_s": {"median": 20_000.0}}}}
    assert gpu_run.planned_rounds(plan, 2, entry, 1000.0)[0] == 2
    rounds, why = gpu_run.planned_rounds(plan, 2, entry, 210.0)  # one round (+18 s) fits, two (+37 s) do not
    assert rounds == 1 and "1 of 2" in why
    assert gpu_run.planned_rounds(plan, 2, entry, 100.0)[0] == 0
    assert gpu_run.planned_rounds(plan, 2, {"error": "boom"}, 1000.0)[0] == 0
    assert gpu_run.planned_rounds(plan, 0, entry, 1000.0) == (0, "no baseline rounds asked for")


def test_work_fraction_counts_steps_of_an_early_exit_rollout():
    system = make_system("multivehicle")
    model = ValueModel(system, hidden_features=16, num_hidden_layers=1)
    value = model.bind(model.init(jax.random.PRNGKey(3)))
    states = np.asarray(system.sample_test_box(jax.random.PRNGKey(4), 16))
    settings = RolloutSettings(dt=0.01, horizon=0.5, chunk_size=4)  # 50 steps
    out = early_exit_rollout(value, states, settings, prune_unreachable=True, values=False, block_steps=4)
    work = work_fraction(out, 50)
    assert work["n"] == 16 and work["full_steps"] == 50
    assert work["euler_steps"] == int(out.steps.sum())
    assert work["euler_step_fraction"] == pytest.approx(out.steps.sum() / 800)
    assert work["slot_step_fraction"] == pytest.approx(out.slot_steps / 800)
    assert 0 < work["euler_step_fraction"] < 1  # some trajectories integrate, some retire early
    assert work["euler_step_fraction"] <= work["slot_step_fraction"]  # idle slots count in slot-steps only
    assert np.all(out.steps[out.complete] == 50)
    with pytest.raises(ValueError, match="num_steps=400"):
        work_fraction(out, 400)


def test_work_fraction_by_hand():
    flags = np.zeros((4,), bool)
    out = Rollouts(values=None, costs=np.zeros((4,), np.float32), unsafe=flags, nonfinite=flags,
                   steps=np.array([400, 100, 0, 300], np.int32), slot_steps=1200, full_steps=1600)
    assert work_fraction(out, 400) == {"n": 4, "full_steps": 400, "euler_steps": 800, "slot_steps": 1200,
                                       "euler_step_fraction": 0.5, "slot_step_fraction": 0.75}


@pytest.mark.slow
def test_tiny_run_end_to_end(tmp_path):
    env = {**os.environ, gpu_run.TINY_ENV: "1", "OUT": str(tmp_path), "PYTHONPATH": str(REPO_ROOT)}
    proc = subprocess.run([sys.executable, "-m", "benchmarks.gpu_run"], cwd=REPO_ROOT, env=env,
                          capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((tmp_path / "gpu_run.json").read_text())
    assert report["ok"] is True
    assert report["plan"]["name"] == "tiny"
    assert report["device"]["jax_device_kind"] == jax.devices()[0].device_kind
    assert report["precision"]["jax_default_matmul_precision"] == "highest"
    assert report["precision"]["jax_config_inside_run"] == "highest"
    assert report["peak_float32"]["tflop_per_s"] is None  # a CPU is not in the table
    assert set(report["stage_seconds"]) == {"rollout", "training", "verify"}
    assert all(s > 0 for s in report["stage_seconds"].values())
    anchor = report["torch_anchor"]
    try:
        import torch  # noqa: F401
        assert anchor["used"] is True and report["rollout"]["ours_over_torch"]["median"] > 0
    except ImportError:
        assert anchor["used"] is False and "torch is not installed" in anchor["notice"]
        assert set(report["rollout"]["candidates"]) == {"ours"}
    plan = report["plan"]
    rollout = report["rollout"]["candidates"]["ours"]
    assert rollout["traj_per_s"]["median"] > 0 and rollout["gflop_per_s"]["median"] > 0
    assert rollout["fraction_of_peak"] is None
    assert len(rollout["seconds"]["all"]) == plan["rollout_repeats"]
    assert report["training"]["candidates"]["ours"]["points_per_s"]["median"] > 0
    assert report["training"]["workload"] == f"3x{plan['training_hidden']}@{plan['training_points']}"

    v = report["verify"]
    learned, cert = v["learned_set"], v["certificate"]
    assert learned["n"] == plan["n"] and 0 <= learned["k"] <= learned["n"]
    assert learned["epsilon"] == pytest.approx(scenario_epsilon(learned["k"], learned["n"], plan["beta"]), rel=1e-12)
    assert cert["certified"] and cert["epsilon"] <= plan["epsilon"] and cert["beta"] == plan["beta"]
    assert 0 < cert["volume"]["low"] <= cert["volume"]["estimate"] <= cert["volume"]["high"] < 1
    assert v["learned_volume"]["total"] == plan["volume_samples"]
    assert v["paper"]["k"] == 731 and v["paper"]["label"] == "paper's k (Lin & Bansal 2024, Table)"
    # the results folder reads back as the same verification
    saved = load_verification(tmp_path / "verify")
    assert saved.learned_set.k == learned["k"] and saved.learned_set.n == learned["n"]
    assert saved.certificate.level == cert["level"]
    # what comes back from the device: few files, shallow, plain names
    files = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert len(files) <= 8
    for p in files:
        parts = p.relative_to(tmp_path).parts
        assert len(parts) <= 3 and all(RETURNABLE.match(part) for part in parts), p
    assert {"gpu_run.json", "verify/results.json"} <= {str(p.relative_to(tmp_path)) for p in files}
