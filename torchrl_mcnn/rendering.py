"""Headless videos of policy rollouts (GIF, or MP4 with imageio-ffmpeg).

MuJoCo renders without a display through EGL. This module sets ``MUJOCO_GL=egl`` with
``os.environ.setdefault`` when it is imported, **before** it imports MuJoCo. That only works if
MuJoCo's GL backend has not been chosen yet: if ``mujoco`` (or gymnasium's MuJoCo renderer) was
imported and rendered earlier in the process without ``MUJOCO_GL`` set, export ``MUJOCO_GL=egl``
in the shell (or set it at the very top of the script) instead. An existing ``MUJOCO_GL``
(e.g. ``osmesa``) is respected.

Examples:
    >>> import tempfile, torch
    >>> from pathlib import Path
    >>> from tensordict.nn import TensorDictModule
    >>> from torchrl_mcnn.rendering import record_rollout
    >>> policy = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 2), ["observation"], ["action"])
    >>> path, frames = record_rollout(
    ...     policy, "pointmaze-umaze", Path(tempfile.mkdtemp()) / "maze.gif", max_steps=5, width=64, height=64
    ... )
    >>> path.suffix, frames
    ('.gif', 6)
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # must happen before mujoco picks its GL backend

import importlib.util  # noqa: E402
import logging  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tensordict.nn import TensorDictModuleBase  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402

from torchrl_mcnn.envs.factory import make_env, resolve_task  # noqa: E402
from torchrl_mcnn.evaluation import _CheckedPolicy, _set_eval  # noqa: E402
from torchrl_mcnn.tasks import TaskSpec  # noqa: E402

__all__ = ["record_rollout", "write_video", "SUPPORTED_FORMATS"]

logger = logging.getLogger(__name__)

#: File suffixes :func:`write_video` can write (``.mp4`` needs the ``imageio-ffmpeg`` package).
SUPPORTED_FORMATS = (".gif", ".mp4")

#: GIF frame delays are stored in 1/100 s and many viewers slow delays under 20 ms down; GIFs are
#: therefore written at no more than this many frames per second.
MAX_GIF_FPS = 50


def _has_ffmpeg() -> bool:
    return importlib.util.find_spec("imageio_ffmpeg") is not None


def write_video(frames: np.ndarray, path: str | os.PathLike, fps: float) -> Path:
    """Writes ``frames`` (``(N, H, W, 3)`` uint8) to ``path`` as GIF or MP4.

    GIFs are written with Pillow through imageio (looping). Note that Pillow merges consecutive
    identical frames into one longer frame, so a GIF of a still scene can hold fewer frames than
    were rendered. MP4 needs ``imageio-ffmpeg`` (``pip install imageio-ffmpeg``).

    Raises:
        ValueError: for an unsupported suffix, or frames that are not ``(N, H, W, 3)`` uint8.
        RuntimeError: for ``.mp4`` without imageio-ffmpeg.

    Examples:
        >>> import tempfile
        >>> import numpy as np
        >>> frames = np.random.default_rng(0).integers(0, 255, (4, 8, 8, 3), dtype=np.uint8)
        >>> write_video(frames, tempfile.mkdtemp() + "/x.gif", fps=10).suffix
        '.gif'
    """
    import imageio.v2 as imageio

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_FORMATS:
        raise ValueError(
            f"Cannot write {str(path)!r}: supported video formats are {list(SUPPORTED_FORMATS)}."
        )
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(
            f"frames must be (N, H, W, 3) uint8, got shape {frames.shape} and dtype {frames.dtype}."
        )
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}.")
    if suffix == ".mp4" and not _has_ffmpeg():
        raise RuntimeError(
            f"Writing {str(path)!r} needs the imageio-ffmpeg package, which is not installed: "
            f"`pip install imageio-ffmpeg`, or record a '.gif' instead."
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        imageio.mimsave(path, list(frames), format="GIF", duration=1000.0 / min(fps, MAX_GIF_FPS), loop=0)
    else:
        # libx264 (yuv420p) needs even sizes: macro_block_size=2 rounds odd sizes up by one pixel
        # (the default, 16, would rescale most frames).
        imageio.mimsave(path, list(frames), format="FFMPEG", fps=fps, macro_block_size=2)
    if not path.is_file() or path.stat().st_size == 0:
        raise RuntimeError(
            f"Writing {str(path)!r} failed: the file is missing or empty (see ffmpeg's messages)."
        )
    return path


def record_rollout(
    policy: TensorDictModuleBase,
    task: str | TaskSpec,
    path: str | os.PathLike,
    *,
    seed: int = 0,
    max_steps: int | None = None,
    fps: float | None = None,
    width: int | None = None,
    height: int | None = None,
) -> tuple[Path, int]:
    """Renders one deterministic episode of ``policy`` on ``task`` and saves it as a video.

    The episode is the one :func:`torchrl_mcnn.evaluation.evaluate` runs for the same ``seed``
    (``env.reset(seed=seed)``; deterministic actions, no gradients). Frames come from the env's
    ``"pixels"`` (``make_env(..., from_pixels=True)``): the reset frame then one per step.

    Args:
        policy: a TensorDictModule reading ``"observation"`` and writing ``"action"``.
        task: a task name or :class:`~torchrl_mcnn.tasks.TaskSpec`.
        path: the output file; ``.gif`` or ``.mp4`` (the latter needs imageio-ffmpeg).
        seed: the episode's reset seed.
        max_steps: the number of steps to record (default and maximum: the task's horizon).
        fps: frames per second. Defaults to the env's real-time rate (``render_fps``: Adroit 100,
            PointMaze 50); GIFs are capped at 50 fps.
        width: frame width in pixels (default: the env's, 480 for Adroit and PointMaze).
        height: frame height in pixels.

    Returns:
        ``(path, number of frames rendered)``; the count is ``steps + 1``.

    Raises:
        ValueError: for an unknown task, an unsupported suffix, ``max_steps < 1`` or a bad action.
        RuntimeError: for ``.mp4`` without imageio-ffmpeg (checked before anything is rendered).
        KeyError: if the policy writes no ``"action"``.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict.nn import TensorDictModule
        >>> policy = TensorDictModule(lambda obs: torch.zeros(*obs.shape[:-1], 28), ["observation"], ["action"])
        >>> _, n = record_rollout(policy, "door-human", tempfile.mkdtemp() + "/door.gif", max_steps=3, width=96, height=96)
        >>> n
        4
    """
    spec = resolve_task(task)
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_FORMATS:
        raise ValueError(
            f"Cannot write {str(path)!r}: supported video formats are {list(SUPPORTED_FORMATS)}."
        )
    if suffix == ".mp4" and not _has_ffmpeg():
        raise RuntimeError(
            f"Writing {str(path)!r} needs the imageio-ffmpeg package, which is not installed: "
            f"`pip install imageio-ffmpeg`, or record a '.gif' instead."
        )
    steps = spec.horizon if max_steps is None else int(max_steps)
    if steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}.")
    steps = min(steps, spec.horizon)
    size = {k: v for k, v in (("width", width), ("height", height)) if v is not None}
    env = make_env(spec, from_pixels=True, **size)
    was_training = _set_eval(policy)
    try:
        if fps is None:
            fps = float(env.base_env._env.metadata.get("render_fps", 30))
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td0 = env.reset(seed=seed)
            rollout = env.rollout(
                max_steps=steps,
                policy=_CheckedPolicy(policy, env, 0, seed),
                tensordict=td0,
                auto_reset=False,
                break_when_any_done=True,
            )
    finally:
        if was_training:
            policy.train(True)
        env.close()
    frames = torch.cat([rollout[:1].get("pixels"), rollout.get(("next", "pixels"))], dim=0)
    frames_np = frames.cpu().numpy().astype(np.uint8, copy=False)
    write_video(frames_np, path, fps=fps)
    logger.info(
        "Recorded %d frames of %s (seed %d) to %s at %g fps", len(frames_np), spec.name, seed, path, fps
    )
    return path, int(frames_np.shape[0])
