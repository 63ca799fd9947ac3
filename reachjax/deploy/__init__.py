"""Deploying a certified set: a safety filter around any nominal controller, the filtered loop
as a policy ``verify`` certifies, and one exported artifact (StableHLO modules and
``certificate.json``) that ``reachjax/deploy/loader.py`` runs without reachjax (docs/deploy.md).
"""

from reachjax.deploy.closed_loop import ClosedLoop as ClosedLoop
from reachjax.deploy.closed_loop import Rate as Rate
from reachjax.deploy.closed_loop import certified_states as certified_states
from reachjax.deploy.closed_loop import simulate_exported as simulate_exported
from reachjax.deploy.closed_loop import simulate_filter as simulate_filter
from reachjax.deploy.export import Artifact as Artifact
from reachjax.deploy.export import export_filter as export_filter
from reachjax.deploy.filter import FILTER_MODES as FILTER_MODES
from reachjax.deploy.filter import FilteredPolicy as FilteredPolicy
from reachjax.deploy.filter import FilterOutput as FilterOutput
from reachjax.deploy.filter import SafetyFilter as SafetyFilter
from reachjax.deploy.filter import box_qp as box_qp
from reachjax.deploy.filter import filter_policy as filter_policy
