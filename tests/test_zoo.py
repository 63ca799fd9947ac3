"""``reachjax.zoo``: the DeepReach networks shipped as package data: names, files, loading,
``pretrained:NAME``, their hashes."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

import reachjax as rj
from reachjax.training.loading import load_value_model, system_from_settings
from reachjax.zoo import pretrained_dir, resolve_checkpoint

NAMES = ("multivehicle_avoid", "dubins3d_expert_avoid", "dubins3d_expert_reach", "dubins3d_poor_avoid")


def test_names_files_settings_and_licence_ship_with_the_package():
    assert rj.pretrained_names() == NAMES
    folder = pretrained_dir()
    assert folder.is_relative_to(rj.__path__[0]) and folder.name == "deepreach_checkpoints"
    settings = json.loads((folder / "settings.json").read_text())
    assert {k for k in settings if not k.startswith("_")} == {f"{name}.pth" for name in NAMES}
    assert sorted(p.name for p in folder.glob("*.pth")) == sorted(f"{name}.pth" for name in NAMES)
    assert "MIT License" in (folder / "LICENSE").read_text()
    for name in NAMES:
        path = rj.pretrained_path(name)
        assert path == folder / f"{name}.pth" and path.stat().st_size > 3_000_000


def test_pretrained_is_load_value_model_of_the_shipped_file():
    value = rj.pretrained("dubins3d_poor_avoid")
    ref = load_value_model(rj.pretrained_path("dubins3d_poor_avoid"))
    assert value.model == ref.model and value.model.normalisation.angle_alpha_factor == 1.0  # from settings.json
    assert value.fingerprint() == ref.fingerprint()
    assert jax.tree.structure(value.params) == jax.tree.structure(ref.params)
    for a, b in zip(jax.tree.leaves(value.params), jax.tree.leaves(ref.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_pretrained_spelling_is_a_checkpoint_path():
    path = rj.pretrained_path("dubins3d_expert_reach")
    assert resolve_checkpoint("pretrained:dubins3d_expert_reach") == path
    assert resolve_checkpoint(str(path)) == path
    value = load_value_model("pretrained:dubins3d_expert_reach")
    assert value.system == system_from_settings(path) and str(value.system.mode) == "reach"
    assert system_from_settings("pretrained:dubins3d_expert_reach") == value.system


@pytest.mark.parametrize("call", [rj.pretrained, rj.pretrained_path, lambda n: load_value_model(f"pretrained:{n}")])
def test_an_unknown_name_lists_the_valid_ones(call):
    with pytest.raises(ValueError, match="unknown pretrained network 'nope'; expected one of: " + ", ".join(NAMES)):
        call("nope")


def test_multivehicle_study_starts_from_the_shipped_network():
    from experiments import multivehicle

    study = multivehicle.build("quick")
    assert study.checkpoint == "pretrained:multivehicle_avoid"
    assert study.system == system_from_settings(rj.pretrained_path("multivehicle_avoid"))
    assert multivehicle.build("smoke").checkpoint is None


def test_every_packaged_file_has_its_sha256_shipped_and_listed_in_package_data():
    import hashlib
    import tomllib
    from pathlib import Path

    folder = pretrained_dir()
    lines = (folder / "SHA256SUMS").read_text().splitlines()
    sums = {name: digest for digest, name in (line.split("  ", 1) for line in lines)}
    assert set(sums) == {p.name for p in folder.iterdir()} - {"SHA256SUMS"}
    for name, digest in sums.items():
        assert hashlib.sha256((folder / name).read_bytes()).hexdigest() == digest
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert "data/deepreach_checkpoints/SHA256SUMS" in pyproject["tool"]["setuptools"]["package-data"]["reachjax"]


@pytest.fixture
def shipped_copy(tmp_path, monkeypatch):
    """A copy of the shipped folder standing in for it (``pretrained_dir`` points there)."""
    import shutil

    import reachjax.zoo as zoo

    copy = tmp_path / "deepreach_checkpoints"
    shutil.copytree(pretrained_dir(), copy)
    monkeypatch.setattr(zoo, "pretrained_dir", lambda: copy)
    return copy


def test_a_tampered_shipped_network_is_refused_naming_the_file(shipped_copy):
    from reachjax.zoo import ShippedFileError

    assert rj.pretrained("dubins3d_poor_avoid").model is not None  # the untouched copy loads
    pth = shipped_copy / "dubins3d_poor_avoid.pth"
    data = bytearray(pth.read_bytes())
    data[-4096] ^= 0x80  # one sign bit in the tensors' storage
    pth.write_bytes(bytes(data))
    with pytest.raises(ShippedFileError, match=r"dubins3d_poor_avoid\.pth was changed"):
        rj.pretrained("dubins3d_poor_avoid")
    with pytest.raises(ShippedFileError, match=r"dubins3d_poor_avoid\.pth was changed"):
        load_value_model(pth, rj.make_system("dubins3d", "avoid"))


def test_edited_shipped_settings_are_refused_naming_the_file(shipped_copy):
    from reachjax.zoo import ShippedFileError

    settings = shipped_copy / "settings.json"
    settings.write_text(settings.read_text().replace('"velocity": 0.6', '"velocity": 0.7', 1))
    with pytest.raises(ShippedFileError, match=r"settings\.json was changed"):
        rj.pretrained("dubins3d_expert_avoid")
    (shipped_copy / "extra.pth").write_bytes(b"x")
    with pytest.raises(ShippedFileError, match=r"extra\.pth lies in the shipped folder"):
        load_value_model(shipped_copy / "extra.pth", rj.make_system("dubins3d", "avoid"))
