"""Rocket landing with a no-go wall, reach-avoid (paper Sec. 5.3); ``make rocket-nogo``."""

from experiments.common import Study, study_main
from experiments.rocket_landing import build as build_rocket


def build(preset: str, checkpoint: str | None = None) -> Study:
    """The rocket landing study with the no-go wall (``rocket_landing_nogo``)."""
    return build_rocket(preset, checkpoint, name="rocket_landing_nogo")


build.__doc__ = __doc__

if __name__ == "__main__":
    study_main(build)
