"""Losses (TorchRL loss modules).

* :mod:`~torchrl_mcnn.objectives.mcnn`: :class:`MCNNLoss`, behaviour cloning through the memory blend;
* :mod:`~torchrl_mcnn.objectives.diffusion`: :class:`DiffusionPolicyLoss` (epsilon or x0) and :class:`MCNNDiffusionLoss`;
* :mod:`~torchrl_mcnn.objectives.bet`: :class:`BeTLoss` and :class:`MCNNBeTLoss` (focal bin loss + offset MSE);
* :mod:`~torchrl_mcnn.objectives.calql`: :class:`CalQLLoss` (torchrl's CQL with Cal-QL's calibrated penalty) and
  :func:`mc_return`, for offline-to-online fine-tuning.
"""

from torchrl_mcnn.objectives.bet import BeTLoss, MCNNBeTLoss, focal_loss
from torchrl_mcnn.objectives.calql import CalQLLoss, mc_return
from torchrl_mcnn.objectives.diffusion import DiffusionPolicyLoss, MCNNDiffusionLoss
from torchrl_mcnn.objectives.mcnn import MCNNLoss

__all__ = ["MCNNLoss", "DiffusionPolicyLoss", "MCNNDiffusionLoss", "BeTLoss", "MCNNBeTLoss", "focal_loss", "CalQLLoss", "mc_return"]
