r"""Losses (TorchRL ``LossModule``\ s): :class:`MCNNLoss`, behaviour cloning through the memory blend."""

from torchrl_mcnn.objectives.mcnn import MCNNLoss

__all__ = ["MCNNLoss"]
