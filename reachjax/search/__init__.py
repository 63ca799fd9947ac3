"""Searches in the learned set: the counterexample falsifier, the adversarial disturbance search
and the pairwise grid checks of multi-vehicle states.
"""

from reachjax.search.adversary import Adversarial as Adversarial
from reachjax.search.adversary import AdversarySearch as AdversarySearch
from reachjax.search.adversary import AdversarySettings as AdversarySettings
from reachjax.search.adversary import adversarial_rollout as adversarial_rollout
from reachjax.search.adversary import signal_rollout as signal_rollout
from reachjax.search.falsifier import FALSIFY_METHODS as FALSIFY_METHODS
from reachjax.search.falsifier import Falsification as Falsification
from reachjax.search.falsifier import FalsifySettings as FalsifySettings
from reachjax.search.falsifier import falsify as falsify
from reachjax.search.pairwise import PairwiseBRT as PairwiseBRT
from reachjax.search.pairwise import check_proofs as check_proofs
from reachjax.search.pairwise import load_pairwise_brt as load_pairwise_brt
from reachjax.search.pairwise import proven_unsafe_volume as proven_unsafe_volume
from reachjax.search.pairwise import save_pairwise_brt as save_pairwise_brt
from reachjax.search.pairwise import solve_pairwise_brt as solve_pairwise_brt
