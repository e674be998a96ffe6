"""Envs and env transforms.

* :mod:`~torchrl_mcnn.envs.transforms`: :class:`MemoryTransform` (fit memories on data; write the memory keys
  in replay buffers and envs);
* :mod:`~torchrl_mcnn.envs.factory`: :func:`make_env` (the evaluation envs of every task, with success and
  Kitchen sub-task readers).
"""

from torchrl_mcnn.envs.factory import SUBTASKS_KEY, SUCCESS_KEY, make_env, resolve_task, use_headless_gl
from torchrl_mcnn.envs.transforms import MemoryTransform

__all__ = ["MemoryTransform", "make_env", "resolve_task", "use_headless_gl", "SUCCESS_KEY", "SUBTASKS_KEY"]
