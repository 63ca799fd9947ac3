"""6D rocket landing, a reach problem (paper Sec. 5.2); ``make rocket``."""

from experiments import presets
from experiments.common import SliceSpec, Study, study_main
from reachjax.systems import make_system


def build(preset: str, checkpoint: str | None = None, name: str = "rocket_landing") -> Study:
    # (px, py) plane at th = 0, vx = 150, vy = -5, om = 0 (docs/method.md §8)
    state = (0.0, 0.0, 0.0, 150.0, -5.0, 0.0)
    return Study(
        name=name, system=make_system(name),
        verify=presets.verify_settings(preset, name),
        retrain=presets.retrain_settings(preset, name),
        slice=SliceSpec(dims=(0, 1), state=state), checkpoint=checkpoint,
        train_preset="paper" if preset == "paper" else "quick",
        train_overrides=presets.SMOKE_TRAIN if preset == "smoke" else (),
        rollout=presets.rollout_settings(preset), falsify=presets.falsify_settings(preset))


if __name__ == "__main__":
    study_main(build)
