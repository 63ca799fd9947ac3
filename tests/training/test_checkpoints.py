"""``reachjax.training.checkpoints``: run-directory rules, one run per directory, a damaged
checkpoint, and where a run's user system comes from."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.cli import main as cli_main
from reachjax.systems import make_system
from reachjax.training.deepreach import (
    RunDirectoryError,
    TrainSettings,
    load_trained,
    train,
)

TINY = TrainSettings(numpoints=64, pretrain_iters=3, counter_end=4, num_steps=8, num_src_samples=8, lr=1e-3,
                     hidden_features=16, num_hidden_layers=1, checkpoint_every=3, log_every=2, seed=1)


SYSTEM = make_system("dubins3d", "avoid")


def leaves_equal(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb, strict=True))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One uninterrupted run, and one killed after 5 of 8 steps (last checkpoint at 3) then resumed."""
    root = tmp_path_factory.mktemp("runs")
    full = train(SYSTEM, TINY, root / "full", progress=False)
    part = train(SYSTEM, TINY, root / "resumed", progress=False, max_steps=5)
    ckpt_steps = sorted(int(p.name) for p in (root / "resumed" / "checkpoints").iterdir() if p.name.isdigit())
    resumed = train(SYSTEM, TINY, root / "resumed", progress=True, resume=True)
    return dict(root=root, full=full, part=part, resumed=resumed, ckpt_steps_after_kill=ckpt_steps)


@pytest.mark.slow
def test_run_directory_rules(runs, capsys):
    out = runs["root"] / "full"
    with pytest.raises(RunDirectoryError, match=r"settings\.lr"):
        train(SYSTEM, dataclasses.replace(TINY, lr=2e-3), out, progress=False, resume=True)
    with pytest.raises(RunDirectoryError, match=r"system\.mode"):
        train(make_system("dubins3d", "reach"), TINY, out, progress=False, resume=True)
    with pytest.raises(RunDirectoryError, match="--resume"):
        train(SYSTEM, TINY, out, progress=False)
    stray = runs["root"] / "stray"
    (stray / "checkpoints" / "5").mkdir(parents=True)
    with pytest.raises(RunDirectoryError, match=r"config\.json"):
        train(SYSTEM, TINY, stray, progress=False)
    # more steps is a continuation of the same run, not a different run
    longer = runs["root"] / "longer"
    shutil.copytree(out, longer)
    result = train(SYSTEM, dataclasses.replace(TINY, num_steps=10), longer, progress=False, resume=True)
    assert result.step == 10 and (longer / "checkpoints" / "10").is_dir()
    # command line: same refusal, as an exit status and a message
    assert cli_main(["train", "--system", "dubins3d", "--preset", "quick", "--out", str(out), "--no-progress"]) == 2
    assert "different run" in capsys.readouterr().err


def test_a_second_concurrent_run_into_one_directory_is_refused(tmp_path, lock_held_by_another_process):
    import os

    from reachjax.util.files import DirectoryLocked, directory_lock

    with lock_held_by_another_process(tmp_path) as holder:
        with pytest.raises(DirectoryLocked, match=f"held by pid {holder.pid} on host"):
            train(SYSTEM, TINY, tmp_path, progress=False)
    assert (tmp_path / ".lock").exists()  # the killed holder left its lock file
    with directory_lock(tmp_path):  # the holder is gone: its lock is taken over
        assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()
    assert not (tmp_path / ".lock").exists()


def _counter_run(out, resume=False):
    from reachjax.training.runner import LoopSettings, run_steps

    @jax.jit
    def step(state):
        noise = jax.random.normal(jax.random.fold_in(state["key"], state["step"]), (4,))
        new = {"step": state["step"] + 1, "key": state["key"], "x": state["x"] + noise}
        return new, {"step": state["step"], "loss": jnp.sum(new["x"])}

    state = {"step": jnp.int32(0), "key": jax.random.PRNGKey(0), "x": jnp.zeros(4)}
    return run_steps(step, state, out, config={"run": "counter"}, resume=resume,
                     loop=LoopSettings(num_steps=6, checkpoint_every=2, log_every=1))[0]


def _garble(checkpoint: Path) -> None:
    for data in checkpoint.glob("default/**/d/*"):
        data.write_bytes(b"bit rot")


