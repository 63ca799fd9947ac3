"""Value functions: the Value base and its kinds (a SIREN network, any JAX function), the
SIREN itself, input normalisation and the safe import of DeepReach checkpoints.
"""

from reachjax.value.base import HeldControl as HeldControl
from reachjax.value.base import NeuralValue as NeuralValue
from reachjax.value.base import Value as Value
from reachjax.value.base import ValueFunction as ValueFunction
from reachjax.value.base import ValueModel as ValueModel
from reachjax.value.base import as_value as as_value
from reachjax.value.base import batched_values as batched_values
from reachjax.value.base import chunked_values as chunked_values
from reachjax.value.deepreach_io import CheckpointError as CheckpointError
from reachjax.value.deepreach_io import load_deepreach_model as load_deepreach_model
from reachjax.value.normalisation import Normalisation as Normalisation
from reachjax.value.normalisation import default_normalisation as default_normalisation
from reachjax.value.siren import Siren as Siren
from reachjax.value.siren import init_siren as init_siren
