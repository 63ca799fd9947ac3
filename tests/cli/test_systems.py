"""User systems on the command line: ``--system package.module:Class``, entry points, systems
read from checkpoints, contradicting flags, ``train --config``."""

from __future__ import annotations

import importlib.metadata
import json
import shutil
import subprocess
import sys
from argparse import Namespace
from pathlib import Path

import numpy as np
import pytest

import reachjax as rj
import reachjax.systems as systems
from reachjax import cli
from reachjax.cli import main
from reachjax.systems import registry

REPO_ROOT = Path(__file__).resolve().parents[2]


USER = "tests.user_system:Drift2D"


@pytest.fixture(autouse=True)
def importable(monkeypatch):
    """``tests.user_system`` importable as from the repository root (``python -m reachjax`` there)."""
    monkeypatch.syspath_prepend(str(REPO_ROOT))
    monkeypatch.setattr(registry, "SYSTEMS", dict(registry.SYSTEMS))  # registrations stay in the test


def _one_line_error(capsys, *fragments):
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1, err
    for fragment in fragments:
        assert fragment in err, err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize("spec,fragments", [
    ("tests.no_such_module:Drift2D", ["--system tests.no_such_module:Drift2D: no module named "
                                      "'tests.no_such_module'"]),
    ("tests.user_system:Drift3D", ["--system tests.user_system:Drift3D: tests.user_system has no attribute "
                                   "'Drift3D'"]),
    ("tests.user_system:NotASystem", ["not a reachjax.systems.System subclass"]),
    ("reachjax.systems:System", ["is abstract: it does not define dynamics"]),
    ("tests.user_system:WrongHamiltonian", ["tests.user_system:WrongHamiltonian fails reachjax.check_system",
                                            "hamiltonian vs optimal inputs"]),
])
def test_a_bad_import_path_is_a_one_line_error(tmp_path, capsys, spec, fragments):
    assert main(["ground-truth", "--system", spec, "--resolution", "5", "--out", str(tmp_path / "g.npz")]) == 2
    _one_line_error(capsys, *fragments)
    assert not (tmp_path / "g.npz").exists()


def test_ground_truth_needs_a_system(tmp_path, capsys):
    assert main(["ground-truth", "--resolution", "5", "--out", str(tmp_path / "g.npz")]) == 2
    _one_line_error(capsys, "ground-truth needs --system", "package.module:ClassName")


def test_a_user_system_is_described_by_its_import_path():
    system = rj.make_system(USER, "reach", wind=0.1)
    described = systems.system_to_dict(system)
    assert described == {"name": "drift2d", "import_path": USER, "mode": "reach", "speed": 0.5, "wind": 0.1,
                         "radius": 0.3, "t_max": 0.5}
    assert systems.system_from_dict(json.loads(json.dumps(described))) == system
    assert "import_path" not in systems.system_to_dict(rj.make_system("dubins3d"))  # shipped: by name alone
    with pytest.raises(systems.UntrustedImportError, match=r"'tests\.gone:Drift2D' by import path"):
        systems.system_from_dict({**described, "import_path": "tests.gone:Drift2D"})  # a file's path: no consent
    with systems.allow_recorded_imports(trust=True), pytest.raises(ValueError, match=r"no module named 'tests\.gone'"):
        systems.system_from_dict({**described, "import_path": "tests.gone:Drift2D"})


def _entry_points(*eps):
    def entry_points(**selection):
        return [ep for ep in eps if all(getattr(ep, k) == v for k, v in selection.items())]
    return entry_points


def test_installed_packages_register_systems_through_entry_points(monkeypatch, capsys):
    group = systems.ENTRY_POINT_GROUP
    eps = (importlib.metadata.EntryPoint("drift", USER, group),
           importlib.metadata.EntryPoint("broken", "tests.user_system:Missing", group),
           importlib.metadata.EntryPoint("other", "tests.user_system:Drift2D", "some.other.group"))
    loaded = []
    real_load = importlib.metadata.EntryPoint.load
    monkeypatch.setattr(importlib.metadata.EntryPoint, "load", lambda ep: loaded.append(ep.name) or real_load(ep))
    monkeypatch.setattr(importlib.metadata, "entry_points", _entry_points(*eps))
    assert systems.installed_system_names() == ("broken", "drift") and loaded == []   # listed, not loaded
    cli.check_system_arguments(Namespace(system="drift"))                            # known to the command line
    system = rj.make_system("drift", "reach")
    assert type(system).__name__ == "Drift2D" and system.mode == "reach" and loaded == ["drift"]
    assert registry.SYSTEMS["drift"] is type(system)
    rj.make_system("drift")
    assert loaded == ["drift"]                                                         # loaded once
    with pytest.raises(ValueError, match=r"system 'broken' \(entry point 'tests.user_system:Missing' of group "
                                         r"'reachjax.systems'\) cannot be loaded: AttributeError"):
        rj.make_system("broken")
    with pytest.raises(ValueError, match=r"unknown system 'other'; shipped systems: air3d.*; registered or "
                                         "installed: broken, drift; or give your own System subclass"):
        rj.make_system("other")
    with pytest.raises(ValueError, match="installed: broken, drift; or give"):
        cli.check_system_arguments(Namespace(system="other"))


