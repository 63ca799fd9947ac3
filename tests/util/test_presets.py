"""Every preset value is the one it was before the presets became named constructors of the
settings classes: both the experiments' lookups and the constructors against a snapshot
(``tests/data/presets/presets.json``) taken before the move."""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path

from experiments import presets
from reachjax.systems import SYSTEMS
from reachjax.training.deepreach import TRAIN_PRESETS, preset_settings

SNAPSHOT = Path(__file__).resolve().parents[1] / "data" / "presets" / "presets.json"


def snapshot() -> dict:
    """The preset values of the code now, in the layout of ``presets.json``."""
    out: dict = {"train": {}, "study": {}, "smoke_train": [list(p) for p in presets.SMOKE_TRAIN]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # systems without presets of their own warn
        for name in sorted(SYSTEMS):
            for preset in TRAIN_PRESETS:
                out["train"][f"{name}/{preset}"] = dataclasses.asdict(preset_settings(name, None, preset))
    for study in sorted(presets.QUICK_SIZES):
        for preset in presets.STUDY_PRESETS:
            out["study"][f"{study}/{preset}"] = {
                "verify": dataclasses.asdict(presets.verify_settings(preset, study)),
                "retrain": dataclasses.asdict(presets.retrain_settings(preset, study)),
                "rollout": dataclasses.asdict(presets.rollout_settings(preset)),
                "falsify": dataclasses.asdict(presets.falsify_settings(preset)),
                "falsify_seed3": dataclasses.asdict(presets.falsify_settings(preset, seed=3)),
                "pairwise_resolution": list(presets.pairwise_resolution(preset))}
    return out


def test_every_preset_value_is_unchanged():
    old = json.loads(SNAPSHOT.read_text())
    now = json.loads(json.dumps(snapshot()))
    assert len(old["train"]) >= 12 and len(old["study"]) == 16
    for section in ("train", "study"):
        changed = sorted(k for k in old[section] if now[section].get(k) != old[section][k])
        assert not changed and set(now[section]) == set(old[section]), f"{section} presets changed: {changed}"
    assert now["smoke_train"] == old["smoke_train"]


def test_the_named_constructors_are_the_presets():
    import pytest

    from reachjax.search.falsifier import FalsifySettings
    from reachjax.search.pairwise import pairwise_resolution
    from reachjax.simulate.rollouts import RolloutSettings
    from reachjax.training.deepreach import TrainSettings
    from reachjax.training.refit import RetrainSettings
    from reachjax.verification import VerifySettings

    old = json.loads(SNAPSHOT.read_text())
    study = old["study"]
    for name in ("multivehicle", "dubins3d", "rocket_landing", "rocket_landing_nogo"):
        for preset, verify, retrain in (("smoke", VerifySettings.smoke(), RetrainSettings.smoke()),
                                        ("quick", VerifySettings.quick(name), RetrainSettings.quick(name)),
                                        ("paper", VerifySettings.paper(), RetrainSettings.paper()),
                                        ("paper-eps", VerifySettings.paper_eps(), RetrainSettings.paper_eps())):
            assert json.loads(json.dumps(dataclasses.asdict(verify))) == study[f"{name}/{preset}"]["verify"]
            assert dataclasses.asdict(retrain) == study[f"{name}/{preset}"]["retrain"]
        assert TrainSettings.quick(name) == preset_settings(name, None, "quick")
        assert dataclasses.asdict(TrainSettings.paper(name)) == old["train"][f"{name}/paper"]
        assert TrainSettings.smoke(name) == dataclasses.replace(TrainSettings.quick(name), **dict(presets.SMOKE_TRAIN))
    for preset, falsify in (("smoke", FalsifySettings.smoke()), ("quick", FalsifySettings.quick()),
                            ("paper", FalsifySettings.paper()), ("paper-eps", FalsifySettings.quick())):
        assert dataclasses.asdict(falsify) == study[f"dubins3d/{preset}"]["falsify"]
        assert list(pairwise_resolution(preset)) == study[f"dubins3d/{preset}"]["pairwise_resolution"]
    assert dataclasses.asdict(RolloutSettings.smoke()) == study["dubins3d/smoke"]["rollout"]
    assert VerifySettings.quick("dubins3d", n=7).n == 7 and RetrainSettings.quick("dubins3d", seed=3).seed == 3
    with pytest.raises(ValueError, match="unknown study 'unicycle'"):
        VerifySettings.quick("unicycle")
    with pytest.raises(ValueError, match="unknown study 'unicycle'"):
        RetrainSettings.preset("smoke", "unicycle")  # as the lookup always did, whatever the preset
    for bad in (lambda: VerifySettings.preset("fast", "dubins3d"), lambda: FalsifySettings.preset("fast"),
                lambda: RolloutSettings.preset("fast"), lambda: pairwise_resolution("fast"),
                lambda: TrainSettings.preset("fast", "dubins3d")):
        with pytest.raises(ValueError, match="unknown preset 'fast'"):
            bad()