def test_a_damaged_checkpoint_falls_back_to_the_previous_good_one(tmp_path, capfd):
    import gc

    from reachjax.training.checkpoints import CheckpointDamaged, CheckpointStore

    reference = _counter_run(tmp_path / "ref")
    shutil.copytree(tmp_path / "ref", tmp_path / "run")
    _garble(tmp_path / "run" / "checkpoints" / "6")
    with pytest.warns(RuntimeWarning, match=r"damaged checkpoint step 6 \(.+\) in .+; using the previous good one, "
                                            r"step 4"):
        resumed = _counter_run(tmp_path / "run", resume=True)  # steps 5 and 6 are redone
    assert leaves_equal(resumed, reference)
    assert (tmp_path / "run" / "checkpoints" / "6.damaged").is_dir()  # set aside, not deleted
    store = CheckpointStore(tmp_path / "run" / "checkpoints")
    try:
        assert store.steps() == [2, 4, 6]
        assert leaves_equal(store.restore_latest(reference)[1], reference)  # the new step 6 is good
        for step in (2, 4, 6):
            _garble(tmp_path / "run" / "checkpoints" / str(step))
        with pytest.raises(CheckpointDamaged, match=r"checkpoint step 4 in .+ cannot be read"):
            store.restore_step(4, reference)
        with pytest.raises(CheckpointDamaged, match=r"no checkpoint in .+ can be read: step 6 \(.+; step 4 .+; step 2"):
            store.restore_latest(reference)
    finally:
        store.close()
    gc.collect()
    err = capfd.readouterr().err
    assert "Traceback" not in err and "Event loop is closed" not in err and "ERROR:absl" not in err, err


DUBINS_AVOID = make_system("dubins3d", "avoid")


@pytest.mark.slow
def test_a_run_records_where_its_user_system_comes_from(tmp_path, monkeypatch):
    import importlib
    import sys

    folder = tmp_path / "mods"
    folder.mkdir()
    module = folder / "pend_source_probe.py"
    module.write_text("import dataclasses\nfrom reachjax.systems.dubins3d import Dubins3D\n\n\n"
                      "@dataclasses.dataclass(frozen=True)\nclass Pend(Dubins3D):\n    pass\n")
    monkeypatch.syspath_prepend(str(folder))
    pend = importlib.import_module("pend_source_probe")
    run = tmp_path / "run"
    train(pend.Pend(), dataclasses.replace(TINY, num_steps=4, pretrain_iters=1, counter_end=3), run, progress=False)
    source = json.loads((run / "config.json").read_text())["system_source"]
    import hashlib

    assert source == {"import_path": "pend_source_probe:Pend", "module_file": str(module.resolve()),
                      "module_sha256": hashlib.sha256(module.read_bytes()).hexdigest(),
                      "pythonpath": str(folder.resolve())}
    assert type(load_trained(run).system) is pend.Pend
    # elsewhere: the module is not importable; the error says what to put on PYTHONPATH
    monkeypatch.delitem(sys.modules, "pend_source_probe")
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p != str(folder)])
    with pytest.raises(ValueError, match=rf"trained with pend_source_probe:Pend from {module.resolve()} \(sha256 "
                                         rf"[0-9a-f]{{12}}\.\.\.\); to load it here, put {folder.resolve()} on "
                                         "PYTHONPATH or install that module"):
        load_trained(run)
    from reachjax.training.loading import run_system  # what verify and rollout read: the same hint

    with pytest.raises(ValueError, match=rf"to load it here, put {folder.resolve()} on PYTHONPATH"):
        run_system(run, trust=True)
    # the module edited since: loads, with a warning that the network was trained for other code
    module.write_text(module.read_text() + "\n# edited\n")
    monkeypatch.syspath_prepend(str(folder))
    from reachjax.systems import allow_recorded_imports

    with allow_recorded_imports(trust=True), pytest.warns(  # the user consents to the recorded import path
            UserWarning, match="that file has changed since; the value function was not trained for"):
        load_trained(run)


def test_a_system_defined_in_a_script_warns_that_no_other_process_can_import_it():
    from reachjax.training.checkpoints import system_source

    assert system_source(type(DUBINS_AVOID)) is None  # shipped: the name is enough
    main_class = type("Scripted", (type(DUBINS_AVOID),), {"__module__": "__main__"})
    with pytest.warns(UserWarning, match="which no other process can import"):
        assert system_source(main_class)["module_file"] is None
