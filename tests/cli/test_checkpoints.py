"""``reachjax.cli.checkpoints``: the provenance of ``--checkpoint`` names the training step actually
loaded."""

from __future__ import annotations

import warnings

import pytest

from reachjax.cli import checkpoint_provenance
from reachjax.systems import make_system
from reachjax.training.deepreach import (
    TrainSettings,
    load_trained,
    restored_step,
    train,
)

TINY = TrainSettings(numpoints=64, pretrain_iters=3, counter_end=4, num_steps=8, num_src_samples=8, lr=1e-3,
                     hidden_features=16, num_hidden_layers=1, checkpoint_every=3, log_every=2, seed=1)


DUBINS_AVOID = make_system("dubins3d", "avoid")


@pytest.mark.slow
def test_training_step_names_the_step_actually_loaded_past_a_damaged_newest(tmp_path):
    run = tmp_path / "run"
    train(DUBINS_AVOID, TINY, run, progress=False)  # checkpoints 3, 6, 8
    assert checkpoint_provenance(str(run))["training_step"] == 8
    for data in (run / "checkpoints" / "8").glob("default/**/d/*"):
        data.write_bytes(b"bit rot")
    with pytest.warns(RuntimeWarning, match="using the previous good one, step 6"):
        loaded = load_trained(run)
    assert restored_step(run) == 6
    assert checkpoint_provenance(str(run))["training_step"] == 6  # the certified weights, not the damaged step
    assert checkpoint_provenance(str(run / "checkpoints" / "3"))["training_step"] == 3
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert loaded.fingerprint() == load_trained(run / "checkpoints" / "6").fingerprint()
