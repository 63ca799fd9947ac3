"""``reachjax.training.runner``: divergence and resume checks of the host loop."""

from __future__ import annotations

import dataclasses
import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.systems import Dubins3D, make_system
from reachjax.systems.base import register_static_pytree
from reachjax.training.deepreach import (
    RunDirectoryError,
    TrainingDiverged,
    TrainSettings,
    load_trained,
    train,
)
from reachjax.util.safe_load import read_jsonl

TINY = TrainSettings(numpoints=64, pretrain_iters=3, counter_end=4, num_steps=8, num_src_samples=8, lr=1e-3,
                     hidden_features=16, num_hidden_layers=1, checkpoint_every=3, log_every=2, seed=1)


SYSTEM = make_system("dubins3d", "avoid")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """One uninterrupted run, and one killed after 5 of 8 steps (last checkpoint at 3) then resumed."""
    root = tmp_path_factory.mktemp("runs")
    full = train(SYSTEM, TINY, root / "full", progress=False)
    part = train(SYSTEM, TINY, root / "resumed", progress=False, max_steps=5)
    ckpt_steps = sorted(int(p.name) for p in (root / "resumed" / "checkpoints").iterdir() if p.name.isdigit())
    resumed = train(SYSTEM, TINY, root / "resumed", progress=True, resume=True)
    return dict(root=root, full=full, part=part, resumed=resumed, ckpt_steps_after_kill=ckpt_steps)


@register_static_pytree
@dataclasses.dataclass(frozen=True)
class NaNHamiltonian(Dubins3D):
    """Finite boundary values but a NaN Hamiltonian: the first curriculum step diverges."""

    def hamiltonian(self, x, p):
        return jnp.nan * p[0]


@pytest.mark.slow
def test_nan_stops_naming_the_step_and_keeps_the_last_good_checkpoint(tmp_path):
    out = tmp_path / "nan"
    with pytest.raises(TrainingDiverged, match="step 3") as info:
        train(NaNHamiltonian(), TINY, out, progress=False)
    assert info.value.step == 3 and "last good checkpoint: step 3" in str(info.value)
    steps = sorted(int(p.name) for p in (out / "checkpoints").iterdir() if p.name.isdigit())
    assert steps == [3]
    value = load_trained(out)
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree.leaves(value.params))
    assert all(np.isfinite(r["loss"]) for r in read_jsonl(out / "metrics.jsonl"))


@pytest.mark.slow
def test_resume_refuses_another_x64_setting_and_fewer_steps(runs):
    longer = runs["root"] / "x64"
    shutil.copytree(runs["root"] / "full", longer)
    config = json.loads((longer / "config.json").read_text())
    assert config["x64"] is False  # recorded with every run
    with pytest.raises(RunDirectoryError, match=r"steps 8, beyond the 5 steps|at step 8, beyond the 5 steps"):
        train(SYSTEM, dataclasses.replace(TINY, num_steps=5), longer, progress=False, resume=True)
    assert json.loads((longer / "config.json").read_text()) == config  # not rewritten
    (longer / "config.json").write_text(json.dumps({**config, "x64": True}))
    with pytest.raises(RunDirectoryError, match=r"x64: True in config.json, False now"):
        train(SYSTEM, TINY, longer, progress=False, resume=True)
