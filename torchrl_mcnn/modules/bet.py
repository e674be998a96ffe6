"""Behaviour transformers: :class:`BeTActor` (BeT, Shafiullah et al. 2022) and :class:`MCNNBeTActor` (MCNN+BeT).

Both follow the official MCNN code (``miniBET/behavior_transformer/bet.py``): a causal minGPT trunk
(:class:`MinGPT`, 6 layers, 6 heads, 120 embedding, dropout 0.1) over a window of observations
(10 by default), k-means action bins (:func:`fit_action_bins`, K = 64) and a linear head giving K
bin logits and K x A offsets per token. The action is taken from the **last** token: a bin ``k``
drawn from the softmax (multinomial, temperature 1; or its argmax), plus that bin's offset::

    BeT:       a = c_k + o_k
    MCNN+BeT:  a = a_m w + (1 - w) (c_k + 2 L clip_beta(o_k / 2)),   w = exp(-lambda d)

in normalized action units (``[-1, 1]`` through the ``Bounded`` action spec). The MCNN form is the
official one: the *offset* is blended, ``offset = (a_m - c_k) w + 2 L (1 - w) clip_beta(o / 2)``,
so at a memory (``w = 1``) the action is the memory's for any sampled bin. With ``clamp=True``
(default) the network term ``c_k + 2 L clip(o / 2)`` is clamped to the bounds (what the Adroit envs
do to any action), which keeps ``|a - a_m| <= 2 (1 - w)``; without it the bound is
``(2 + 2 L) (1 - w)`` (``|c_k| <= 1``: a centre is a mean of in-bound actions).

Observation windows: the actors read ``"observation_window"`` of shape ``(*B, window, D)``. In an
env, append :func:`make_bet_env_transform` (torchrl ``UnsqueezeTransform`` + ``CatFrames``, which
pads the first ``window - 1`` steps of an episode with its first observation); in training, take
windows from :class:`~torchrl_mcnn.data.windows.EpisodeWindows`, which pads the same way by default.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl_mcnn.modules.bet import BeTActor
    >>> obs, act = torch.randn(500, 4), torch.rand(500, 2) * 2 - 1
    >>> actor = BeTActor.from_data(obs, act, num_bins=8, window=3, n_layer=1, n_head=2, n_embd=16, seed=0)
    >>> td = actor(TensorDict({"observation_window": torch.randn(5, 3, 4)}, [5]))
    >>> td["action"].shape, td["bet", "bin"].shape
    (torch.Size([5, 2]), torch.Size([5]))
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torch.nn import functional as F
from torchrl.data import Bounded
from torchrl.envs import CatFrames, Compose, UnsqueezeTransform
from torchrl.envs.utils import ExplorationType, exploration_type

from torchrl_mcnn.functional import check_real, clip_beta, memory_weight
from torchrl_mcnn.memories.bank import MemoryBank, load_or_restore
from torchrl_mcnn.memories.kmeans import kmeans
from torchrl_mcnn.modules.mcnn import (
    MemoryLookup,
    check_k,
    check_memory_actions,
    check_memory_bank,
    knn_memory_term,
    memory_key_path,
)
from torchrl_mcnn.modules.normalization import ActionScaler, InputNorm, ObservationScaler, input_normalization

__all__ = [
    "BeTActor",
    "BeTBinSampler",
    "BeTNetwork",
    "MCNNBeTActor",
    "MCNNBeTBlend",
    "MinGPT",
    "SamplingMode",
    "fit_action_bins",
    "make_bet_env_transform",
]

logger = logging.getLogger(__name__)

#: How the bin is chosen: ``"sample"`` (multinomial, the official evaluation), ``"argmax"``, or
#: ``"exploration"`` (argmax under torchrl's DETERMINISTIC/MODE/MEAN exploration type, else sample).
SamplingMode = Literal["sample", "argmax", "exploration"]
_SAMPLING_MODES = ("sample", "argmax", "exploration")

WINDOW_KEY = "observation_window"


# ---------------------------------------------------------------------------------------- env side
def make_bet_env_transform(
    window: int, in_key: NestedKey = "observation", out_key: NestedKey = WINDOW_KEY
) -> Compose:
    """The env transform that writes ``out_key`` ``(*B, window, D)``: the last ``window`` observations.

    It is torchrl's ``UnsqueezeTransform(dim=-2)`` (``(D,) -> (1, D)``, since ``CatFrames`` stacks
    along an existing dim) followed by ``CatFrames(N=window, dim=-2)``. At a reset ``CatFrames`` fills
    the window with the first observation, so step ``t < window - 1`` of an episode sees
    ``[s_0] * (window - 1 - t) + [s_0, ..., s_t]``: the windows of
    :class:`~torchrl_mcnn.data.windows.EpisodeWindows` with ``pad="first"`` (its default).

    Examples:
        >>> t = make_bet_env_transform(10)
        >>> t[1].N, t[1].dim, t[1].in_keys
        (10, -2, ['observation_window'])
    """
    window = _check_window_size(window)
    return Compose(
        UnsqueezeTransform(dim=-2, in_keys=[in_key], out_keys=[out_key]),
        CatFrames(N=window, dim=-2, in_keys=[out_key]),
    )


def _check_window_size(window) -> int:
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"window (observations per BeT input) must be an int >= 1, got {window!r}.")
    return window


def check_window(tensordict: TensorDictBase, key: NestedKey, obs_dim: int, window: int) -> torch.Tensor:
    """The observation window at ``key``, ``(*B, T, obs_dim)`` with ``1 <= T <= window``, or a clear error."""
    x = tensordict.get(key, None)
    if x is None:
        raise KeyError(
            f"BeT: the input has no observation window {key!r} (keys: {list(tensordict.keys(True, True))}). "
            f"In an env append `make_bet_env_transform({window})`; in training take windows from "
            "`torchrl_mcnn.data.windows.EpisodeWindows`."
        )
    per_item = x.shape[tensordict.batch_dims:]
    if len(per_item) != 2:
        raise ValueError(
            f"BeT: {key!r} has shape {tuple(x.shape)} for batch size {tuple(tensordict.batch_size)}, i.e. "
            f"{tuple(per_item)} per item; expected (window, {obs_dim}): the observation history is missing. "
            f"In an env append `make_bet_env_transform({window})`."
        )
    if per_item[-1] != obs_dim:
        raise ValueError(f"BeT: {key!r} has shape {tuple(x.shape)}, expected (*B, T, {obs_dim}).")
    if not 1 <= per_item[0] <= window:
        raise ValueError(
            f"BeT: {key!r} holds windows of {per_item[0]} observations but the transformer was built for "
            f"window={window} (its position embedding); pass windows of at most {window}."
        )
    return x


# ---------------------------------------------------------------------------------------- bins
def fit_action_bins(
    actions: torch.Tensor, num_bins: int = 64, *, seed: int = 0, n_iter: int = 50
) -> torch.Tensor:
    """k-means bin centres ``(K, A)`` of (normalized) training actions, as BeT's ``KMeansDiscretizer``.

    Uses the library's :func:`~torchrl_mcnn.memories.kmeans.kmeans` (k-means++ seeding, where the
    official code seeds uniformly at random; 50 Lloyd iterations as official).

    Raises:
        ValueError: if ``actions`` is not ``(N, A)`` finite, or ``num_bins`` exceeds the number of
            distinct actions (k-means would give duplicate, never-chosen bins).

    Examples:
        >>> a = torch.tensor([[-1.0], [-0.9], [0.9], [1.0]])
        >>> fit_action_bins(a, 2).sort(0).values.squeeze(-1)
        tensor([-0.9500,  0.9500])
    """
    if actions.ndim != 2 or actions.shape[0] == 0:
        raise ValueError(f"fit_action_bins: actions must be (N, A) with N >= 1, got {tuple(actions.shape)}.")
    if not torch.isfinite(actions).all():
        raise ValueError("fit_action_bins: the actions contain NaN or inf; clean the dataset first.")
    if isinstance(num_bins, bool) or not isinstance(num_bins, int) or num_bins < 1:
        raise ValueError(f"fit_action_bins: num_bins must be an int >= 1, got {num_bins!r}.")
    distinct = torch.unique(actions, dim=0).shape[0]
    if num_bins > distinct:
        raise ValueError(
            f"fit_action_bins: num_bins={num_bins} but the training actions hold only {distinct} distinct "
            f"values; use num_bins <= {distinct}."
        )
    return kmeans(actions, num_bins, seed=seed, n_iter=n_iter, tol=0.0).to(actions.dtype)


# ---------------------------------------------------------------------------------------- trunk
class _CausalSelfAttention(nn.Module):
    def __init__(self, n_embd: int, n_head: int, dropout: float):
        super().__init__()
        self.n_head = n_head
        self.c_attn = nn.Linear(n_embd, 3 * n_embd)
        self.c_proj = nn.Linear(n_embd, n_embd)
        self.dropout = dropout
        self.resid_dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n, t, c = x.shape
        q, k, v = self.c_attn(x).split(c, dim=-1)
        q, k, v = (z.view(n, t, self.n_head, c // self.n_head).transpose(1, 2) for z in (q, k, v))
        y = F.scaled_dot_product_attention(
            q, k, v, dropout_p=self.dropout if self.training else 0.0, is_causal=True
        )
        return self.resid_dropout(self.c_proj(y.transpose(1, 2).reshape(n, t, c)))


class _Block(nn.Module):
    def __init__(self, n_embd: int, n_head: int, dropout: float):
        super().__init__()
        self.ln_1 = nn.LayerNorm(n_embd)
        self.attn = _CausalSelfAttention(n_embd, n_head, dropout)
        self.ln_2 = nn.LayerNorm(n_embd)
        self.mlp = nn.Sequential(
            nn.Linear(n_embd, 4 * n_embd), nn.GELU(), nn.Linear(4 * n_embd, n_embd), nn.Dropout(dropout)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.ln_1(x))
        return x + self.mlp(self.ln_2(x))


class MinGPT(nn.Module):
    """The minGPT trunk of BeT: linear token embedding, learned positions, causal pre-LN blocks.

    ``(*B, T, input_dim) -> (*B, T, output_dim)`` with ``T <= block_size``; token ``t`` sees tokens
    ``<= t`` only. Initialisation as minGPT (normal 0.02, residual projections ``0.02 / sqrt(2 n_layer)``).
    Attention runs through ``torch.nn.functional.scaled_dot_product_attention`` (``is_causal=True``).

    Args:
        input_dim: observation size.
        output_dim: feature size (official ``GPTConfig`` default: 256).
        block_size: the longest window (its position embedding).
        n_layer / n_head / n_embd: official MCNN+BeT: 6 / 6 / 120.
        dropout: on embeddings, attention and residuals (0.1).
    """

    def __init__(
        self,
        input_dim: int,
        output_dim: int = 256,
        *,
        block_size: int = 10,
        n_layer: int = 6,
        n_head: int = 6,
        n_embd: int = 120,
        dropout: float = 0.1,
    ):
        super().__init__()
        for name, value in (("input_dim", input_dim), ("output_dim", output_dim), ("block_size", block_size),
                            ("n_layer", n_layer), ("n_head", n_head), ("n_embd", n_embd)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"MinGPT: {name} must be an int >= 1, got {value!r}.")
        if n_embd % n_head:
            raise ValueError(f"MinGPT: n_embd={n_embd} must be a multiple of n_head={n_head}.")
        dropout = check_real("dropout", dropout, low=0.0)
        if dropout >= 1.0:
            raise ValueError(f"MinGPT: dropout must be < 1, got {dropout}.")
        self.block_size = block_size
        self.wte = nn.Linear(input_dim, n_embd)
        self.wpe = nn.Embedding(block_size, n_embd)
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(_Block(n_embd, n_head, dropout) for _ in range(n_layer))
        self.ln_f = nn.LayerNorm(n_embd)
        self.lm_head = nn.Linear(n_embd, output_dim, bias=False)
        self.apply(self._init_weights)
        for name, p in self.named_parameters():
            if name.endswith("c_proj.weight") or name.endswith("mlp.2.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * n_layer))

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, (nn.Linear, nn.Embedding)):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            if isinstance(module, nn.Linear) and module.bias is not None:
                nn.init.zeros_(module.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        *batch, t, d = x.shape
        if t > self.block_size:
            raise ValueError(f"MinGPT: a window of {t} tokens exceeds block_size={self.block_size}.")
        x = x.reshape(-1, t, d)
        h = self.drop(self.wte(x) + self.wpe(torch.arange(t, device=x.device)))
        for block in self.blocks:
            h = block(h)
        return self.lm_head(self.ln_f(h)).reshape(*batch, t, -1)


class BeTNetwork(TensorDictModuleBase):
    """Input scaling, trunk and head: writes the last token's bin logits ``(*B, K)`` and offsets ``(*B, K, A)``.

    :meth:`tokens` gives them for every token of the window (what the losses train).

    Args:
        input_scaler: the network's input normalization (reads the window key).
        trunk: a :class:`MinGPT`.
        num_bins / action_dim: ``K`` and ``A`` (the head is ``Linear(output_dim, K (A + 1))``, as the
            official one-layer ``MLP``).
        window: the longest window accepted.
        window_key: the observation window key; logits and offsets go to ``(prefix, "logits")`` and
            ``(prefix, "offsets")``.
    """

    def __init__(
        self,
        input_scaler: ObservationScaler,
        trunk: MinGPT,
        num_bins: int,
        action_dim: int,
        *,
        window: int,
        window_key: NestedKey = WINDOW_KEY,
        prefix: str = "bet",
    ):
        super().__init__()
        self.input_scaler = input_scaler
        self.trunk = trunk
        self.head = nn.Linear(trunk.lm_head.out_features, num_bins * (action_dim + 1))
        self.num_bins, self.action_dim, self.window = num_bins, action_dim, window
        self.obs_dim = trunk.wte.in_features
        self.window_key = window_key
        self.in_keys = [window_key]
        self.out_keys = [(prefix, "logits"), (prefix, "offsets")]

    def tokens(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(logits (*B, T, K), offsets (*B, T, K, A))`` for every token of the window."""
        check_window(tensordict, self.window_key, self.obs_dim, self.window)
        x = self.input_scaler(tensordict.select(self.window_key))
        x = x.get(self.input_scaler.out_keys[0])
        out = self.head(self.trunk(x))
        logits, offsets = out.split([self.num_bins, self.num_bins * self.action_dim], dim=-1)
        return logits, offsets.unflatten(-1, (self.num_bins, self.action_dim))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        logits, offsets = self.tokens(tensordict)
        tensordict.set(self.out_keys[0], logits[..., -1, :])
        tensordict.set(self.out_keys[1], offsets[..., -1, :, :])
        return tensordict