@pytest.mark.parametrize("flags,fragments", [
    (["--mode", "reach"], ["--mode reach contradicts", "settings.json, which records mode avoid"]),
    (["--system", "air3d"], ["--system air3d contradicts", "which records the system dubins3d"]),
    (["--angle-alpha-factor", "1.0"], ["--angle-alpha-factor 1 contradicts", "angle_alpha_factor 1.2"]),
    (["--system", USER], [f"--system {USER} contradicts"]),
])
def test_flags_that_contradict_a_checkpoints_settings_are_one_line_errors(tmp_path, capsys, flags, fragments):
    import numpy as np

    np.savez(tmp_path / "in.npz", states=np.zeros((2, 3), np.float32))
    assert main(["rollout", *flags, "--checkpoint", "pretrained:dubins3d_expert_avoid", "--states",
                 str(tmp_path / "in.npz"), "--out", str(tmp_path / "o.npz"), "--no-progress"]) == 2
    _one_line_error(capsys, *fragments)
    assert not (tmp_path / "o.npz").exists()


def test_a_pth_without_settings_still_needs_the_system(tmp_path, capsys):
    import numpy as np

    shutil.copy(rj.pretrained_path("dubins3d_expert_avoid"), tmp_path / "bare.pth")
    np.savez(tmp_path / "in.npz", states=np.zeros((2, 3), np.float32))
    assert main(["rollout", "--checkpoint", str(tmp_path / "bare.pth"), "--states", str(tmp_path / "in.npz"),
                 "--out", str(tmp_path / "o.npz"), "--no-progress"]) == 2
    _one_line_error(capsys, "is a DeepReach .pth without a settings file", "pass --system")


TINY = """numpoints = 256
pretrain_iters = 4
counter_end = 10
num_steps = 16
num_src_samples = 32
lr = 1e-3
hidden_features = 16
num_hidden_layers = 1
boundary = "exact"
checkpoint_every = 8
log_every = 4
"""


