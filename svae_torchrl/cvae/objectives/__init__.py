"""The paper's objectives (eqs. 1, 6, 7) and our composition loss, as TorchRL LossModules.

Every loss reads a composition batch (layout in :mod:`svae_torchrl.keys`) and returns a TensorDict whose
``loss_*`` entries sum to the objective to minimise, beside detached diagnostics.
"""

from svae_torchrl.cvae.objectives._composition import CompositionLoss, TrajectoryMILoss
from svae_torchrl.cvae.objectives.composition_kl import CompositionKLLoss
from svae_torchrl.cvae.objectives.cvae import CVAELoss
from svae_torchrl.cvae.objectives.nonvariational_mi import NonVariationalMILoss
from svae_torchrl.cvae.objectives.variational_mi import VariationalMILoss

__all__ = [
    "CVAELoss",
    "CompositionKLLoss",
    "CompositionLoss",
    "NonVariationalMILoss",
    "TrajectoryMILoss",
    "VariationalMILoss",
]
