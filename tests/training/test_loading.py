"""``reachjax.training.loading``: a training run or a DeepReach ``.pth`` as a value model."""

from __future__ import annotations

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from reachjax.systems import make_system
from reachjax.training.deepreach import (
    TrainSettings,
    load_trained,
    train,
)
from reachjax.training.loading import load_value_model
from reachjax.value.base import batched_values
from reachjax.zoo import pretrained_path
from tests.conftest import reference_path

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
def test_load_trained_and_value_model(runs):
    out = runs["root"] / "full"
    value = load_trained(out)
    model, params = value.model, value.params
    assert (model.hidden_features, model.num_hidden_layers, model.system) == (16, 1, SYSTEM)
    assert leaves_equal(params, runs["full"].value.params)
    assert runs["full"].value.model == model
    assert not leaves_equal(load_trained(out / "checkpoints" / "6").params, params)
    v2 = load_value_model(out)
    assert v2.model == model and leaves_equal(v2.params, params)
    assert v2.fingerprint() == value.fingerprint()
    with pytest.raises(ValueError, match="trained for"):
        load_value_model(out, system=make_system("dubins3d", "reach"))
    with pytest.raises(FileNotFoundError):
        load_trained(runs["root"])


def test_load_value_model_from_deepreach_pth(tmp_path):
    path = pretrained_path("dubins3d_expert_avoid")
    alone = tmp_path / path.name  # without the settings file beside it, nothing tells the system
    shutil.copy(path, alone)
    with pytest.raises(ValueError, match="system"):
        load_value_model(alone)
    value = load_value_model(path, system=SYSTEM)
    model = value.model
    assert (model.hidden_features, model.num_hidden_layers, model.boundary) == (512, 3, "soft")
    data = np.load(reference_path("dubins3d_expert_avoid"))
    states, values = data["states"][:256], data["values"][:256]
    ours = jax.jit(lambda v, x: batched_values(v, jnp.float32(1.0), x))(value, jnp.asarray(states))
    np.testing.assert_allclose(np.asarray(ours), values, atol=1e-4)
