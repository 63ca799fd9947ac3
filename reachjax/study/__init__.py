"""The paper's pipeline end to end: train or load, verify, label, refit, re-verify, falsify,
figures, with every finished step cached.
"""

from reachjax.study.disturbed import DisturbanceRow as DisturbanceRow
from reachjax.study.disturbed import DisturbedStudy as DisturbedStudy
from reachjax.study.disturbed import DisturbedStudyResult as DisturbedStudyResult
from reachjax.study.disturbed import GridTruth as GridTruth
from reachjax.study.disturbed import TubeRow as TubeRow
from reachjax.study.disturbed import run_disturbed_study as run_disturbed_study
from reachjax.study.pipeline import SliceSpec as SliceSpec
from reachjax.study.pipeline import Study as Study
from reachjax.study.pipeline import StudyResult as StudyResult
from reachjax.study.pipeline import run_study as run_study
