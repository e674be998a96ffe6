"""DAPG expert policies (mjrl ``GaussianMLP`` pickles) loaded without mjrl.

The hand_dapg repository ships its expert policies as pickled ``mjrl.policies.gaussian_mlp.MLP``
objects, written by an old torch (0.4 era). mjrl is not a dependency of this project, and a
plain ``pickle.load`` would import whatever the file names. :class:`MjrlUnpickler` reads them
through an **allow-list**: the two mjrl classes and the torch module containers map to inert
stand-ins that only hold their state, ``torch.nn.backends.thnn`` (gone from torch) is
neutralised, and a handful of torch/numpy/collections names are permitted. Any other global
raises :class:`ForbiddenGlobalError` (a :class:`pickle.UnpicklingError`) naming it. The tensor
storages embedded in the file are decoded by ``torch.load(..., weights_only=True)``, which has
its own allow-list.

The stand-ins are then converted into :class:`DAPGPolicy`, a plain ``nn.Module`` computing
mjrl's ``FCNetwork`` forward pass::

    h = (obs - in_shift) / (in_scale + 1e-8)
    h = tanh(W_i h + b_i)            # hidden layers
    mean = (W_out h + b_out) * out_scale + out_shift

and keeping the Gaussian's ``log_std``. ``mjrl``'s ``get_action`` samples
``mean + exp(log_std) * N(0, 1)``; :meth:`DAPGPolicy.sample` does the same with an explicit
torch or numpy generator. :func:`make_dapg_actor` wraps a policy as a TensorDictModule reading
``"observation"`` and writing ``"action"`` for torchrl rollouts.

Examples:
    >>> import torch
    >>> from torchrl_mcnn.data.mjrl_policy import load_dapg_policy
    >>> policy = load_dapg_policy("door")  # doctest: +SKIP
    >>> policy.obs_dim, policy.act_dim  # doctest: +SKIP
    (39, 28)
    >>> policy(torch.zeros(39)).shape  # doctest: +SKIP
    torch.Size([28])
"""

from __future__ import annotations

import collections
import io
import logging
import os
import pickle
from collections.abc import Sequence
from pathlib import Path
from typing import Any, BinaryIO, Literal

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_mcnn.tasks import SHARED_DATA_ENV_VAR, shared_data_dir

__all__ = [
    "ForbiddenGlobalError",
    "MjrlUnpickler",
    "load_mjrl_pickle",
    "DAPGPolicy",
    "load_dapg_policy",
    "dapg_policy_path",
    "make_dapg_actor",
]

logger = logging.getLogger(__name__)

_NONLINEARITIES: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}


class ForbiddenGlobalError(pickle.UnpicklingError):
    """A pickle referenced a global that is not on :class:`MjrlUnpickler`'s allow-list."""


# ----------------------------------------------------------------------------------------------
# Stand-ins for the pickled objects. They hold state only; nothing in them executes.
# ----------------------------------------------------------------------------------------------
class _PickledState:
    """Inert stand-in: records the ``__setstate__`` payload of a pickled object."""

    #: The ``module.name`` of the class this stands in for (for messages).
    pickled_name: str = "?"

    def __init__(self, *args: Any) -> None:
        if args:
            raise ForbiddenGlobalError(
                f"{self.pickled_name} was reconstructed with constructor arguments; mjrl pickles never do that."
            )
        self.state: dict[str, Any] = {}

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2 and isinstance(state[0], dict | None):
            # (dict_state, slot_state) form: keep the dict part.
            state = state[0] or {}
        if not isinstance(state, dict):
            raise ForbiddenGlobalError(
                f"{self.pickled_name}: expected a dict state, got {type(state).__name__}."
            )
        self.state = dict(state)

    def __getattr__(self, name: str) -> Any:
        # Only reached when normal lookup fails: expose the pickled attributes read-only.
        state = self.__dict__.get("state", {})
        if name in state:
            return state[name]
        raise AttributeError(f"{self.pickled_name} stand-in has no attribute {name!r}")

    def __repr__(self) -> str:
        return f"<{self.pickled_name} stand-in: {sorted(self.state)}>"


class _GaussianMLPState(_PickledState):
    pickled_name = "mjrl.policies.gaussian_mlp.MLP"


class _FCNetworkState(_PickledState):
    pickled_name = "mjrl.utils.fc_network.FCNetwork"


class _ModuleListState(_PickledState):
    pickled_name = "torch.nn.modules.container.ModuleList"


