"""The MLP backbone and the MLP-BC actor (:class:`MLPBCActor`), the baseline MCNN wraps.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP, TanhModule

from torchrl_mcnn.functional import (
    SquashName,
    squash,
)
from torchrl_mcnn.modules.normalization import ActionScaler, ObservationScaler

__all__ = [
    "MLPBCActor",
    "make_mlp",
]


def make_mlp(in_features: int, out_features: int, num_cells: Sequence[int] = (256, 256)) -> MLP:
    """The paper's backbone: a torchrl ``MLP`` with ReLU hidden layers (256-256 by default)."""
    return MLP(in_features=in_features, out_features=out_features, num_cells=list(num_cells), activation_class=nn.ReLU)


def _wrap_backbone(
    backbone: nn.Module | TensorDictModuleBase | None,
    obs_dim: int,
    action_dim: int,
    num_cells: Sequence[int],
    in_key: NestedKey,
    out_key: NestedKey,
) -> TensorDictModuleBase:
    if backbone is None:
        backbone = make_mlp(obs_dim, action_dim, num_cells)
    if isinstance(backbone, TensorDictModuleBase):
        return backbone
    return TensorDictModule(backbone, in_keys=[in_key], out_keys=[out_key])


class MLPBCActor(TensorDictSequential):
    """The MLP-BC baseline: the same z-scored MLP with a tanh head (torchrl's ``TanhModule``), and no memories.

    Args:
        loc: ``(D,)`` input mean (see :func:`input_normalization`: zeros for no normalization).
        scale: ``(D,)`` input scale (ones for no normalization).
        action_dim: ``A``.
        backbone: optional module replacing the default 256-256 ReLU MLP.
        action_spec / action_low / action_high: action bounds (default ``[-1, 1]``).
        head: ``"tanh"`` (default) or ``"hard"`` (clamp).
        input_clip: optional bound on the normalized input (``"zscore_clip"``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = MLPBCActor(torch.zeros(4), torch.ones(4), action_dim=2)
        >>> actor(TensorDict({"observation": torch.randn(3, 4)}, [3]))["action"].abs().max() <= 1
        tensor(True)
    """

    def __init__(
        self,
        loc: torch.Tensor,
        scale: torch.Tensor,
        action_dim: int,
        backbone: nn.Module | TensorDictModuleBase | None = None,
        *,
        action_spec=None,
        action_low=None,
        action_high=None,
        head: Literal["tanh", "hard"] = "tanh",
        num_cells: Sequence[int] = (256, 256),
        in_key: NestedKey = "observation",
        out_key: NestedKey = "action",
        input_clip: float | None = None,
    ):
        scaler = ActionScaler.from_spec(action_spec) if action_spec is not None else ActionScaler(
            action_low, action_high, action_dim=action_dim
        )
        norm_key, raw_key = ("mcnn", "observation"), ("mcnn", "raw_action")
        scaler_obs = ObservationScaler(
            torch.as_tensor(loc), torch.as_tensor(scale), in_key=in_key, out_key=norm_key, clip=input_clip
        )
        net = _wrap_backbone(backbone, scaler_obs.loc.shape[-1], action_dim, num_cells, norm_key, raw_key)
        if head == "tanh":
            # torchrl's TanhModule: low + (high - low) (tanh(x) + 1) / 2, the bounds checked by ActionScaler first
            head_module = TanhModule([net.out_keys[0]], [out_key], low=scaler.low, high=scaler.high)
        elif head == "hard":
            # TanhModule has no clamp head (its clamp=True only keeps tanh off +-1): ours for "hard"
            head_module = _SquashHead(scaler, head, net.out_keys[0], out_key)
        else:
            raise ValueError(f"MLPBCActor: head must be 'tanh' or 'hard', got {head!r}.")
        super().__init__(scaler_obs, net, head_module)
        self._register_load_state_dict_pre_hook(_rename_old_head_keys, with_module=True)

    @property
    def action_low(self) -> torch.Tensor:
        """The lower action bounds (env units)."""
        return _head_bounds(self.module[2])[0]

    @property
    def action_high(self) -> torch.Tensor:
        """The upper action bounds (env units)."""
        return _head_bounds(self.module[2])[1]


def _head_bounds(head: TensorDictModuleBase) -> tuple[torch.Tensor, torch.Tensor]:
    if isinstance(head, TanhModule):
        key = _tanh_buffer_prefix(head.out_keys[0])
        return getattr(head, f"{key}_low"), getattr(head, f"{key}_high")
    return head.action_scaler.low, head.action_scaler.high


def _tanh_buffer_prefix(out_key: NestedKey) -> str:
    # how TanhModule names its bound buffers
    return out_key if isinstance(out_key, str) else "_".join(out_key)


def _rename_old_head_keys(module: MLPBCActor, state_dict, prefix, *args) -> None:
    """Loads checkpoints written before the tanh head was torchrl's TanhModule (``module.2.action_scaler.*``)."""
    head = module.module[2]
    if not isinstance(head, TanhModule):
        return
    key = _tanh_buffer_prefix(head.out_keys[0])
    for bound in ("low", "high"):
        old = f"{prefix}module.2.action_scaler.{bound}"
        if old in state_dict:
            state_dict[f"{prefix}module.2.{key}_{bound}"] = state_dict.pop(old)


class _SquashHead(TensorDictModuleBase):
    def __init__(self, scaler: ActionScaler, kind: SquashName, in_key: NestedKey, out_key: NestedKey):
        super().__init__()
        self.action_scaler = scaler
        self.kind = kind
        self.in_keys = [in_key]
        self.out_keys = [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raw = tensordict.get(self.in_keys[0])
        tensordict.set(self.out_keys[0], self.action_scaler.unnormalize(squash(raw, self.kind)))
        return tensordict