# ---------------------------------------------------------------------------------------- heads
class BeTBinSampler(TensorDictModuleBase):
    """Chooses a bin from the logits and writes ``action = c_k + o_k`` (env units) and ``(prefix, "bin")``.

    Args:
        bin_centers: ``(K, A)`` centres in normalized units.
        action_scaler: env <-> normalized action units.
        sampling: see :data:`SamplingMode` (default ``"sample"``, the official evaluation).
        temperature: of the softmax (official: 1).
        clamp: clamp the network's action to the bounds (what the Adroit envs do to any action).
        seed: seeds this module's own generator (``None``: torch's global RNG).
    """

    def __init__(
        self,
        bin_centers: torch.Tensor,
        action_scaler: ActionScaler,
        *,
        sampling: SamplingMode = "sample",
        temperature: float = 1.0,
        clamp: bool = True,
        seed: int | None = None,
        prefix: str = "bet",
        out_key: NestedKey = "action",
    ):
        super().__init__()
        if bin_centers.ndim != 2 or bin_centers.shape[-1] != action_scaler.low.shape[-1]:
            raise ValueError(
                f"BeT: bin_centers must be (K, {action_scaler.low.shape[-1]}), got {tuple(bin_centers.shape)}."
            )
        if not torch.isfinite(bin_centers).all() or bin_centers.abs().max() > 1.0 + 1e-5:
            raise ValueError(
                "BeT: bin_centers must be finite and in normalized units [-1, 1] (fit them on "
                "`ActionScaler.normalize(actions)`)."
            )
        self.register_buffer("centers", bin_centers.detach().clone().to(action_scaler.low.dtype))
        self.action_scaler = action_scaler
        self.sampling = _check_sampling(sampling)
        self.temperature = check_real("temperature", temperature, low=0.0, low_inclusive=False)
        self.clamp = bool(clamp)
        self.seed = seed
        self._generator: torch.Generator | None = None
        self.in_keys = [(prefix, "logits"), (prefix, "offsets")]
        self.out_keys = [out_key, (prefix, "bin")]

    @property
    def num_bins(self) -> int:
        return self.centers.shape[0]

    def set_seed(self, seed: int | None) -> None:
        """Reseeds the bin sampler (``None``: torch's global RNG)."""
        self.seed, self._generator = seed, None

    def _gen(self, device: torch.device) -> torch.Generator | None:
        if self.seed is None:
            return None
        if self._generator is None or self._generator.device != device:
            self._generator = torch.Generator(device=device).manual_seed(int(self.seed))
        return self._generator

    def choose(self, logits: torch.Tensor) -> torch.Tensor:
        """The bin index ``(*B,)``: a multinomial draw from ``softmax(logits / T)``, or the argmax."""
        deterministic = self.sampling == "argmax" or (
            self.sampling == "exploration"
            and exploration_type() in (ExplorationType.DETERMINISTIC, ExplorationType.MODE, ExplorationType.MEAN)
        )
        if deterministic:
            return logits.argmax(-1)
        probs = torch.softmax(logits / self.temperature, dim=-1)
        flat = probs.reshape(-1, probs.shape[-1])
        return torch.multinomial(flat, 1, generator=self._gen(flat.device)).reshape(probs.shape[:-1])

    def _network_action(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        logits, offsets = (tensordict.get(k) for k in self.in_keys[:2])
        k = self.choose(logits)
        center = self.centers[k]
        offset = offsets.gather(-2, k[..., None, None].expand(*k.shape, 1, offsets.shape[-1])).squeeze(-2)
        return k, center, offset

    def _bounded(self, action_env: torch.Tensor) -> torch.Tensor:
        if not self.clamp:
            return action_env
        return torch.maximum(torch.minimum(action_env, self.action_scaler.high), self.action_scaler.low)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k, center, offset = self._network_action(tensordict)
        tensordict.set(self.out_keys[0], self._bounded(self.action_scaler.unnormalize(center + offset)))
        tensordict.set(self.out_keys[1], k)
        return tensordict


def _check_sampling(sampling) -> str:
    if sampling not in _SAMPLING_MODES:
        raise ValueError(f"Unknown sampling {sampling!r}; use one of {', '.join(map(repr, _SAMPLING_MODES))}.")
    return sampling


class MCNNBeTBlend(BeTBinSampler):
    """MCNN+BeT's head: ``a = a_m w + (1 - w) (c_k + 2 L clip_beta(o_k / 2))`` (the official offset blend).

    Reads the logits, offsets and the nearest memory's action and distance (the ``k`` nearest with
    ``k > 1``, through :func:`~torchrl_mcnn.modules.mcnn.knn_memory_term`); writes ``action``,
    ``(prefix, "bin")`` and ``(memory_key, "weight")``. The blend is computed in env units
    (``a_m w + (1 - w) unnormalize(...)``, the same action since the map is affine), so ``w = 1``
    returns the memory action bit for bit.

    Args:
        lamda: effective ``lambda`` (official MCNN+BeT: 1, no x10).
        lipschitz: ``L`` (1).
        k / temperature: nearest memories in the memory term and the kernel's ``T``.
        other arguments: as :class:`BeTBinSampler`.
    """

    def __init__(
        self,
        bin_centers: torch.Tensor,
        action_scaler: ActionScaler,
        *,
        lamda: float = 1.0,
        lipschitz: float = 1.0,
        k: int = 1,
        kernel_temperature: float = 1.0,
        memory_key: NestedKey = "memory",
        **kwargs,
    ):
        super().__init__(bin_centers, action_scaler, **kwargs)
        dtype = action_scaler.low.dtype
        self.register_buffer("lamda", torch.tensor(check_real("lamda", lamda, low=0.0), dtype=dtype))
        self.register_buffer(
            "lipschitz", torch.tensor(check_real("lipschitz", lipschitz, low=0.0, low_inclusive=False), dtype=dtype)
        )
        self.k = check_k(k)
        self.kernel_temperature = check_real("kernel_temperature", kernel_temperature, low=0.0, low_inclusive=False)
        #: slope of the leaky clip; 0 except inside :meth:`beta_context` (the loss anneals it).
        self.beta = 0.0
        self.memory_key = memory_key
        source = memory_key if self.k == 1 else memory_key_path(memory_key, "neighbors")
        self.in_keys = [*self.in_keys, memory_key_path(source, "action"), memory_key_path(source, "distance")]
        self.out_keys = [*self.out_keys, memory_key_path(memory_key, "weight")]

    def get_extra_state(self) -> dict:
        return {"k": self.k, "kernel_temperature": self.kernel_temperature}

    def set_extra_state(self, state) -> None:
        if not isinstance(state, dict):
            raise ValueError(f"MCNNBeTBlend: the saved extra state must be a dict, got {type(state).__name__}.")
        k = check_k(state.get("k", 1))
        if k != self.k:
            raise ValueError(f"MCNNBeTBlend: the saved blend uses k={k} memories, this one k={self.k}; build it with k={k}.")
        self.kernel_temperature = check_real(
            "kernel_temperature", state.get("kernel_temperature", 1.0), low=0.0, low_inclusive=False
        )

    @contextlib.contextmanager
    def beta_context(self, beta: float):
        """Temporarily sets ``beta`` (the loss does, during training)."""
        previous, self.beta = self.beta, float(beta)
        try:
            yield
        finally:
            self.beta = previous

    def memory_term(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(a_m, w)``: the memory action (env units, ``(*B, A)``) and its weight ``(*B, 1)``."""
        mem_action, distance = tensordict.get(self.in_keys[2]), tensordict.get(self.in_keys[3])
        if self.k == 1:
            if distance.shape == mem_action.shape[:-1]:
                distance = distance.unsqueeze(-1)
            if distance.shape != (*mem_action.shape[:-1], 1):
                raise ValueError(
                    f"MCNNBeTBlend: memory distance has shape {tuple(distance.shape)}, expected "
                    f"{(*mem_action.shape[:-1], 1)} for memory actions {tuple(mem_action.shape)}."
                )
            return mem_action, memory_weight(distance, self.lamda)
        return knn_memory_term(mem_action, distance, self.lamda, self.kernel_temperature)

    def blend(self, mem_action: torch.Tensor, w: torch.Tensor, center: torch.Tensor, offset: torch.Tensor,
              beta: float | None = None) -> torch.Tensor:
        """``a_m w + (1 - w) bound(unnormalize(c + 2 L clip_beta(o / 2)))`` in env units."""
        beta = self.beta if beta is None else beta
        network = self.action_scaler.unnormalize(center + 2.0 * self.lipschitz * clip_beta(offset / 2.0, beta))
        return mem_action * w + (1.0 - w) * self._bounded(network)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k, center, offset = self._network_action(tensordict)
        mem_action, w = self.memory_term(tensordict)
        if mem_action.shape != center.shape:
            raise ValueError(
                f"MCNNBeTBlend: memory action has shape {tuple(mem_action.shape)}, the BeT action {tuple(center.shape)}."
            )
        tensordict.set(self.out_keys[0], self.blend(mem_action, w, center, offset))
        tensordict.set(self.out_keys[1], k)
        tensordict.set(self.out_keys[2], w)
        return tensordict


class _LastFrame(TensorDictModuleBase):
    """Writes the window's last observation ``(*B, D)`` (where the memory is looked up)."""

    def __init__(self, in_key: NestedKey, out_key: NestedKey, obs_dim: int, window: int):
        super().__init__()
        self.in_keys, self.out_keys = [in_key], [out_key]
        self.obs_dim, self.window = obs_dim, window

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x = check_window(tensordict, self.in_keys[0], self.obs_dim, self.window)
        tensordict.set(self.out_keys[0], x[..., -1, :])
        return tensordict


# ---------------------------------------------------------------------------------------- actors
def _scalers(action_spec, action_low, action_high, action_dim):
    if action_spec is not None:
        # torchrl's Unbounded spec carries a box of +-float max, which ActionScaler would accept
        if not isinstance(action_spec, Bounded):
            raise ValueError(
                f"BeT needs a bounded action spec (torchrl Bounded) to normalize actions to [-1, 1]; got "
                f"{type(action_spec).__name__}. Pass action_low/action_high instead."
            )
        scaler = ActionScaler.from_spec(action_spec)
    else:
        scaler = ActionScaler(action_low, action_high, action_dim=action_dim)
    if scaler.low.shape[-1:] != (action_dim,):
        raise ValueError(f"BeT: action bounds have shape {tuple(scaler.low.shape)}, the bins have {action_dim} dims.")
    return scaler


def _network(obs_dim, num_bins, action_dim, window, window_key, input_loc, input_scale, input_clip, trunk_kwargs):
    loc = torch.zeros(obs_dim) if input_loc is None else torch.as_tensor(input_loc, dtype=torch.get_default_dtype())
    scale = torch.ones(obs_dim) if input_scale is None else torch.as_tensor(input_scale, dtype=loc.dtype)
    if loc.shape != (obs_dim,) or scale.shape != (obs_dim,):
        raise ValueError(f"BeT: input_loc/input_scale have shapes {tuple(loc.shape)}/{tuple(scale.shape)}, expected ({obs_dim},).")
    scaler = ObservationScaler(loc, scale, in_key=window_key, out_key=("bet", "input"), clip=input_clip)
    trunk = MinGPT(obs_dim, block_size=window, **trunk_kwargs)
    return BeTNetwork(scaler, trunk, num_bins, action_dim, window=window, window_key=window_key)


class BeTActor(TensorDictSequential):
    """BeT as a ``TensorDictSequential``: :class:`BeTNetwork` then :class:`BeTBinSampler`.

    Reads ``window_key`` ``(*B, T, D)`` (``T <= window``); writes ``action`` ``(*B, A)`` (env units),
    ``("bet", "bin")``, and the last token's ``("bet", "logits")`` / ``("bet", "offsets")``.

    Args:
        bin_centers: ``(K, A)`` k-means centres of the normalized training actions
            (:func:`fit_action_bins`; :meth:`from_data` fits them).
        obs_dim: ``D``.
        action_spec: a torchrl ``Bounded`` spec (or ``action_low``/``action_high``; default ``[-1, 1]``).
            An unbounded spec is an error: the bins live in normalized units.
        window: observations per input (official: 10).
        n_layer / n_head / n_embd / dropout / output_dim: the :class:`MinGPT` trunk.
        input_loc / input_scale / input_clip: the network's input normalization
            (:func:`~torchrl_mcnn.modules.normalization.input_normalization`); default none.
        sampling / temperature / clamp / seed: see :class:`BeTBinSampler`.
        window_key / out_key: keys.
    """

    def __init__(
        self,
        bin_centers: torch.Tensor,
        obs_dim: int,
        *,
        action_spec=None,
        action_low=None,
        action_high=None,
        window: int = 10,
        n_layer: int = 6,
        n_head: int = 6,
        n_embd: int = 120,
        dropout: float = 0.1,
        output_dim: int = 256,
        input_loc: torch.Tensor | None = None,
        input_scale: torch.Tensor | None = None,
        input_clip: float | None = None,
        sampling: SamplingMode = "sample",
        temperature: float = 1.0,
        clamp: bool = True,
        seed: int | None = None,
        window_key: NestedKey = WINDOW_KEY,
        out_key: NestedKey = "action",
    ):
        window = _check_window_size(window)
        num_bins, action_dim = bin_centers.shape[-2:] if bin_centers.ndim == 2 else (0, 0)
        scaler = _scalers(action_spec, action_low, action_high, action_dim)
        trunk_kwargs = dict(n_layer=n_layer, n_head=n_head, n_embd=n_embd, dropout=dropout, output_dim=output_dim)
        net = _network(obs_dim, num_bins, action_dim, window, window_key, input_loc, input_scale, input_clip,
                       trunk_kwargs)
        sampler = BeTBinSampler(bin_centers, scaler, sampling=sampling, temperature=temperature, clamp=clamp,
                                seed=seed, out_key=out_key)
        super().__init__(net, sampler)

    @property
    def network(self) -> BeTNetwork:
        return self.module[-2]

    @property
    def sampler(self) -> BeTBinSampler:
        return self.module[-1]

    @property
    def window(self) -> int:
        return self.network.window

    def set_seed(self, seed: int | None) -> None:
        """Reseeds the bin sampling."""
        self.sampler.set_seed(seed)

    @classmethod
    def from_data(
        cls,
        observations: torch.Tensor,
        actions: torch.Tensor,
        *,
        action_spec=None,
        action_low=None,
        action_high=None,
        num_bins: int = 64,
        input_norm: InputNorm = "none",
        seed: int = 0,
        kmeans_iters: int = 50,
        **kwargs,
    ) -> BeTActor:
        """A BeT actor whose bins (``num_bins`` k-means centres) and input normalization are fitted on the data.

        Args:
            observations / actions: ``(N, D)`` / ``(N, A)`` training pairs (env units).
            input_norm: see :func:`~torchrl_mcnn.modules.normalization.input_normalization`.
            seed: seeds the k-means; the sampler is seeded with it too unless ``seed`` is in ``kwargs``.
            other keyword arguments: as the constructor.
        """
        centers, (loc, scale, clip) = _fit(observations, actions, action_spec, action_low, action_high,
                                           num_bins, input_norm, seed, kmeans_iters)
        kwargs.setdefault("seed", seed)
        return cls(centers, observations.shape[-1], action_spec=action_spec, action_low=action_low,
                   action_high=action_high, input_loc=loc, input_scale=scale, input_clip=clip, **kwargs)


def _fit(observations, actions, action_spec, action_low, action_high, num_bins, input_norm, seed, kmeans_iters):
    if observations.ndim != 2 or actions.ndim != 2 or observations.shape[0] != actions.shape[0]:
        raise ValueError(
            f"BeT.from_data: observations (N, D) and actions (N, A) must pair up, got "
            f"{tuple(observations.shape)} and {tuple(actions.shape)}."
        )
    scaler = _scalers(action_spec, action_low, action_high, actions.shape[-1])
    normalized = scaler.normalize(actions.to(scaler.low))
    tol = 1e-5
    if (normalized.abs() > 1.0 + tol).any():
        raise ValueError(
            "BeT.from_data: some training actions lie outside the action bounds; clip them to the bounds "
            "(as D4RL does) or pass the env's action_spec."
        )
    centers = fit_action_bins(normalized.clamp(-1.0, 1.0), num_bins, seed=seed, n_iter=kmeans_iters)
    return centers, input_normalization(observations, input_norm)


class MCNNBeTActor(TensorDictSequential):
    """MCNN+BeT: the nearest memory of the window's last observation, BeT, and the offset blend.

    A ``TensorDictSequential`` of the last-frame picker (``("bet", "observation")``), the library's
    :class:`~torchrl_mcnn.modules.mcnn.MemoryLookup` (same memory keys as
    :class:`~torchrl_mcnn.modules.mcnn.MCNNActor`: ``("memory", "index" | "distance" | "action")``),
    :class:`BeTNetwork` and :class:`MCNNBeTBlend` (writes ``action`` and ``("memory", "weight")``).

    Args:
        memory_bank: a built :class:`~torchrl_mcnn.memories.bank.MemoryBank` (memory actions in env units,
            inside the bounds).
        bin_centers / obs_dim / trunk and sampling settings: as :class:`BeTActor`.
        lamda: effective lambda (official MCNN+BeT: 1). lipschitz: ``L`` (1). k: nearest memories.
    """

    def __init__(
        self,
        memory_bank: MemoryBank,
        bin_centers: torch.Tensor,
        *,
        action_spec=None,
        action_low=None,
        action_high=None,
        lamda: float = 1.0,
        lipschitz: float = 1.0,
        k: int = 1,
        kernel_temperature: float = 1.0,
        window: int = 10,
        n_layer: int = 6,
        n_head: int = 6,
        n_embd: int = 120,
        dropout: float = 0.1,
        output_dim: int = 256,
        input_loc: torch.Tensor | None = None,
        input_scale: torch.Tensor | None = None,
        input_clip: float | None = None,
        sampling: SamplingMode = "sample",
        temperature: float = 1.0,
        clamp: bool = True,
        seed: int | None = None,
        window_key: NestedKey = WINDOW_KEY,
        out_key: NestedKey = "action",
        memory_key: NestedKey = "memory",
    ):
        k = check_memory_bank("MCNNBeTActor", memory_bank, k)
        window = _check_window_size(window)
        obs_dim, action_dim = memory_bank.obs_dim, memory_bank.action_dim
        if bin_centers.ndim != 2 or bin_centers.shape[-1] != action_dim:
            raise ValueError(f"MCNNBeTActor: bin_centers must be (K, {action_dim}), got {tuple(bin_centers.shape)}.")
        scaler = _scalers(action_spec, action_low, action_high, action_dim)
        check_memory_actions("MCNNBeTActor", memory_bank.actions, scaler)
        last = _LastFrame(window_key, ("bet", "observation"), obs_dim, window)
        lookup = MemoryLookup(memory_bank, in_key=("bet", "observation"), memory_key=memory_key, k=k)
        trunk_kwargs = dict(n_layer=n_layer, n_head=n_head, n_embd=n_embd, dropout=dropout, output_dim=output_dim)
        net = _network(obs_dim, bin_centers.shape[0], action_dim, window, window_key, input_loc, input_scale,
                       input_clip, trunk_kwargs)
        blend = MCNNBeTBlend(bin_centers, scaler, lamda=lamda, lipschitz=lipschitz, k=k,
                             kernel_temperature=kernel_temperature, memory_key=memory_key, sampling=sampling,
                             temperature=temperature, clamp=clamp, seed=seed, out_key=out_key)
        super().__init__(last, lookup, net, blend)

    @property
    def lookup(self) -> MemoryLookup:
        return self.module[1]

    @property
    def memory_bank(self) -> MemoryBank:
        return self.module[1].memory_bank

    @property
    def network(self) -> BeTNetwork:
        return self.module[2]

    @property
    def sampler(self) -> MCNNBeTBlend:
        return self.module[3]

    blend = sampler

    @property
    def window(self) -> int:
        return self.network.window

    def set_seed(self, seed: int | None) -> None:
        """Reseeds the bin sampling."""
        self.sampler.set_seed(seed)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """Loads the network, bins, memories and ``lamda``; the loaded memory actions are checked against the
        bounds, and on any error the actor is left unchanged (as :meth:`MCNNActor.load_state_dict`)."""

        return load_or_restore(
            self, functools.partial(TensorDictSequential.load_state_dict, self), state_dict, strict=strict,
            assign=assign,
            check=lambda: check_memory_actions("MCNNBeTActor", self.memory_bank.actions, self.sampler.action_scaler))

    @classmethod
    def from_data(
        cls,
        memory_bank: MemoryBank,
        observations: torch.Tensor,
        actions: torch.Tensor,
        *,
        action_spec=None,
        action_low=None,
        action_high=None,
        num_bins: int = 64,
        input_norm: InputNorm = "none",
        seed: int = 0,
        kmeans_iters: int = 50,
        **kwargs,
    ) -> MCNNBeTActor:
        """As :meth:`BeTActor.from_data`, around ``memory_bank``."""
        centers, (loc, scale, clip) = _fit(observations, actions, action_spec, action_low, action_high,
                                           num_bins, input_norm, seed, kmeans_iters)
        kwargs.setdefault("seed", seed)
        return cls(memory_bank, centers, action_spec=action_spec, action_low=action_low, action_high=action_high,
                   input_loc=loc, input_scale=scale, input_clip=clip, **kwargs)
