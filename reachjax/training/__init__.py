"""Training neural value functions: the DeepReach HJB-VI training, the outlier-adjusted refit
on rollout cost labels, the losses, the host loop, checkpoints and loading of networks.
"""

from reachjax.training.checkpoints import CheckpointDamaged as CheckpointDamaged
from reachjax.training.checkpoints import CheckpointStore as CheckpointStore
from reachjax.training.checkpoints import RunDirectoryError as RunDirectoryError
from reachjax.training.deepreach import TrainResult as TrainResult
from reachjax.training.deepreach import TrainSettings as TrainSettings
from reachjax.training.deepreach import load_trained as load_trained
from reachjax.training.deepreach import preset_settings as preset_settings
from reachjax.training.deepreach import train as train
from reachjax.training.loading import CheckpointSettingsError as CheckpointSettingsError
from reachjax.training.loading import load_value_model as load_value_model
from reachjax.training.loading import pretrained as pretrained
from reachjax.training.losses import boundary_loss as boundary_loss
from reachjax.training.losses import hjb_residual as hjb_residual
from reachjax.training.losses import pde_loss as pde_loss
from reachjax.training.refit import Labels as Labels
from reachjax.training.refit import RefitResult as RefitResult
from reachjax.training.refit import RetrainSettings as RetrainSettings
from reachjax.training.refit import cost_labels as cost_labels
from reachjax.training.refit import retrain as retrain
from reachjax.training.runner import LoopSettings as LoopSettings
from reachjax.training.runner import TrainingDiverged as TrainingDiverged
from reachjax.training.runner import run_steps as run_steps