class _LinearState(_PickledState):
    pickled_name = "torch.nn.modules.linear.Linear"


class _TorchFunctions:
    """Stand-in for ``torch._C._VariableFunctions``: only ``getattr`` of a known activation works."""

    def __repr__(self) -> str:
        return "<torch._C._VariableFunctions stand-in>"


_TORCH_FUNCTIONS = _TorchFunctions()


def _safe_getattr(obj: Any, name: str, *default: Any) -> Any:
    """Replacement for ``builtins.getattr``: resolves ``torch.<activation>`` and nothing else."""
    if obj is _TORCH_FUNCTIONS and name in _NONLINEARITIES:
        return getattr(torch, name)
    raise ForbiddenGlobalError(
        f"builtins.getattr({obj!r}, {name!r}) is not allowed: only getattr(torch._C._VariableFunctions, "
        f"one of {sorted(_NONLINEARITIES)}) appears in mjrl policy pickles."
    )


def _thnn_backend_placeholder(*args: Any, **kwargs: Any) -> None:
    """Neutralised ``torch.nn.backends.thnn._get_thnn_function_backend`` (removed from torch)."""
    return None


def _load_storage_from_bytes(data: bytes) -> Any:
    """Replacement for ``torch.storage._load_from_bytes`` that refuses arbitrary code."""
    if not isinstance(data, bytes | bytearray):
        raise ForbiddenGlobalError(
            f"torch.storage._load_from_bytes expects bytes, got {type(data).__name__}."
        )
    return torch.load(io.BytesIO(bytes(data)), map_location="cpu", weights_only=True)


def _numpy_multiarray():
    # numpy >= 2 moved numpy.core to numpy._core (numpy.core still works, with a warning).
    try:
        from numpy._core import multiarray
    except ImportError:  # pragma: no cover - numpy < 2
        from numpy.core import multiarray
    return multiarray


def _allowed_globals() -> dict[tuple[str, str], Any]:
    multiarray = _numpy_multiarray()
    allowed: dict[tuple[str, str], Any] = {
        # mjrl classes -> stand-ins.
        ("mjrl.policies.gaussian_mlp", "MLP"): _GaussianMLPState,
        ("mjrl.utils.fc_network", "FCNetwork"): _FCNetworkState,
        # torch module containers -> stand-ins (their old-torch state is read, not executed).
        ("torch.nn.modules.container", "ModuleList"): _ModuleListState,
        ("torch.nn.modules.linear", "Linear"): _LinearState,
        # Removed from torch long ago; modules kept a reference to it in ``_backend``.
        ("torch.nn.backends.thnn", "_get_thnn_function_backend"): _thnn_backend_placeholder,
        # Tensors.
        ("torch._utils", "_rebuild_tensor_v2"): torch._utils._rebuild_tensor_v2,
        ("torch._utils", "_rebuild_parameter"): torch._utils._rebuild_parameter,
        ("torch.storage", "_load_from_bytes"): _load_storage_from_bytes,
        # ``nonlinearity = torch.tanh`` is pickled as getattr(torch._C._VariableFunctions, "tanh").
        ("torch._C", "_VariableFunctions"): _TORCH_FUNCTIONS,
        ("builtins", "getattr"): _safe_getattr,
        # numpy arrays and scalars (``log_std_val``, ``transformations``, ``d``).
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
        ("collections", "OrderedDict"): collections.OrderedDict,
    }
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        allowed[(mod, "_reconstruct")] = multiarray._reconstruct
        allowed[(mod, "scalar")] = multiarray.scalar
    return allowed


class MjrlUnpickler(pickle.Unpickler):
    """Allow-list unpickler for mjrl ``GaussianMLP`` policy pickles.

    Only the globals listed in :attr:`allowed` resolve; mjrl and torch module classes become
    inert stand-ins. Anything else raises :class:`ForbiddenGlobalError` naming ``module.name``.

    Examples:
        >>> import io, os, pickle
        >>> from torchrl_mcnn.data.mjrl_policy import MjrlUnpickler
        >>> payload = pickle.dumps(os.system)
        >>> try:
        ...     MjrlUnpickler(io.BytesIO(payload)).load()
        ... except pickle.UnpicklingError as err:
        ...     print("posix.system" in str(err) or "nt.system" in str(err))
        True
    """

    def __init__(self, file: BinaryIO, **kwargs: Any) -> None:
        super().__init__(file, **kwargs)
        self.allowed = _allowed_globals()

    def find_class(self, module: str, name: str) -> Any:
        try:
            return self.allowed[(module, name)]
        except KeyError:
            raise ForbiddenGlobalError(
                f"Refusing to unpickle global {module}.{name}: it is not on the mjrl policy allow-list "
                f"({sorted(f'{m}.{n}' for m, n in self.allowed)}). The file is not an mjrl GaussianMLP "
                f"policy pickle, or it may be malicious."
            ) from None

    def persistent_load(self, pid: Any) -> Any:
        raise ForbiddenGlobalError(
            f"Persistent id {pid!r} found: mjrl policy pickles do not use persistent ids."
        )


