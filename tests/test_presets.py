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

SNAPSHOT = Path(__file__).parent / "data" / "presets" / "presets.json"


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
