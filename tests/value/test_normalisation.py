"""Network normalisation belongs to the value model and its checkpoint, not to the system."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import reachjax as rj
from reachjax.systems import make_system
from reachjax.training.deepreach import TrainSettings, load_trained, train
from reachjax.value.base import ValueModel
from reachjax.value.normalisation import Normalisation, default_normalisation, split_legacy_system_dict
from tests.toys import Offset

A = 1.2 * np.pi  # the shipped systems' angle scaling, alpha = 1.2 (docs/method.md §2)


#: The formulas the shipped systems held before the normalisation left them (the table of docs/method.md §2).
BEFORE = {
    "dubins3d": ((0.0,) * 3, (1.0, 1.0, A), 0.25, 0.5, 0.02, False, 0),
    "air3d": ((0.0,) * 3, (1.0, 1.0, A), 0.25, 0.5, 0.02, False, 0),
    "dubins_pair": ((0.0,) * 3, (1.6, 1.6, A), 0.25, 0.5, 0.02, False, 0),
    "multivehicle": ((0.0,) * 9, (1.0,) * 6 + (A,) * 3, 0.25, 0.5, 0.02, False, 0),
    "rocket_landing": ((0.0, 80.0, 0.0, 0.0, 0.0, 0.0), (150.0, 70.0, A, 200.0, 200.0, 10.0), 0.0, 1.0, 0.02, True, 1),
    "rocket_landing_nogo": ((0.0, 80.0, 0.0, 0.0, 0.0, 0.0), (150.0, 70.0, A, 200.0, 200.0, 10.0), 0.0, 1.0, 0.02,
                            True, 0),
}


@pytest.mark.parametrize("name", sorted(BEFORE))
def test_defaults_reproduce_the_shipped_systems_numbers_exactly(name):
    system = make_system(name)
    norm = default_normalisation(system)
    mean, var, vmean, vvar, normto, diff, extra = BEFORE[name]
    assert (norm.state_mean, norm.state_var, norm.value_mean, norm.value_var, norm.value_normto, norm.diff_model,
            norm.extra_inputs, norm.angle_alpha_factor) == (mean, var, vmean, vvar, normto, diff, extra, 1.2)
    assert not any(hasattr(system, f) for f in ("state_mean", "state_var", "value_mean", "angle_alpha_factor"))
    poor = default_normalisation(system, angle_alpha_factor=1.0)
    assert poor.state_var == tuple(np.pi if i in system.angle_dims else v for i, v in enumerate(var))


def test_a_users_system_declares_none_and_gets_its_test_box():
    norm = default_normalisation(Offset())
    assert norm.state_mean == (2.0, 1.0, 0.0) and norm.state_var == (2.0, 2.0, np.pi)  # angles by pi
    assert (norm.value_mean, norm.value_var, norm.value_normto, norm.diff_model, norm.extra_inputs) == (
        0.25, 0.5, 0.02, False, 0)
    assert norm.angle_alpha_factor == 1.0
    assert default_normalisation(rj.make_system("dubins3d"), value_var=2.0).value_var == 2.0
    with pytest.raises(TypeError, match="unknown fields"):
        default_normalisation(Offset(), state_scale=1.0)


def test_value_model_takes_the_normalisation():
    system = Offset()
    model = ValueModel(system, 8, 1)
    assert model.normalisation == default_normalisation(system)
    assert model == ValueModel(system, 8, 1, normalisation=default_normalisation(system)) and hash(model)
    custom = Normalisation(state_mean=(1.0, 1.0, 0.0), state_var=(4.0, 4.0, 2 * np.pi), value_mean=0.0,
                           value_var=1.0, extra_inputs=2)
    other = ValueModel(system, 8, 1, normalisation=custom)
    assert other != model and other.in_features == 1 + 3 + 2
    x = jnp.array([3.0, -1.0, np.pi])
    np.testing.assert_allclose(other.network_input(0.5, x), [0.5, 0.5, -0.5, 0.5, 0.0, 0.0])
    params = other.init(jax.random.PRNGKey(0))
    _value, grad = other.bind(params).value_and_grad(0.5, x)
    np.testing.assert_allclose(grad, jax.grad(lambda y: other.bind(params).value(0.5, y))(x), rtol=1e-5, atol=1e-6)
    assert other.config()["normalisation"] == custom.to_dict() and Normalisation.from_dict(custom.to_dict()) == custom
    with pytest.raises(ValueError, match="the normalisation has 2 state coordinates"):
        ValueModel(system, normalisation=Normalisation(state_mean=(0.0, 0.0), state_var=(1.0, 1.0)))
    with pytest.raises(TypeError, match=r"normalisation must be an rj\.Normalisation"):
        ValueModel(system, normalisation={"state_var": (1.0,)})
    for bad, match in [({"state_var": (1.0, 0.0, 1.0)}, "state_var positive"), ({"value_normto": 0.0}, "value_normto"),
                       ({"extra_inputs": -1}, "extra_inputs"), ({"angle_alpha_factor": float("nan")},
                                                                "angle_alpha_factor must be a positive finite")]:
        with pytest.raises(ValueError, match=match):
            dataclasses.replace(default_normalisation(system), **bad)


def test_shipped_networks_carry_their_settings_normalisation():
    poor = rj.pretrained("dubins3d_poor_avoid")
    assert poor.model.normalisation == default_normalisation(poor.system, angle_alpha_factor=1.0)
    multi = rj.pretrained("multivehicle_avoid")  # its settings give state_var alone: alpha 1.2 is read off it
    assert multi.model.normalisation == default_normalisation(multi.system)


def test_a_training_run_records_its_normalisation_and_older_runs_load(tmp_path):
    system = make_system("dubins3d", t_max=0.1)
    norm = default_normalisation(system, angle_alpha_factor=1.0)
    tiny = TrainSettings(numpoints=32, pretrain_iters=1, counter_end=1, num_steps=2, num_src_samples=8,
                         hidden_features=8, num_hidden_layers=1, checkpoint_every=1, log_every=1)
    run = train(system, tiny, tmp_path / "run", normalisation=norm, progress=False)
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["normalisation"] == json.loads(json.dumps(norm.to_dict()))
    assert "angle_alpha_factor" not in config["system"]
    loaded = load_trained(tmp_path / "run")
    assert loaded.model == run.value.model and loaded.model.normalisation == norm
    with pytest.raises(ValueError, match=r"angle_alpha_factor is 1.0 in its config.json, but the given normalisation "
                                         r"has 1.2"):
        rj.load_value_model(tmp_path / "run", normalisation=default_normalisation(system))
    # a run written when the system held the normalisation: its angle_alpha_factor lives in the system
    config["system"]["angle_alpha_factor"] = 1.0
    del config["normalisation"]
    (tmp_path / "run" / "config.json").write_text(json.dumps(config))
    assert load_trained(tmp_path / "run").model == run.value.model


def test_legacy_system_descriptions_split_off_their_normalisation():
    data, legacy = split_legacy_system_dict({"name": "dubins3d", "mode": "avoid", "angle_alpha_factor": 1.0})
    assert data == {"name": "dubins3d", "mode": "avoid"} and legacy == {"angle_alpha_factor": 1.0}
    assert split_legacy_system_dict({"name": "x", "v": 1}) == ({"name": "x", "v": 1}, {})