def load_mjrl_pickle(source: str | os.PathLike | bytes | BinaryIO) -> Any:
    """Unpickles an mjrl policy file through :class:`MjrlUnpickler`.

    Args:
        source: a path, the file's bytes, or a binary file object.

    Returns:
        The stand-in object graph (a ``mjrl.policies.gaussian_mlp.MLP`` stand-in for policy files);
        its pickled attributes are readable as attributes, e.g. ``obj.log_std_val``.

    Raises:
        FileNotFoundError: if ``source`` is a path that does not exist.
        ForbiddenGlobalError: if the pickle references a global outside the allow-list.

    Examples:
        >>> from torchrl_mcnn.data.mjrl_policy import dapg_policy_path, load_mjrl_pickle
        >>> raw = load_mjrl_pickle(dapg_policy_path("pen"))  # doctest: +SKIP
        >>> raw.model.layer_sizes  # doctest: +SKIP
        (45, 64, 64, 24)
    """
    if isinstance(source, bytes | bytearray):
        return MjrlUnpickler(io.BytesIO(bytes(source))).load()
    if isinstance(source, str | os.PathLike):
        path = Path(source)
        if not path.is_file():
            raise FileNotFoundError(f"mjrl policy pickle not found at {str(path)!r}.")
        with path.open("rb") as fh:
            return MjrlUnpickler(fh).load()
    return MjrlUnpickler(source).load()


