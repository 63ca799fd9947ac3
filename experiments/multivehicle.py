"""9D multi-vehicle collision avoidance (paper Sec. 5.1); ``make multivehicle``.

``quick`` and ``paper`` start from the DeepReach model shipped with reachjax
(``pretrained:multivehicle_avoid``); ``smoke`` trains a tiny network.
"""

import numpy as np

from experiments import presets
from experiments.common import SliceSpec, Study, study_main
from reachjax.systems import make_system
from reachjax.training.loading import system_from_settings


def build(preset: str, checkpoint: str | None = None) -> Study:
    if checkpoint is None and preset != "smoke":
        checkpoint = "pretrained:multivehicle_avoid"
    # ego car free in (x1, y1); others at (-0.4, 0) and (0.4, 0); headings pi/2, pi/4, 3pi/4
    state = (0.0, 0.0, -0.4, 0.0, 0.4, 0.0, np.pi / 2, np.pi / 4, 3 * np.pi / 4)
    return Study(
        name="multivehicle",
        system=(system_from_settings(checkpoint) if checkpoint else None) or make_system("multivehicle"),
        verify=presets.verify_settings(preset, "multivehicle"),
        retrain=presets.retrain_settings(preset, "multivehicle"),
        slice=SliceSpec(dims=(0, 1), state=state), checkpoint=checkpoint,
        train_preset="paper" if preset == "paper" else "quick",
        train_overrides=presets.SMOKE_TRAIN if preset == "smoke" else (),
        rollout=presets.rollout_settings(preset), falsify=presets.falsify_settings(preset),
        pairwise_resolution=presets.pairwise_resolution(preset))


if __name__ == "__main__":
    study_main(build)
