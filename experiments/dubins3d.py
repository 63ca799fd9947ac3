"""Dubins3D avoid: the pipeline on a system with a grid ground truth; ``make dubins3d``."""

from experiments import presets
from experiments.common import SliceSpec, Study, study_main
from reachjax.systems import make_system
from reachjax.training.loading import system_from_settings


def build(preset: str, checkpoint: str | None = None) -> Study:
    # a given DeepReach checkpoint brings its own normalisation (its settings file), if any
    system = (system_from_settings(checkpoint) if checkpoint else None) or make_system("dubins3d", "avoid")
    return Study(
        name="dubins3d", system=system,
        verify=presets.verify_settings(preset, "dubins3d"),
        retrain=presets.retrain_settings(preset, "dubins3d"),
        slice=SliceSpec(dims=(0, 1), state=(0.0, 0.0, 0.0)), checkpoint=checkpoint,
        train_preset="paper" if preset == "paper" else "quick",
        train_overrides=presets.SMOKE_TRAIN if preset == "smoke" else (),
        rollout=presets.rollout_settings(preset), falsify=presets.falsify_settings(preset))


if __name__ == "__main__":
    study_main(build)