# ----------------------------------------------------------------------------------------------
# The clean policy.
# ----------------------------------------------------------------------------------------------
class DAPGPolicy(nn.Module):
    """A DAPG Gaussian MLP policy as a plain ``nn.Module``.

    ``forward`` returns the mean action; :meth:`sample` adds the Gaussian noise
    ``exp(log_std) * N(0, 1)`` as mjrl's ``GaussianMLP.get_action`` did.

    Args:
        layer_sizes: ``(obs_dim, hidden..., act_dim)``.
        weights: one ``(weight, bias)`` pair per linear layer (torch layout: weight is ``(out, in)``).
        in_shift: observation shift, ``(obs_dim,)``.
        in_scale: observation scale, ``(obs_dim,)``; the input is ``(obs - in_shift) / (in_scale + 1e-8)``.
        out_shift: action shift, ``(act_dim,)``.
        out_scale: action scale, ``(act_dim,)``; the output is ``out * out_scale + out_shift``.
        log_std: the Gaussian's log standard deviation, ``(act_dim,)``.
        nonlinearity: hidden activation, ``"tanh"`` (mjrl's default) or ``"relu"``.
        name: a label for messages (e.g. ``"door"``).

    Raises:
        ValueError: if the shapes are inconsistent or the nonlinearity is unknown.

    Examples:
        >>> import torch
        >>> from torchrl_mcnn.data.mjrl_policy import DAPGPolicy
        >>> w = [(torch.eye(2), torch.zeros(2)), (torch.eye(2), torch.ones(2))]
        >>> pi = DAPGPolicy((2, 2, 2), w, in_shift=torch.zeros(2), in_scale=torch.ones(2),
        ...                 out_shift=torch.zeros(2), out_scale=torch.ones(2), log_std=torch.full((2,), -1.0))
        >>> pi(torch.zeros(2)).tolist()
        [1.0, 1.0]
        >>> a = pi.sample(torch.zeros(2), generator=torch.Generator().manual_seed(0))
        >>> a.shape
        torch.Size([2])
    """

    def __init__(
        self,
        layer_sizes: Sequence[int],
        weights: Sequence[tuple[torch.Tensor, torch.Tensor]],
        *,
        in_shift: torch.Tensor,
        in_scale: torch.Tensor,
        out_shift: torch.Tensor,
        out_scale: torch.Tensor,
        log_std: torch.Tensor,
        nonlinearity: Literal["tanh", "relu"] = "tanh",
        name: str | None = None,
    ) -> None:
        super().__init__()
        sizes = [int(s) for s in layer_sizes]
        if len(sizes) < 2:
            raise ValueError(f"layer_sizes must hold at least (obs_dim, act_dim); got {sizes}.")
        if len(weights) != len(sizes) - 1:
            raise ValueError(
                f"layer_sizes {sizes} needs {len(sizes) - 1} (weight, bias) pairs; got {len(weights)}."
            )
        if nonlinearity not in _NONLINEARITIES:
            raise ValueError(
                f"Unknown nonlinearity {nonlinearity!r}; expected one of {sorted(_NONLINEARITIES)}."
            )
        self.name = name or "dapg"
        self.layer_sizes = tuple(sizes)
        self.nonlinearity = nonlinearity
        layers: list[nn.Module] = []
        for i, (w, b) in enumerate(weights):
            w = torch.as_tensor(w, dtype=torch.float32).detach()
            b = torch.as_tensor(b, dtype=torch.float32).detach()
            if w.shape != (sizes[i + 1], sizes[i]) or b.shape != (sizes[i + 1],):
                raise ValueError(
                    f"Layer {i}: expected weight {(sizes[i + 1], sizes[i])} and bias {(sizes[i + 1],)}, "
                    f"got {tuple(w.shape)} and {tuple(b.shape)}."
                )
            linear = nn.Linear(sizes[i], sizes[i + 1])
            with torch.no_grad():
                linear.weight.copy_(w)
                linear.bias.copy_(b)
            layers.append(linear)
            if i < len(weights) - 1:
                layers.append(_NONLINEARITIES[nonlinearity]())
        self.net = nn.Sequential(*layers)
        for key, value, dim in (
            ("in_shift", in_shift, sizes[0]),
            ("in_scale", in_scale, sizes[0]),
            ("out_shift", out_shift, sizes[-1]),
            ("out_scale", out_scale, sizes[-1]),
            ("log_std", log_std, sizes[-1]),
        ):
            t = torch.as_tensor(np.asarray(value) if not isinstance(value, torch.Tensor) else value.detach())
            t = t.to(torch.float32).reshape(-1)
            if t.shape != (dim,):
                raise ValueError(f"{key} must have shape ({dim},); got {tuple(t.shape)}.")
            self.register_buffer(key, t.clone())

    @property
    def obs_dim(self) -> int:
        """Observation size."""
        return self.layer_sizes[0]

    @property
    def act_dim(self) -> int:
        """Action size."""
        return self.layer_sizes[-1]

    @property
    def std(self) -> torch.Tensor:
        """The Gaussian's standard deviation ``exp(log_std)``."""
        return self.log_std.exp()

    def _check_obs(self, obs: torch.Tensor) -> torch.Tensor:
        if obs.shape[-1:] != (self.obs_dim,):
            raise ValueError(
                f"{self.name} policy expects observations of shape (..., {self.obs_dim}); got {tuple(obs.shape)}."
            )
        obs = obs.to(self.in_shift.dtype)
        if torch.isnan(obs).any():
            raise ValueError(f"{self.name} policy received a NaN observation.")
        return obs

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        """Mean action for ``observation`` of shape ``(..., obs_dim)`` (float32 output)."""
        obs = self._check_obs(torch.as_tensor(observation))
        h = (obs - self.in_shift) / (self.in_scale + 1e-8)
        return self.net(h) * self.out_scale + self.out_shift

    def mean_action(self, observation: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
        """Mean action; numpy in, numpy (float64) out, tensor in, tensor out.

        Examples:
            >>> import numpy as np
            >>> from torchrl_mcnn.data.mjrl_policy import load_dapg_policy
            >>> load_dapg_policy("pen").mean_action(np.zeros(45)).shape  # doctest: +SKIP
            (24,)
        """
        with torch.no_grad():
            if isinstance(observation, np.ndarray):
                return self(torch.from_numpy(observation)).double().numpy()
            return self(observation)

    def sample(
        self,
        observation: torch.Tensor | np.ndarray,
        generator: torch.Generator | np.random.Generator | None = None,
    ) -> torch.Tensor | np.ndarray:
        """Samples ``mean + exp(log_std) * eps``, ``eps ~ N(0, I)``, as mjrl's ``get_action``.

        Args:
            observation: ``(..., obs_dim)`` tensor or array.
            generator: a ``torch.Generator`` or ``numpy.random.Generator`` for the noise
                (None: torch's global RNG). With a numpy generator the noise is float64, as mjrl's.

        Returns:
            The sampled action, a numpy array if ``observation`` is one, else a tensor.

        Examples:
            >>> import numpy as np
            >>> from torchrl_mcnn.data.mjrl_policy import load_dapg_policy
            >>> pi = load_dapg_policy("door")  # doctest: +SKIP
            >>> a1 = pi.sample(np.zeros(39), np.random.default_rng(0))  # doctest: +SKIP
            >>> a2 = pi.sample(np.zeros(39), np.random.default_rng(0))  # doctest: +SKIP
            >>> bool((a1 == a2).all())  # doctest: +SKIP
            True
        """
        is_numpy = isinstance(observation, np.ndarray)
        with torch.no_grad():
            mean = self(torch.from_numpy(observation) if is_numpy else observation)
            if isinstance(generator, np.random.Generator):
                eps = torch.from_numpy(generator.standard_normal(tuple(mean.shape)))
                action = mean.double() + self.std.double() * eps
                return action.numpy() if is_numpy else action.to(mean.dtype)
            if generator is not None and not isinstance(generator, torch.Generator):
                raise TypeError(
                    f"generator must be a torch.Generator or numpy.random.Generator; got {type(generator).__name__}."
                )
            eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
            action = mean + self.std * eps
            return action.double().numpy() if is_numpy else action

    @classmethod
    def from_mjrl(cls, raw: Any, name: str | None = None) -> DAPGPolicy:
        """Builds the policy from :func:`load_mjrl_pickle`'s stand-in of an mjrl ``GaussianMLP``.

        Raises:
            ValueError: if the object is not an mjrl ``GaussianMLP`` or is missing attributes.
        """
        if not isinstance(raw, _GaussianMLPState):
            raise ValueError(f"Expected an mjrl.policies.gaussian_mlp.MLP pickle; got {type(raw).__name__}.")
        state = raw.state
        model = state.get("model")
        if not isinstance(model, _FCNetworkState):
            raise ValueError("The mjrl policy has no `model` FCNetwork.")
        m = model.state
        missing = [k for k in ("layer_sizes", "_modules") if k not in m]
        if missing:
            raise ValueError(f"The mjrl FCNetwork lacks {missing}.")
        fc_layers = m["_modules"].get("fc_layers")
        if not isinstance(fc_layers, _ModuleListState):
            raise ValueError("The mjrl FCNetwork has no `fc_layers` ModuleList.")
        weights = []
        for key, layer in fc_layers.state.get("_modules", {}).items():
            if not isinstance(layer, _LinearState):
                raise ValueError(f"fc_layers[{key}] is not a Linear layer.")
            params = layer.state.get("_parameters", {})
            weights.append((params["weight"], params["bias"]))
        sizes = tuple(int(s) for s in m["layer_sizes"])
        obs_dim, act_dim = sizes[0], sizes[-1]

        def transform(key: str, default: float, dim: int) -> torch.Tensor:
            value = m.get(key)
            if value is None:  # mjrl uses zeros / ones when no transformation was set
                return torch.full((dim,), default)
            return torch.as_tensor(value).detach().float()

        nonlin = m.get("nonlinearity", torch.tanh)
        nonlin_name = {torch.tanh: "tanh", torch.relu: "relu"}.get(nonlin)
        if nonlin_name is None:
            raise ValueError(f"Unsupported mjrl nonlinearity {nonlin!r}.")

        if state.get("log_std_val") is not None:
            log_std = torch.as_tensor(np.asarray(state["log_std_val"], dtype=np.float64))
        elif state.get("log_std") is not None:
            log_std = state["log_std"].detach()
        else:
            raise ValueError("The mjrl policy has neither `log_std_val` nor `log_std`.")
        if state.get("log_std") is not None and state.get("log_std_val") is not None:
            gap = float((state["log_std"].detach().double() - log_std.double()).abs().max())
            if gap > 1e-5:
                logger.warning(
                    "mjrl policy %s: log_std and log_std_val differ by %.3g; using log_std_val.", name, gap
                )
        return cls(
            sizes,
            weights,
            in_shift=transform("in_shift", 0.0, obs_dim),
            in_scale=transform("in_scale", 1.0, obs_dim),
            out_shift=transform("out_shift", 0.0, act_dim),
            out_scale=transform("out_scale", 1.0, act_dim),
            log_std=log_std,
            nonlinearity=nonlin_name,
            name=name,
        )

    def extra_repr(self) -> str:
        return f"name={self.name!r}, layer_sizes={self.layer_sizes}, nonlinearity={self.nonlinearity!r}"


def dapg_policy_path(
    task: Literal["pen", "door"] | str, shared_data: str | os.PathLike | None = None
) -> Path:
    """Path of ``policies/<task>-v0.pickle`` in the hand_dapg shared folder.

    Raises:
        FileNotFoundError: if the folder (see :func:`torchrl_mcnn.tasks.shared_data_dir`) or the
            file inside it is missing; the message names the path and how to set it.

    Examples:
        >>> from torchrl_mcnn.data.mjrl_policy import dapg_policy_path
        >>> dapg_policy_path("door").name  # doctest: +SKIP
        'door-v0.pickle'
    """
    folder = shared_data_dir(shared_data)
    path = folder / "policies" / f"{task}-v0.pickle"
    if not path.is_file():
        available = sorted(p.stem.removesuffix("-v0") for p in (folder / "policies").glob("*-v0.pickle"))
        raise FileNotFoundError(
            f"DAPG policy for task {task!r} not found at {str(path)!r} (policies found: {available}). Point "
            f"{SHARED_DATA_ENV_VAR} (or the `shared_data` argument) at the hand_dapg folder holding policies/."
        )
    return path


def load_dapg_policy(
    task: Literal["pen", "door"] | str, shared_data: str | os.PathLike | None = None
) -> DAPGPolicy:
    """Loads the DAPG expert policy of ``task`` (``"pen"`` or ``"door"``) as a frozen :class:`DAPGPolicy`.

    Args:
        task: ``"pen"`` or ``"door"`` (reads ``policies/<task>-v0.pickle``), or a path to an mjrl
            policy pickle.
        shared_data: the hand_dapg folder; default from ``TORCHRL_MCNN_SHARED_DATA`` or
            ``../shared/data/hand_dapg``.

    Raises:
        FileNotFoundError: if the shared folder or policy file is missing.
        ForbiddenGlobalError: if the file references a global outside the allow-list.

    Examples:
        >>> import numpy as np
        >>> from torchrl_mcnn.data.mjrl_policy import load_dapg_policy
        >>> pi = load_dapg_policy("pen")  # doctest: +SKIP
        >>> pi.layer_sizes  # doctest: +SKIP
        (45, 64, 64, 24)
    """
    if isinstance(task, os.PathLike) or (isinstance(task, str) and task.endswith(".pickle")):
        path, name = Path(task), Path(task).stem
    else:
        path, name = dapg_policy_path(task, shared_data), str(task)
    policy = DAPGPolicy.from_mjrl(load_mjrl_pickle(path), name=name)
    logger.info("Loaded DAPG policy %s from %s: layers %s", name, path, policy.layer_sizes)
    # A fixed expert: frozen, so its actions carry no autograd graph.
    return policy.eval().requires_grad_(False)


class _DAPGSampler(nn.Module):
    """``forward`` = :meth:`DAPGPolicy.sample` with a fixed generator (for TensorDictModule)."""

    def __init__(self, policy: DAPGPolicy, generator: torch.Generator | None) -> None:
        super().__init__()
        self.policy = policy
        self.generator = generator

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.policy.sample(observation, self.generator)


def make_dapg_actor(
    policy: DAPGPolicy,
    *,
    mode: Literal["mean", "sample"] = "mean",
    generator: torch.Generator | None = None,
    in_key: str | tuple[str, ...] = "observation",
    out_key: str | tuple[str, ...] = "action",
) -> TensorDictModule:
    """Wraps a :class:`DAPGPolicy` as a TensorDictModule (``observation`` -> ``action``).

    Args:
        policy: the policy.
        mode: ``"mean"`` for the mean action, ``"sample"`` for mjrl's Gaussian sampling.
        generator: torch generator for ``"sample"`` mode (None: the global RNG).
        in_key: observation key.
        out_key: action key.

    Raises:
        ValueError: for an unknown mode.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_mcnn.data.mjrl_policy import load_dapg_policy, make_dapg_actor
        >>> actor = make_dapg_actor(load_dapg_policy("door"))  # doctest: +SKIP
        >>> actor(TensorDict({"observation": torch.zeros(4, 39)}, [4]))["action"].shape  # doctest: +SKIP
        torch.Size([4, 28])
    """
    if mode == "mean":
        module: nn.Module = policy
    elif mode == "sample":
        module = _DAPGSampler(policy, generator)
    else:
        raise ValueError(f"mode must be 'mean' or 'sample'; got {mode!r}.")
    return TensorDictModule(module, in_keys=[in_key], out_keys=[out_key])
