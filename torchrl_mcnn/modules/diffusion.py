"""Diffusion policies: the DDPM of Diffusion-BC and MCNN+Diffusion (Sridhar et al., ICLR 2024, ``diffusion_BC/``).

* :class:`DDPMSchedule`: the VP beta schedule of Diffusion-QL/MCNN (``T = 5`` steps by default)
  and every coefficient the forward and reverse processes use, as (non-persistent) buffers;
* :class:`DiffusionDenoiser`: ``f(x_t, t, s)``, the official network ``[x_t, time-MLP(sinusoidal(t)),
  s] -> 3 x 256 Mish -> A``;
* :class:`DiffusionPolicyActor`: Diffusion-BC, predicting the noise (``"epsilon"``, the official
  baseline) or the clean action (``"x0"``);
* :class:`MCNNDiffusionActor`: MCNN+Diffusion, an x0-predicting DDPM whose x0 prediction is blended
  with the nearest memory at **every** denoising step, ``x0_hat = a_m w + L (1 - w) clip(f(x_t, t, s))``,
  by the same :class:`~torchrl_mcnn.modules.mcnn.MCNNBlend` the MLP actor uses;
* :func:`make_torchrl_diffusion_actor`: TorchRL's own ``DiffusionActor`` + ``DiffusionBCLoss``
  as shipped, wired to ``observation``/``action``.

All actions inside the chain are in normalized units ``[-1, 1]`` (the action spec's bounds); the
actors read ``"observation"`` and write ``"action"`` in env units.

Sampling (official ``p_sample_loop``): ``x_T ~ N(0, I)``; at each step ``t = T-1 .. 0`` the x0
prediction is clamped to ``[-1, 1]`` (``predict_start_from_noise`` + ``clip_denoised``), then
``x_{t-1}`` is the posterior mean plus the fixed-small posterior standard deviation times fresh
noise, with no noise at the last step; the final action is clamped again. ``mode="deterministic"``
starts from ``x_T = 0`` (the prior's mean) and adds no noise at any step, so the action is a fixed
function of the observation (TorchRL's ``DiffusionActor`` does the same under the
``DETERMINISTIC`` interaction type). ``mode="stochastic"`` (default) is the official evaluation.
Its noise comes from the actor's own generator when ``seed`` is set (reproducible runs), else
from torch's global generator.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import Bounded
    >>> from torchrl_mcnn.modules.diffusion import DiffusionPolicyActor, MCNNDiffusionActor
    >>> from torchrl_mcnn.memories.builders import build_memories
    >>> obs, act = torch.randn(200, 5), torch.rand(200, 2) * 2 - 1
    >>> spec = Bounded(-1.0, 1.0, shape=(2,))
    >>> actor = DiffusionPolicyActor.from_data(obs, spec, prediction="epsilon", seed=0)
    >>> actor(TensorDict({"observation": obs[:3]}, [3]))["action"].shape
    torch.Size([3, 2])
    >>> bank = build_memories(obs, act, method="random", fraction=0.1, seed=0)
    >>> mcnn = MCNNDiffusionActor(bank, action_spec=spec, seed=0)
    >>> td = mcnn(TensorDict({"observation": bank.observations[:3]}, [3]))
    >>> bool((td["action"] == bank.actions[:3]).all())  # at a memory: exactly its action
    True
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
from collections.abc import Mapping
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded

from torchrl_mcnn.memories.bank import MemoryBank, load_or_restore
from torchrl_mcnn.modules.mcnn import (
    MCNNBlend,
    MemoryLookup,
    check_memory_actions,
    check_memory_bank,
    memory_key_path,
)
from torchrl_mcnn.modules.normalization import ActionScaler, InputNorm, ObservationScaler, input_normalization

__all__ = [
    "BETA_SCHEDULES",
    "DDPMSchedule",
    "DiffusionDenoiser",
    "DiffusionPolicyActor",
    "DiffusionSampler",
    "MCNNDiffusionActor",
    "MCNNDiffusionSampler",
    "SinusoidalPosEmb",
    "cosine_beta_schedule",
    "linear_beta_schedule",
    "make_torchrl_diffusion_actor",
    "vp_beta_schedule",
]

logger = logging.getLogger(__name__)

Prediction = Literal["epsilon", "x0"]
SampleMode = Literal["stochastic", "deterministic"]
BetaScheduleName = Literal["vp", "linear", "cosine"]
BETA_SCHEDULES: tuple[str, ...] = ("vp", "linear", "cosine")
_PREDICTIONS = ("epsilon", "x0")
_MODES = ("stochastic", "deterministic")

#: Key of the network's normalized observation inside the diffusion actors.
DIFFUSION_OBS_KEY = ("diffusion", "observation")


# ---------------------------------------------------------------------------------------------- schedules
def check_num_steps(num_steps) -> int:
    """``T`` (denoising steps) as an int >= 1, or a clear error."""
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(
            f"The number of denoising steps T must be an int >= 1, got {num_steps!r} (the official default is 5)."
        )
    return num_steps


def vp_beta_schedule(num_steps: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The discrete VP schedule (official ``vp_beta_schedule``, b_min 0.1, b_max 10).

    ``beta_t = 1 - exp(-b_min / T - (b_max - b_min) (2t - 1) / (2 T^2))`` for ``t = 1 .. T``.

    Examples:
        >>> vp_beta_schedule(5)
        tensor([0.1959, 0.4588, 0.6358, 0.7549, 0.8350])
    """
    T = check_num_steps(num_steps)
    t = torch.arange(1, T + 1, dtype=torch.float64)
    b_max, b_min = 10.0, 0.1
    alpha = torch.exp(-b_min / T - 0.5 * (b_max - b_min) * (2 * t - 1) / T**2)
    return (1 - alpha).to(dtype)


