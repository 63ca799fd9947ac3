"""The paper's pipeline end to end: train or load, verify, label, refit, re-verify, falsify,
figures, with every finished step cached.
"""

from reachjax.study.pipeline import SliceSpec as SliceSpec
from reachjax.study.pipeline import Study as Study
from reachjax.study.pipeline import StudyResult as StudyResult
from reachjax.study.pipeline import run_study as run_study