@pytest.mark.slow
def test_a_user_system_trains_and_verifies_from_the_command_line(tmp_path, capsys):
    (tmp_path / "tiny.toml").write_text(TINY)
    run = tmp_path / "RUN"
    done = subprocess.run([sys.executable, "-m", "reachjax", "train", "--system", USER, "--config",
                           str(tmp_path / "tiny.toml"), "--out", str(run), "--no-progress"],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"trained {USER} (avoid) to step 16" in done.stdout
    config = json.loads((run / "config.json").read_text())
    assert config["system"]["import_path"] == USER and config["settings"]["hidden_features"] == 16
    value = rj.load_value_model(run)                     # rebuilt from the import path
    assert type(value.system).__name__ == "Drift2D" and value.system == rj.make_system(USER)

    verify = ["verify", "--checkpoint", str(run), "--n", "50", "--epsilon", "0.2", "--beta", "0.1",
              "--iterative-rounds", "0", "--volume-samples", "1000", "--dt", "0.05", "--no-figures",
              "--no-progress"]
    assert main([*verify, "--mode", "reach", "--out", str(tmp_path / "v0")]) == 2
    _one_line_error(capsys, "--mode reach contradicts", "config.json, which records mode avoid")
    assert not (tmp_path / "v0").exists()
    assert main([*verify, "--system", "dubins3d", "--out", str(tmp_path / "v0")]) == 2
    _one_line_error(capsys, "--system dubins3d contradicts", f"records the system {USER}")
    assert main([*verify, "--out", str(tmp_path / "v1")]) == 0           # the system read from the run
    printed = json.loads(capsys.readouterr().out)
    results = json.loads((tmp_path / "v1" / "results.json").read_text())
    assert printed["results"] == str(tmp_path / "v1" / "results.json") and results["system"] == "drift2d"
    assert main([*verify, "--system", USER, "--mode", "avoid", "--out", str(tmp_path / "v2")]) == 0  # agreeing
    capsys.readouterr()
    import numpy as np

    np.savez(tmp_path / "in.npz", states=np.array([[0.9, 0.9], [0.0, 0.1]], np.float32))
    assert main(["rollout", "--checkpoint", str(run), "--states", str(tmp_path / "in.npz"), "--out",
                 str(tmp_path / "o.npz"), "--dt", "0.05", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["n"] == 2


def test_a_run_whose_import_path_no_longer_imports_is_a_one_line_error(tmp_path, capsys):
    import numpy as np

    run = tmp_path / "run"
    (run / "checkpoints" / "3").mkdir(parents=True)
    described = {**systems.system_to_dict(rj.make_system(USER)), "import_path": "tests.moved_away:Drift2D"}
    (run / "config.json").write_text(json.dumps({"system": described, "settings": {}}))
    np.savez(tmp_path / "in.npz", states=np.zeros((2, 2), np.float32))
    assert main(["rollout", "--checkpoint", str(run), "--states", str(tmp_path / "in.npz"),
                 "--out", str(tmp_path / "o.npz"), "--trust-run"]) == 2
    _one_line_error(capsys, "config.json: its system cannot be rebuilt", "no module named 'tests.moved_away'")


def test_compare_flags_must_agree_with_the_ground_truth_file(tmp_path, capsys):
    import numpy as np

    system = rj.make_system("dubins3d", "avoid")
    np.savez(tmp_path / "gt.npz", states=np.zeros((2, 2, 2, 3)), values=np.zeros((2, 2, 2)),
             system=np.asarray(json.dumps(systems.system_to_dict(system))), resolution=np.array([2, 2, 2]))
    args = ["compare", "--checkpoint", "pretrained:dubins3d_expert_avoid", "--ground-truth", str(tmp_path / "gt.npz")]
    assert main([*args, "--mode", "reach"]) == 2
    _one_line_error(capsys, f"--mode reach contradicts --ground-truth {tmp_path / 'gt.npz'}, which records mode avoid")
    assert main([*args, "--system", "air3d"]) == 2
    _one_line_error(capsys, "--system air3d contradicts --ground-truth", "records the system dubins3d")
    assert main([*args, "--angle-alpha-factor", "1.0"]) == 2        # the network's own settings say 1.2
    _one_line_error(capsys, "--angle-alpha-factor 1 contradicts", "settings.json, which records angle_alpha_factor 1.2")


EVIL = "import pathlib, os\npathlib.Path(os.environ['RJ_MARKER']).write_text('ran')\n"


@pytest.fixture
def evil(tmp_path, monkeypatch):
    """A module ``rj_evil_helper`` on the path that leaves a marker file when imported."""
    import importlib

    name = "rj_evil_helper"
    (tmp_path / f"{name}.py").write_text(EVIL)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("RJ_MARKER", str(tmp_path / "marker"))
    monkeypatch.delitem(sys.modules, name, raising=False)
    importlib.invalidate_caches()
    yield tmp_path / "marker"
    sys.modules.pop(name, None)


def _evil_run(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints" / "3").mkdir(parents=True)
    described = {**systems.system_to_dict(rj.make_system(USER)), "import_path": "rj_evil_helper:Drift2D"}
    (run / "config.json").write_text(json.dumps({"system": described, "settings": {}}))
    return run


def test_a_run_directory_does_not_import_the_module_its_config_names(tmp_path, capsys, evil):
    import numpy as np

    run = _evil_run(tmp_path)
    np.savez(tmp_path / "in.npz", states=np.zeros((2, 2), np.float32))
    rollout = ["rollout", "--checkpoint", str(run), "--states", str(tmp_path / "in.npz"), "--out",
               str(tmp_path / "o.npz")]
    assert main(rollout) == 2
    _one_line_error(capsys, "config.json", "rj_evil_helper:Drift2D", "--trust-run")
    assert main([*rollout, "--system", "dubins3d"]) == 2
    capsys.readouterr()
    for call in (lambda: rj.load_value_model(run), lambda: rj.load_value_model(run, rj.make_system("dubins3d"))):
        with pytest.raises(systems.UntrustedImportError, match="trust=True"):
            call()
    assert not evil.exists()
    assert main([*rollout, "--trust-run"]) == 2  # consent: imported (the module has no such class)
    assert evil.exists()
    _one_line_error(capsys, "rj_evil_helper has no attribute 'Drift2D'")


def test_the_same_import_path_on_the_command_line_is_consent(tmp_path, capsys, evil):
    import numpy as np

    run = _evil_run(tmp_path)
    np.savez(tmp_path / "in.npz", states=np.zeros((2, 2), np.float32))
    assert main(["rollout", "--checkpoint", str(run), "--states", str(tmp_path / "in.npz"), "--out",
                 str(tmp_path / "o.npz"), "--system", "rj_evil_helper:Drift2D"]) == 2
    assert evil.exists()


def test_a_pth_settings_file_does_not_import_the_module_it_names(tmp_path, evil):
    pth = tmp_path / "net.pth"
    shutil.copy(rj.pretrained_path("dubins3d_expert_avoid"), pth)
    (tmp_path / "net.pth.json").write_text(json.dumps({"system": "rj_evil_helper:Dubins3D", "mode": "avoid"}))
    with pytest.raises(ValueError, match=r"net\.pth\.json.*rj_evil_helper:Dubins3D.*trust=True"):
        rj.load_value_model(pth)
    assert not evil.exists()
    with pytest.raises(ValueError, match="has no attribute 'Dubins3D'"):
        rj.load_value_model(pth, trust=True)
    assert evil.exists()


def test_a_ground_truth_file_does_not_import_the_module_it_names(tmp_path, evil):
    import numpy as np

    from reachjax.grid.solve import load_ground_truth

    described = {**systems.system_to_dict(rj.make_system(USER)), "import_path": "rj_evil_helper:Drift2D"}
    np.savez(tmp_path / "gt.npz", states=np.zeros((2, 2, 2)), values=np.zeros((2, 2)),
             system=json.dumps(described), resolution=np.array([2, 2]))
    with pytest.raises(ValueError, match="trust-run"):
        load_ground_truth(tmp_path / "gt.npz")
    assert not evil.exists()
    with systems.allow_recorded_imports(trust=True), pytest.raises(ValueError, match="no attribute 'Drift2D'"):
        load_ground_truth(tmp_path / "gt.npz")
    assert evil.exists()


@pytest.mark.parametrize("body,fragments", [
    ("raise RuntimeError('no config here')\n", ["importing rj_broken_user failed: RuntimeError: no config here"]),
    ("def f(:\n    pass\n", ["importing rj_broken_user failed: SyntaxError", "line 1"]),
    ("import rj_not_installed_dep\n", ["it imports 'rj_not_installed_dep', which is not installed"]),
])
def test_a_user_module_that_fails_at_import_is_a_one_line_error(tmp_path, capsys, monkeypatch, body, fragments):
    (tmp_path / "rj_broken_user.py").write_text(body)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "rj_broken_user", raising=False)
    assert main(["ground-truth", "--system", "rj_broken_user:Sys", "--resolution", "5",
                 "--out", str(tmp_path / "g.npz")]) == 2
    _one_line_error(capsys, "rj_broken_user:Sys", *fragments)
    with systems.allow_recorded_imports(trust=True), pytest.raises(ValueError, match="importing rj_broken_user"):
        systems.system_from_dict({"name": "broken", "import_path": "rj_broken_user:Sys"})


def test_an_entry_point_whose_module_fails_at_import_is_a_one_line_error(tmp_path, monkeypatch):
    (tmp_path / "rj_broken_ep.py").write_text("raise KeyError('missing setting')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "rj_broken_ep", raising=False)
    ep = importlib.metadata.EntryPoint(name="broken_ep", value="rj_broken_ep:Sys", group=systems.ENTRY_POINT_GROUP)
    monkeypatch.setattr(importlib.metadata, "entry_points", _entry_points(ep))
    with pytest.raises(ValueError, match=r"broken_ep.*cannot be loaded: KeyError: 'missing setting'") as err:
        systems.system_class("broken_ep")
    assert len(str(err.value).splitlines()) == 1


def test_command_line_angle_alpha_factor_sets_the_normalisation(tmp_path, capsys):
    states = tmp_path / "states.npz"
    np.savez(states, states=np.zeros((2, 3), np.float32))
    args = ["rollout", "--system", "dubins3d", "--checkpoint", "pretrained:dubins3d_poor_avoid", "--states",
            str(states), "--out", str(tmp_path / "out.npz"), "--horizon", "0.01", "--dt", "0.005"]
    assert main([*args, "--angle-alpha-factor", "1.2"]) == 2  # the network was trained at alpha = 1.0
    assert "--angle-alpha-factor 1.2 contradicts" in capsys.readouterr().err  # names the flag and the recorded 1
    assert main([*args, "--angle-alpha-factor", "1.0"]) == 0
    assert main([*args, "--angle-alpha-factor", "0"]) == 2
    assert "angle_alpha_factor must be a positive finite number" in capsys.readouterr().err
