"""Closed-loop simulation: Euler rollouts with diffrax, disturbance models, early-exit rollouts, sharding over
devices, the engine verify runs on, the resumable rollout cache and set sampling.
"""

from reachjax.simulate.cache import RolloutCache as RolloutCache
from reachjax.simulate.disturbance import DisturbanceModel as DisturbanceModel
from reachjax.simulate.disturbance import LearnedDisturbance as LearnedDisturbance
from reachjax.simulate.disturbance import PolicyDisturbance as PolicyDisturbance
from reachjax.simulate.disturbance import SampledDisturbance as SampledDisturbance
from reachjax.simulate.disturbance import as_disturbance as as_disturbance
from reachjax.simulate.early_exit import early_exit_rollout as early_exit_rollout
from reachjax.simulate.engine import Engine as Engine
from reachjax.simulate.parallel import device_mesh as device_mesh
from reachjax.simulate.parallel import initialize_distributed as initialize_distributed
from reachjax.simulate.rollouts import Rollouts as Rollouts
from reachjax.simulate.rollouts import RolloutSettings as RolloutSettings
from reachjax.simulate.rollouts import rollout as rollout
from reachjax.simulate.rollouts import rollout_one as rollout_one
from reachjax.simulate.sampling import SetSampler as SetSampler
