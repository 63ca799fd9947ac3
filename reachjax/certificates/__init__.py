"""Certificates from rollout outcomes: scenario and conformal bounds, volumes, the
procedures after the level sweep, the iterative baseline and the typed results (numpy and
scipy only: nothing here imports JAX).
"""

from reachjax.certificates.files import load_verification as load_verification
from reachjax.certificates.files import save_verification as save_verification
from reachjax.certificates.iterative import iterative_baseline as iterative_baseline
from reachjax.certificates.procedures import FINAL_CERTIFICATES as FINAL_CERTIFICATES
from reachjax.certificates.procedures import PROCEDURES as PROCEDURES
from reachjax.certificates.procedures import Samples as Samples
from reachjax.certificates.procedures import Sweep as Sweep
from reachjax.certificates.procedures import certify as certify
from reachjax.certificates.procedures import largest_volume_at as largest_volume_at
from reachjax.certificates.procedures import level_sweep as level_sweep
from reachjax.certificates.procedures import why_not_certified as why_not_certified
from reachjax.certificates.results import SCHEMA_VERSION as SCHEMA_VERSION
from reachjax.certificates.results import Certificate as Certificate
from reachjax.certificates.results import IterativeBaseline as IterativeBaseline
from reachjax.certificates.results import LearnedSet as LearnedSet
from reachjax.certificates.results import SweepRow as SweepRow
from reachjax.certificates.results import TubeCertificate as TubeCertificate
from reachjax.certificates.results import TubeSlice as TubeSlice
from reachjax.certificates.results import Verification as Verification
from reachjax.certificates.results import Volume as Volume
from reachjax.certificates.scenario import certificate_summary as certificate_summary
from reachjax.certificates.scenario import clopper_pearson_interval as clopper_pearson_interval
from reachjax.certificates.scenario import conformal_epsilon as conformal_epsilon
from reachjax.certificates.scenario import iterative_sample_size as iterative_sample_size
from reachjax.certificates.scenario import max_violations as max_violations
from reachjax.certificates.scenario import min_samples as min_samples
from reachjax.certificates.scenario import paired_difference_interval as paired_difference_interval
from reachjax.certificates.scenario import scenario_epsilon as scenario_epsilon
from reachjax.certificates.scenario import wilson_interval as wilson_interval
from reachjax.certificates.volumes import RejectionSample as RejectionSample
from reachjax.certificates.volumes import paired_volume_difference as paired_volume_difference
from reachjax.certificates.volumes import rejection_sample as rejection_sample
from reachjax.certificates.volumes import volume_fraction as volume_fraction
from reachjax.certificates.volumes import volume_of as volume_of