def linear_beta_schedule(
    num_steps: int, beta_start: float = 1e-4, beta_end: float = 2e-2, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """The official (DDPM) linear schedule, ``linspace(1e-4, 2e-2, T)``."""
    T = check_num_steps(num_steps)
    return torch.linspace(beta_start, beta_end, T, dtype=torch.float64).to(dtype)


def cosine_beta_schedule(num_steps: int, s: float = 0.008, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """The official cosine schedule (Nichol & Dhariwal), betas clipped to ``[0, 0.999]``."""
    T = check_num_steps(num_steps)
    steps = T + 1
    x = torch.linspace(0, steps, steps, dtype=torch.float64)
    ac = torch.cos(((x / steps) + s) / (1 + s) * math.pi * 0.5) ** 2
    ac = ac / ac[0]
    return (1 - ac[1:] / ac[:-1]).clamp(0, 0.999).to(dtype)


_SCHEDULES = {"vp": vp_beta_schedule, "linear": linear_beta_schedule, "cosine": cosine_beta_schedule}


class DDPMSchedule(nn.Module):
    """A DDPM noise schedule and its coefficients (the official ``Diffusion`` module's buffers).

    The coefficients are derived from ``(kind, num_steps)`` only, so they are non-persistent
    buffers: they move with the module (``.to(device)``) and are never loaded from a state_dict
    (where they could disagree with the settings). The settings are the module's extra state; a
    state_dict saved with another ``T`` or kind is a clear error.

    Args:
        num_steps: ``T`` (official: 5).
        kind: ``"vp"`` (official), ``"linear"`` or ``"cosine"``.

    Examples:
        >>> sched = DDPMSchedule(5)
        >>> sched.num_steps, round(float(sched.alphas_cumprod[-1]), 4)  # x_T is almost pure noise
        (5, 0.0064)
    """

    def __init__(self, num_steps: int = 5, kind: BetaScheduleName = "vp"):
        super().__init__()
        if kind not in _SCHEDULES:
            raise ValueError(f"Unknown beta schedule {kind!r}; expected one of {', '.join(map(repr, BETA_SCHEDULES))}.")
        self.kind = kind
        self._num_steps = check_num_steps(num_steps)
        betas = _SCHEDULES[kind](self._num_steps, dtype=torch.float64)
        # computed in float64 from the schedule, stored in float32 (the official stores float32 tensors)
        alphas = 1.0 - betas
        ac = torch.cumprod(alphas, 0)
        ac_prev = torch.cat([ac.new_ones(1), ac[:-1]])
        post_var = betas * (1.0 - ac_prev) / (1.0 - ac)
        coefs = {
            "betas": betas,
            "alphas_cumprod": ac,
            "alphas_cumprod_prev": ac_prev,
            "sqrt_alphas_cumprod": ac.sqrt(),
            "sqrt_one_minus_alphas_cumprod": (1.0 - ac).sqrt(),
            "sqrt_recip_alphas_cumprod": (1.0 / ac).sqrt(),
            "sqrt_recipm1_alphas_cumprod": (1.0 / ac - 1).sqrt(),
            "posterior_variance": post_var,
            "posterior_log_variance_clipped": post_var.clamp_min(1e-20).log(),
            "posterior_mean_coef1": betas * ac_prev.sqrt() / (1.0 - ac),
            "posterior_mean_coef2": (1.0 - ac_prev) * alphas.sqrt() / (1.0 - ac),
        }
        for name, value in coefs.items():
            self.register_buffer(name, value.to(torch.get_default_dtype()), persistent=False)

    @property
    def num_steps(self) -> int:
        return self._num_steps

    def get_extra_state(self) -> dict:
        return {"num_steps": self._num_steps, "kind": self.kind}

    def set_extra_state(self, state) -> None:
        if not isinstance(state, dict):
            raise ValueError(f"DDPMSchedule: the saved extra state must be a dict, got {type(state).__name__}.")
        saved = (state.get("num_steps"), state.get("kind"))
        if saved != (self._num_steps, self.kind):
            raise ValueError(
                f"DDPMSchedule: the saved policy uses T={saved[0]} steps of the {saved[1]!r} schedule, this one "
                f"T={self._num_steps} of {self.kind!r}; build the actor with those settings (or use its "
                "`from_state_dict`)."
            )

    @staticmethod
    def _at(coef: torch.Tensor, t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return coef[t].to(x.dtype).unsqueeze(-1)

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """``x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise`` (``t`` of shape ``x0.shape[:-1]``)."""
        return self._at(self.sqrt_alphas_cumprod, t, x0) * x0 + self._at(self.sqrt_one_minus_alphas_cumprod, t, x0) * noise

    def predict_start_from_noise(self, x_t: torch.Tensor, t: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """``x0 = sqrt(1 / abar_t) x_t - sqrt(1 / abar_t - 1) eps``."""
        return self._at(self.sqrt_recip_alphas_cumprod, t, x_t) * x_t - self._at(self.sqrt_recipm1_alphas_cumprod, t, x_t) * eps

    def q_posterior(self, x0: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log-variance (clipped) of ``q(x_{t-1} | x_t, x0)``."""
        mean = self._at(self.posterior_mean_coef1, t, x_t) * x0 + self._at(self.posterior_mean_coef2, t, x_t) * x_t
        return mean, self._at(self.posterior_log_variance_clipped, t, x_t)


# ---------------------------------------------------------------------------------------------- network
class SinusoidalPosEmb(nn.Module):
    """The transformer sinusoidal embedding of the step index (official ``SinusoidalPosEmb``)."""

    def __init__(self, dim: int):
        super().__init__()
        if dim < 4 or dim % 2:
            raise ValueError(f"SinusoidalPosEmb: dim must be an even int >= 4, got {dim}.")
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        freq = torch.exp(torch.arange(half, device=t.device) * -(math.log(10000) / (half - 1)))
        emb = t.to(freq.dtype).unsqueeze(-1) * freq
        return torch.cat((emb.sin(), emb.cos()), dim=-1)


class DiffusionDenoiser(nn.Module):
    """``f(x_t, t, s)``: the official denoiser (Diffusion-QL's ``MLP``, MCNN's ``MCNN_MLP.backbone``).

    ``[x_t, time_mlp(t), s] -> (Linear 256, Mish) x 3 -> Linear A`` with ``time_mlp = SinusoidalPosEmb(16),
    Linear(16, 32), Mish, Linear(32, 16)``.

    Args:
        obs_dim: ``D``.
        action_dim: ``A``.
        t_dim: the time embedding size (official 16).
        hidden: the hidden width (official 256).
        depth: hidden layers (official 3).
    """

    def __init__(self, obs_dim: int, action_dim: int, t_dim: int = 16, hidden: int = 256, depth: int = 3):
        super().__init__()
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        self.time_mlp = nn.Sequential(
            SinusoidalPosEmb(t_dim), nn.Linear(t_dim, t_dim * 2), nn.Mish(), nn.Linear(t_dim * 2, t_dim)
        )
        layers, width = [], action_dim + t_dim + obs_dim
        for _ in range(depth):
            layers += [nn.Linear(width, hidden), nn.Mish()]
            width = hidden
        self.mid_layer = nn.Sequential(*layers)
        self.final_layer = nn.Linear(width, action_dim)

    def forward(self, x: torch.Tensor, t: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self.final_layer(self.mid_layer(torch.cat([x, self.time_mlp(t), state], dim=-1)))


# ---------------------------------------------------------------------------------------------- samplers
def _check_choice(name: str, value, choices: tuple[str, ...]) -> str:
    if value not in choices:
        raise ValueError(f"Unknown {name} {value!r}; expected one of {', '.join(map(repr, choices))}.")
    return value


def _check_seed(seed) -> int | None:
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise TypeError(f"seed must be an int or None, got {type(seed).__name__} {seed!r}.")
    return seed


class DiffusionSampler(TensorDictModuleBase):
    """The reverse DDPM chain over a normalized observation: writes the action in env units.

    Args:
        denoiser: ``f(x_t, t, s)`` (a :class:`DiffusionDenoiser`).
        schedule: the :class:`DDPMSchedule`.
        action_scaler: env <-> normalized action units.
        prediction: what ``f`` predicts, ``"epsilon"`` (the noise) or ``"x0"`` (the clean action).
        mode: ``"stochastic"`` (official) or ``"deterministic"`` (``x_T = 0``, no noise).
        seed: seed of the actor's own noise generator (``None``: torch's global generator).
        in_key: the normalized observation key.
        out_key: the action key.
    """

    def __init__(
        self,
        denoiser: nn.Module,
        schedule: DDPMSchedule,
        action_scaler: ActionScaler,
        *,
        prediction: Prediction = "epsilon",
        mode: SampleMode = "stochastic",
        seed: int | None = None,
        in_key: NestedKey = DIFFUSION_OBS_KEY,
        out_key: NestedKey = "action",
    ):
        super().__init__()
        self.denoiser = denoiser
        self.schedule = schedule
        self.action_scaler = action_scaler
        self.prediction = _check_choice("prediction", prediction, _PREDICTIONS)
        self.mode = _check_choice("mode", mode, _MODES)
        self._seed = _check_seed(seed)
        self._generators: dict[str, torch.Generator] = {}
        self.in_keys = [in_key]
        self.out_keys = [out_key]

    # ----------------------------------------------------------- settings
    @property
    def num_steps(self) -> int:
        return self.schedule.num_steps

    @property
    def seed(self) -> int | None:
        return self._seed

    def reseed(self, seed: int | None = None) -> None:
        """Restarts the noise generator from ``seed`` (default: the current seed); ``None`` keeps it unseeded."""
        self._seed = _check_seed(seed if seed is not None else self._seed)
        self._generators.clear()

    @contextlib.contextmanager
    def mode_context(self, mode: SampleMode):
        """Temporarily samples in ``mode``."""
        previous, self.mode = self.mode, _check_choice("mode", mode, _MODES)
        try:
            yield
        finally:
            self.mode = previous

    def get_extra_state(self) -> dict:
        return {"prediction": self.prediction, "mode": self.mode, "seed": self._seed}

    def set_extra_state(self, state) -> None:
        if not isinstance(state, dict):
            raise ValueError(f"{type(self).__name__}: the saved extra state must be a dict, got {type(state).__name__}.")
        prediction = state.get("prediction", self.prediction)
        if prediction != self.prediction:
            raise ValueError(
                f"{type(self).__name__}: the saved policy predicts {prediction!r}, this one {self.prediction!r}; "
                "build the actor with that prediction (or use its `from_state_dict`)."
            )
        self.mode = _check_choice("mode", state.get("mode", self.mode), _MODES)
        self._seed = _check_seed(state.get("seed"))
        self._generators.clear()

    def _generator(self, device: torch.device) -> torch.Generator | None:
        if self._seed is None:
            return None
        key = str(device)
        gen = self._generators.get(key)
        if gen is None:
            gen = self._generators[key] = torch.Generator(device=device).manual_seed(self._seed)
        return gen

    def _noise(self, like: torch.Tensor) -> torch.Tensor:
        return torch.randn(like.shape, generator=self._generator(like.device), device=like.device, dtype=like.dtype)

    # ----------------------------------------------------------- the chain
    def _context(self, tensordict: TensorDictBase, batch_shape: torch.Size, n: int):
        """Per-forward inputs besides the observation (the memories, for MCNN)."""
        return None

    def predict_x0(self, x_t: torch.Tensor, t: torch.Tensor, s: torch.Tensor, context=None):
        """The x0 prediction at step ``t``, clamped to ``[-1, 1]`` (normalized units), and the raw network output."""
        raw = self.denoiser(x_t, t, s)
        x0 = raw if self.prediction == "x0" else self.schedule.predict_start_from_noise(x_t, t, raw)
        return x0.clamp(-1.0, 1.0), raw

    def _final_action(self, x0: torch.Tensor, raw: torch.Tensor, context) -> torch.Tensor:
        return self.action_scaler.unnormalize(x0)

    def _run_chain(self, tensordict: TensorDictBase, record: list | None = None) -> tuple[torch.Tensor, object]:
        s = tensordict.get(self.in_keys[0], None)
        if s is None:
            raise KeyError(f"{type(self).__name__}: the input has no {self.in_keys[0]!r} entry.")
        obs_dim = getattr(self.denoiser, "obs_dim", s.shape[-1])
        if s.ndim == 0 or s.shape[-1] != obs_dim:
            raise ValueError(
                f"{type(self).__name__}: the observation has shape {tuple(s.shape)}, expected (*batch, {obs_dim})."
            )
        batch_shape = s.shape[:-1]
        s = s.reshape(-1, s.shape[-1])
        n, a_dim = s.shape[0], self.action_scaler.low.shape[-1]
        context = self._context(tensordict, batch_shape, n)
        stochastic = self.mode == "stochastic"
        x = s.new_zeros(n, a_dim)
        if stochastic:
            x = self._noise(x)
        for i in reversed(range(self.num_steps)):
            t = torch.full((n,), i, device=s.device, dtype=torch.long)
            x0, raw = self.predict_x0(x, t, s, context)
            if record is not None:
                record.append(x0)
            if i == 0:
                # the posterior at t = 0 has mean x0 (abar_prev = 1: coef1 = 1, coef2 = 0) and variance 0:
                # the official chain returns coef1 * x0 (coef1 = 1 up to rounding), this returns x0 itself
                action = self._final_action(x0, raw, context)
                break
            mean, log_var = self.schedule.q_posterior(x0, x, t)
            x = mean + (0.5 * log_var).exp() * self._noise(x) if stochastic else mean
        action = torch.minimum(torch.maximum(action, self.action_scaler.low), self.action_scaler.high)
        return action.reshape(*batch_shape, a_dim), context

    def x0_trajectory(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The clamped x0 predictions of one chain, ``(T, *batch, A)`` in normalized units (first: ``t = T-1``).

        The chain draws the same noise as :meth:`forward` would from the same generator state.
        """
        record: list[torch.Tensor] = []
        with torch.no_grad():
            self._run_chain(tensordict, record)
        batch_shape = tensordict.get(self.in_keys[0]).shape[:-1]
        return torch.stack(record).reshape(self.num_steps, *batch_shape, -1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action, _ = self._run_chain(tensordict)
        tensordict.set(self.out_keys[0], action)
        return tensordict


class MCNNDiffusionSampler(DiffusionSampler):
    """The MCNN+Diffusion chain: at every step ``x0_hat = a_m w + L (1 - w) clip(f(x_t, t, s))``, clamped.

    ``f`` predicts x0 (official ``predict_epsilon=False``). The blend is ``blend``, an
    :class:`~torchrl_mcnn.modules.mcnn.MCNNBlend` (the MLP actor's blend: ``lambda``, ``L``, ``k``,
    the kernel temperature, buffers and checks). It reads the memory keys the lookup wrote and
    writes ``(memory_key, "weight")``.

    At a memory (``w = 1``) every step's x0 is ``a_m`` and the last step returns it exactly (the
    blend is done in env units, as MCNNActor's), whatever the noise and ``T``.
    """

    #: where the denoiser output and the blended x0 go in the blend's scratch tensordict
    RAW_KEY = ("diffusion", "raw_x0")
    X0_KEY = ("diffusion", "x0")

    def __init__(
        self,
        denoiser: nn.Module,
        schedule: DDPMSchedule,
        blend: MCNNBlend,
        *,
        mode: SampleMode = "stochastic",
        seed: int | None = None,
        in_key: NestedKey = DIFFUSION_OBS_KEY,
        out_key: NestedKey = "action",
    ):
        super().__init__(
            denoiser, schedule, blend.action_scaler, prediction="x0", mode=mode, seed=seed, in_key=in_key,
            out_key=out_key,
        )
        if blend.in_keys[2] != self.RAW_KEY or blend.out_keys[0] != self.X0_KEY:
            raise ValueError(f"MCNNDiffusionSampler: the blend must read {self.RAW_KEY} and write {self.X0_KEY}.")
        self.blend = blend
        self.in_keys = [in_key, *blend.in_keys[:2]]
        self.out_keys = [out_key, blend.out_keys[1]]

    def _context(self, tensordict: TensorDictBase, batch_shape: torch.Size, n: int) -> TensorDict:
        scratch = TensorDict({}, batch_size=[n], device=None)
        for key in self.blend.in_keys[:2]:
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(
                    f"MCNNDiffusionSampler: the input has no memory entry {key!r}; run the MemoryLookup first "
                    "(MCNNDiffusionActor does)."
                )
            if value.shape[: len(batch_shape)] != batch_shape:
                raise ValueError(
                    f"MCNNDiffusionSampler: {key!r} has shape {tuple(value.shape)}, expected batch {tuple(batch_shape)}."
                )
            scratch.set(key, value.reshape(n, *value.shape[len(batch_shape):]))
        return scratch

    def blend_x0(self, raw: torch.Tensor, context: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
        """``(x0_hat in env units, w)`` for the raw network output ``raw`` (not clamped)."""
        context.set(self.RAW_KEY, raw)
        self.blend(context)
        return context.get(self.X0_KEY), context.get(self.blend.out_keys[1])

    def predict_x0(self, x_t, t, s, context=None):
        raw = self.denoiser(x_t, t, s)
        x0_env, _ = self.blend_x0(raw, context)
        return self.action_scaler.normalize(x0_env).clamp(-1.0, 1.0), raw

    def _final_action(self, x0: torch.Tensor, raw: torch.Tensor, context) -> torch.Tensor:
        # the blend in env units (the clamp to the bounds follows): exactly a_m where w = 1
        return context.get(self.X0_KEY)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action, context = self._run_chain(tensordict)
        batch_shape = action.shape[:-1]
        tensordict.set(self.out_keys[0], action)
        tensordict.set(self.out_keys[1], context.get(self.blend.out_keys[1]).reshape(*batch_shape, 1))
        return tensordict


# ---------------------------------------------------------------------------------------------- actors
def _check_bounded(action_spec) -> None:
    # ActionScaler.from_spec takes any spec with a box: an Unbounded spec's box is +-float32 max, finite but
    # meaningless as bounds (every action would normalize to ~0), so it is refused here by type.
    if not isinstance(action_spec, Bounded):
        raise ValueError(
            f"Diffusion actors need a bounded action spec (torchrl Bounded); got {type(action_spec).__name__}. "
            "Pass the env's Bounded action_spec, or action_low/action_high."
        )


def _action_scaler(action_spec, action_low, action_high, action_dim: int | None) -> ActionScaler:
    if action_spec is not None:
        _check_bounded(action_spec)
        if action_low is not None or action_high is not None:
            raise ValueError("Pass either action_spec or action_low/action_high, not both.")
        scaler = ActionScaler.from_spec(action_spec)
    else:
        if action_dim is None and (action_low is None or torch.as_tensor(action_low).ndim == 0):
            raise ValueError("Pass the action_spec (a torchrl Bounded spec), per-dimension action_low/action_high, "
                             "or action_dim for the default [-1, 1] bounds.")
        scaler = ActionScaler(action_low, action_high, action_dim=action_dim)
    if scaler.low.ndim != 1 or (action_dim is not None and scaler.low.shape[-1] != action_dim):
        raise ValueError(
            f"The action bounds have shape {tuple(scaler.low.shape)}, expected ({action_dim},) (one per action dim)."
        )
    return scaler


def _input_stats(observations: torch.Tensor | None, obs_dim: int | None, input_norm: InputNorm):
    if observations is None:
        if obs_dim is None:
            raise ValueError("Pass the training observations (to fit the input normalization) or obs_dim.")
        if input_norm != "none":
            raise ValueError(f"input_norm={input_norm!r} needs the training observations; pass observations=.")
        return torch.zeros(obs_dim), torch.ones(obs_dim), None
    if not isinstance(observations, torch.Tensor) or observations.ndim != 2:
        raise ValueError(
            f"observations must be an (N, D) tensor, got {getattr(observations, 'shape', type(observations).__name__)}."
        )
    return input_normalization(observations.to(torch.get_default_dtype()), input_norm)


class DiffusionPolicyActor(TensorDictSequential):
    """Diffusion-BC: a TensorDictSequential of the input scaler and the DDPM sampler.

    Reads ``"observation"``, writes ``("diffusion", "observation")`` (the normalized input) and
    ``"action"``. Train it with :class:`~torchrl_mcnn.objectives.diffusion.DiffusionPolicyLoss`.

    Args:
        obs_dim: ``D``.
        action_spec: a torchrl ``Bounded`` action spec (actions are normalized to ``[-1, 1]`` by its
            bounds; an unbounded spec is an error), or ``action_low``/``action_high`` (default ``[-1, 1]``).
        prediction: ``"epsilon"`` (the official Diffusion-BC baseline) or ``"x0"``.
        num_steps: ``T`` (official 5).
        beta_schedule: ``"vp"`` (official), ``"linear"`` or ``"cosine"``.
        mode: ``"stochastic"`` (official evaluation) or ``"deterministic"``.
        seed: the sampler's own noise seed (``None``: torch's global generator).
        input_loc / input_scale / input_clip: the network's input normalization (see
            :func:`~torchrl_mcnn.modules.normalization.input_normalization`); default none.
        t_dim / hidden / depth: the denoiser's sizes (official 16 / 256 / 3).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> actor = DiffusionPolicyActor(3, action_dim=2, prediction="x0", mode="deterministic")
        >>> td = TensorDict({"observation": torch.randn(4, 3)}, [4])
        >>> torch.equal(actor(td.clone())["action"], actor(td.clone())["action"])
        True
    """

    def __init__(
        self,
        obs_dim: int,
        *,
        action_spec=None,
        action_low=None,
        action_high=None,
        action_dim: int | None = None,
        prediction: Prediction = "epsilon",
        num_steps: int = 5,
        beta_schedule: BetaScheduleName = "vp",
        mode: SampleMode = "stochastic",
        seed: int | None = None,
        input_loc: torch.Tensor | None = None,
        input_scale: torch.Tensor | None = None,
        input_clip: float | None = None,
        t_dim: int = 16,
        hidden: int = 256,
        depth: int = 3,
        in_key: NestedKey = "observation",
        out_key: NestedKey = "action",
    ):
        scaler = _action_scaler(action_spec, action_low, action_high, action_dim)
        a_dim = scaler.low.shape[-1]
        loc = torch.zeros(obs_dim) if input_loc is None else torch.as_tensor(input_loc, dtype=torch.get_default_dtype())
        scale = torch.ones(obs_dim) if input_scale is None else torch.as_tensor(input_scale, dtype=loc.dtype)
        if loc.shape != (obs_dim,) or scale.shape != (obs_dim,):
            raise ValueError(
                f"DiffusionPolicyActor: input_loc/input_scale have shapes {tuple(loc.shape)}/{tuple(scale.shape)}, "
                f"expected ({obs_dim},)."
            )
        obs_scaler = ObservationScaler(loc, scale, in_key=in_key, out_key=DIFFUSION_OBS_KEY, clip=input_clip)
        sampler = DiffusionSampler(
            DiffusionDenoiser(obs_dim, a_dim, t_dim=t_dim, hidden=hidden, depth=depth),
            DDPMSchedule(num_steps, beta_schedule), scaler, prediction=prediction, mode=mode, seed=seed,
            out_key=out_key,
        )
        super().__init__(obs_scaler, sampler)

    @classmethod
    def from_data(
        cls,
        observations: torch.Tensor,
        action_spec=None,
        *,
        input_norm: InputNorm = "none",
        **kwargs,
    ) -> DiffusionPolicyActor:
        """An actor for ``observations`` ``(N, D)`` with its input normalization fitted on them.

        ``input_norm`` is one of :data:`~torchrl_mcnn.modules.normalization.INPUT_NORMS`; the other
        keyword arguments go to the constructor.
        """
        loc, scale, clip = _input_stats(observations, None, input_norm)
        return cls(observations.shape[-1], action_spec=action_spec, input_loc=loc, input_scale=scale, input_clip=clip,
                   **kwargs)

    @classmethod
    def from_state_dict(cls, state_dict: Mapping[str, torch.Tensor], **kwargs) -> DiffusionPolicyActor:
        """An actor rebuilt from a saved ``actor.state_dict()`` (sizes, bounds, T, prediction, mode, seed, weights).

        Custom ``t_dim``/``hidden``/``depth`` are read from the weights.
        """
        settings = _sampler_settings(state_dict, "module.1.")
        clip = state_dict.get("module.0.clip")
        actor = cls(
            int(state_dict["module.0.loc"].shape[-1]),
            action_low=state_dict["module.1.action_scaler.low"], action_high=state_dict["module.1.action_scaler.high"],
            input_clip=None if clip is None or not torch.isfinite(clip) else float(clip),
            prediction=settings.pop("prediction"), **settings, **kwargs,
        )
        actor.load_state_dict(state_dict)
        return actor

    @property
    def observation_scaler(self) -> ObservationScaler:
        return self.module[0]

    @property
    def sampler(self) -> DiffusionSampler:
        return self.module[1]

    @property
    def denoiser(self) -> DiffusionDenoiser:
        return self.module[1].denoiser

    @property
    def schedule(self) -> DDPMSchedule:
        return self.module[1].schedule

    @property
    def action_scaler(self) -> ActionScaler:
        return self.module[1].action_scaler


def _sampler_settings(state_dict: Mapping, prefix: str) -> dict:
    """The constructor settings a sampler's state_dict implies (schedule, prediction, mode, seed, network sizes)."""
    for key in (prefix + "action_scaler.low", prefix + "schedule._extra_state", prefix + "_extra_state"):
        if key not in state_dict:
            raise KeyError(f"from_state_dict: no {key!r} in the state_dict; is it this actor's?")
    sched, extra = state_dict[prefix + "schedule._extra_state"], state_dict[prefix + "_extra_state"]
    w_mid = sorted(
        (int(k.split(".")[-2]), v) for k, v in state_dict.items()
        if k.startswith(prefix + "denoiser.mid_layer.") and k.endswith(".weight")
    )
    t_w = state_dict[prefix + "denoiser.time_mlp.1.weight"]
    return {
        "num_steps": int(sched["num_steps"]), "beta_schedule": sched["kind"], "prediction": extra.get("prediction"),
        "mode": extra.get("mode", "stochastic"), "seed": extra.get("seed"),
        "t_dim": int(t_w.shape[1]), "hidden": int(w_mid[0][1].shape[0]), "depth": len(w_mid),
    }


class MCNNDiffusionActor(TensorDictSequential):
    """MCNN+Diffusion: lookup, input scaler and the memory-blended x0-predicting DDPM.

    Reads ``"observation"``; writes the memory keys of
    :class:`~torchrl_mcnn.modules.mcnn.MemoryLookup` (``("memory", "index"|"distance"|"action")``),
    the blend weight ``("memory", "weight")``, the normalized input ``("diffusion", "observation")``
    and ``"action"``, the same memory keys as :class:`~torchrl_mcnn.modules.mcnn.MCNNActor`.

    At every denoising step ``x0_hat = a_m w + L (1 - w) clip(f(x_t, t, s))`` (hard clip, beta 0
    outside training), clamped to ``[-1, 1]``, then the DDPM posterior step. ``|x0_hat - a_m| <= 2 L
    (1 - w)`` at every step (normalized units, ``L <= 1``), and at a memory the action is exactly
    the memory's.

    Args:
        memory_bank: a built :class:`~torchrl_mcnn.memories.bank.MemoryBank`.
        action_spec: a ``Bounded`` spec (or ``action_low``/``action_high``; default ``[-1, 1]``).
        lamda: ``lambda`` (default 10: the official ``lamda * 10`` with its ``lamda = 1``).
        lipschitz: ``L`` (official 1).
        k: nearest memories in the memory term (1: the paper's).
        kernel_temperature: the k-nearest-memory kernel's ``T``.
        num_steps / beta_schedule / mode / seed: as :class:`DiffusionPolicyActor`.
        input_loc / input_scale / input_clip: the network's input normalization. Default: the
            bank's z-scoring (the official MCNN+Diffusion feeds z-scored states). The memory search
            always uses the bank's own ``loc``/``scale``.
        t_dim / hidden / depth: the denoiser's sizes.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_mcnn.memories.builders import build_memories
        >>> bank = build_memories(torch.randn(100, 4), torch.rand(100, 2) * 2 - 1, method="random", seed=0)
        >>> actor = MCNNDiffusionActor(bank, num_steps=3, seed=0)
        >>> td = actor(TensorDict({"observation": torch.randn(6, 4)}, [6]))
        >>> td["action"].shape, td["memory", "weight"].shape, td["memory", "index"].shape
        (torch.Size([6, 2]), torch.Size([6, 1]), torch.Size([6]))
    """

    def __init__(
        self,
        memory_bank: MemoryBank,
        *,
        action_spec=None,
        action_low=None,
        action_high=None,
        lamda: float = 10.0,
        lipschitz: float = 1.0,
        k: int = 1,
        kernel_temperature: float = 1.0,
        num_steps: int = 5,
        beta_schedule: BetaScheduleName = "vp",
        mode: SampleMode = "stochastic",
        seed: int | None = None,
        input_loc: torch.Tensor | None = None,
        input_scale: torch.Tensor | None = None,
        input_clip: float | None = None,
        t_dim: int = 16,
        hidden: int = 256,
        depth: int = 3,
        in_key: NestedKey = "observation",
        out_key: NestedKey = "action",
        memory_key: NestedKey = "memory",
    ):
        k = check_memory_bank("MCNNDiffusionActor", memory_bank, k)
        obs_dim, a_dim = memory_bank.obs_dim, memory_bank.action_dim
        scaler = _action_scaler(action_spec, action_low, action_high, a_dim)
        lookup = MemoryLookup(memory_bank, in_key=in_key, memory_key=memory_key, k=k)
        dtype = scaler.low.dtype
        loc = memory_bank.loc if input_loc is None else torch.as_tensor(input_loc)
        scale = memory_bank.scale if input_scale is None else torch.as_tensor(input_scale)
        loc, scale = loc.to(dtype=dtype, device=memory_bank.loc.device), scale.to(dtype=dtype, device=memory_bank.loc.device)
        if loc.shape != (obs_dim,) or scale.shape != (obs_dim,):
            raise ValueError(
                f"MCNNDiffusionActor: input_loc/input_scale have shapes {tuple(loc.shape)}/{tuple(scale.shape)}, "
                f"expected ({obs_dim},)."
            )
        obs_scaler = ObservationScaler(loc, scale, in_key=in_key, out_key=DIFFUSION_OBS_KEY, clip=input_clip)
        blend = MCNNBlend(
            scaler, lamda=lamda, lipschitz=lipschitz, squash="hard", raw_key=MCNNDiffusionSampler.RAW_KEY,
            memory_key=memory_key, out_key=MCNNDiffusionSampler.X0_KEY, k=k, temperature=kernel_temperature,
        )
        sampler = MCNNDiffusionSampler(
            DiffusionDenoiser(obs_dim, a_dim, t_dim=t_dim, hidden=hidden, depth=depth),
            DDPMSchedule(num_steps, beta_schedule), blend, mode=mode, seed=seed, out_key=out_key,
        )
        super().__init__(lookup, obs_scaler, sampler)
        self._check_memory_actions()

    def _check_memory_actions(self, actions: torch.Tensor | None = None) -> None:
        """Raises if a memory action lies outside the action bounds (at a memory the policy returns it)."""
        check_memory_actions("MCNNDiffusionActor", self.memory_bank.actions if actions is None else actions,
                             self.action_scaler)

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """Loads weights, memories and settings; on any error the actor is left unchanged."""

        return load_or_restore(self, functools.partial(TensorDictSequential.load_state_dict, self), state_dict,
                               strict=strict, assign=assign, check=self._check_memory_actions)

    @classmethod
    def from_state_dict(cls, state_dict: Mapping[str, torch.Tensor], **kwargs) -> MCNNDiffusionActor:
        """An actor rebuilt from a saved ``actor.state_dict()``: memories, bounds, lambda, L, k, T, weights."""
        bank = MemoryBank.from_state_dict(state_dict, prefix="module.0.memory_bank.")
        settings = _sampler_settings(state_dict, "module.2.")
        settings.pop("prediction")
        blend_extra = state_dict.get("module.2.blend._extra_state") or {}
        clip = state_dict.get("module.1.clip")
        actor = cls(
            bank, action_low=state_dict["module.2.action_scaler.low"],
            action_high=state_dict["module.2.action_scaler.high"],
            lamda=float(state_dict.get("module.2.blend.lamda", 10.0)),
            lipschitz=float(state_dict.get("module.2.blend.lipschitz", 1.0)),
            k=int(blend_extra.get("k", 1)), kernel_temperature=float(blend_extra.get("temperature", 1.0)),
            input_clip=None if clip is None or not torch.isfinite(clip) else float(clip), **settings, **kwargs,
        )
        actor.load_state_dict(state_dict)
        return actor

    @property
    def lookup(self) -> MemoryLookup:
        return self.module[0]

    @property
    def memory_bank(self) -> MemoryBank:
        return self.module[0].memory_bank

    @property
    def observation_scaler(self) -> ObservationScaler:
        return self.module[1]

    @property
    def sampler(self) -> MCNNDiffusionSampler:
        return self.module[2]

    @property
    def denoiser(self) -> DiffusionDenoiser:
        return self.module[2].denoiser

    @property
    def schedule(self) -> DDPMSchedule:
        return self.module[2].schedule

    @property
    def blend(self) -> MCNNBlend:
        return self.module[2].blend

    @property
    def action_scaler(self) -> ActionScaler:
        return self.module[2].action_scaler

    @property
    def memory_weight_key(self) -> tuple[str, ...]:
        return memory_key_path(self.blend.memory_key, "weight")


# ---------------------------------------------------------------------------------------------- torchrl's
def make_torchrl_diffusion_actor(
    obs_dim: int,
    action_spec,
    *,
    num_steps: int = 100,
    beta_start: float = 1e-4,
    beta_end: float = 0.02,
    safe: bool = True,
    in_key: NestedKey = "observation",
    out_key: NestedKey = "action",
    reduction: Literal["mean", "sum", "none"] = "mean",
):
    """TorchRL 0.14.1's ``DiffusionActor`` and ``DiffusionBCLoss``, as shipped, reading ``observation``/writing ``action``.

    The row a TorchRL user would pick today. Used as shipped; its documented behaviour:

    * epsilon prediction with ``num_steps`` (default 100) linear betas ``1e-4 .. 0.02``: the last
      ``alpha_bar`` is about 0.36, so starting the reverse chain from ``N(0, I)`` does not match
      the forward process;
    * ``t`` is fed raw (a float column, no embedding) to a 256-256 SiLU MLP;
    * it works in env units on the raw observation (no input or action normalization) and does
      not clamp; ``safe=True`` (default) passes the action spec and TorchRL's own ``safe``
      projection (``SafeModule``) maps actions back into the bounds; ``safe=False`` is fully raw;
    * under the ``DETERMINISTIC`` interaction type (as :func:`torchrl_mcnn.evaluation.evaluate`
      sets) it starts from ``x_T = 0`` and adds no noise; otherwise it uses torch's global RNG;
    * its forward takes one tensor, so a memory blend cannot be injected at x0 (MCNN+Diffusion is
      :class:`MCNNDiffusionActor`, not built on it).

    Args:
        obs_dim: ``D``.
        action_spec: the env's ``Bounded`` action spec.
        num_steps / beta_start / beta_end: the shipped schedule's settings (defaults as shipped).
        safe: project actions into the spec (TorchRL's ``SafeModule(safe=True)``).
        reduction: the loss reduction.

    Returns:
        ``(actor, loss)``: a ``torchrl.modules.DiffusionActor`` and its ``torchrl.objectives.DiffusionBCLoss``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import Bounded
        >>> actor, loss = make_torchrl_diffusion_actor(3, Bounded(-1.0, 1.0, shape=(2,)), num_steps=10)
        >>> td = TensorDict({"observation": torch.randn(8, 3), "action": torch.rand(8, 2) * 2 - 1}, [8])
        >>> loss(td)["loss_diffusion_bc"].backward()
        >>> bool(actor(td.clone())["action"].abs().max() <= 1)
        True
    """
    from torchrl.modules import DiffusionActor
    from torchrl.objectives import DiffusionBCLoss

    _check_bounded(action_spec)
    action_dim = int(action_spec.shape[-1])
    actor = DiffusionActor(
        action_dim=action_dim, obs_dim=int(obs_dim), num_steps=check_num_steps(num_steps), beta_start=beta_start,
        beta_end=beta_end, in_keys=[in_key], out_keys=[out_key], spec=action_spec, safe=safe,
    )
    loss = DiffusionBCLoss(actor, reduction=reduction)
    loss.set_keys(observation=in_key, action=out_key)
    return actor, loss
