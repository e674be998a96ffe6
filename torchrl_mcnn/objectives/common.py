"""What the library's imitation losses share, on top of torchrl's ``LossModule``."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.objectives.common import LossModule

__all__ = ["ImitationLoss"]


class ImitationLoss(LossModule):
    """A ``LossModule`` with no value estimator whose ``in_keys`` follow its tensor keys.

    Subclasses list the keys they read in :meth:`_input_keys`; the optional ``pad_mask`` key is
    added, duplicates dropped, and the list is recomputed after :meth:`set_keys` (as torchrl's own
    losses cache their ``in_keys``).
    """

    _in_keys: list | None = None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # imitation losses have no value estimator

    def _input_keys(self) -> list:
        raise NotImplementedError

    @property
    def in_keys(self):
        if self._in_keys is None:
            keys = list(self._input_keys())
            if self.tensor_keys.pad_mask is not None:
                keys.append(self.tensor_keys.pad_mask)
            self._in_keys = list(dict.fromkeys(keys))
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        self._in_keys = None

    def _pad_valid(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """``~pad_mask`` (the elements that are not padding), as torchrl's ``BCLoss`` reads it; ``None`` without one."""
        if self.tensor_keys.pad_mask is None:
            return None
        pad = tensordict.get(self.tensor_keys.pad_mask, None)
        if pad is None:
            return None
        if pad.dtype != torch.bool:
            raise TypeError(
                f"{type(self).__name__}: pad_mask {self.tensor_keys.pad_mask!r} must be boolean (True = padded), "
                f"got {pad.dtype}."
            )
        return ~pad
