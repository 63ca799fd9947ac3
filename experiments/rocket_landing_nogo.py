"""Rocket landing with a no-go wall, reach-avoid (paper Sec. 5.3); ``make rocket-nogo``."""

import functools

from experiments.common import study_main
from experiments.rocket_landing import build as build_rocket

build = functools.partial(build_rocket, name="rocket_landing_nogo")
build.__doc__ = __doc__

if __name__ == "__main__":
    study_main(build)
