"""Record an episode of an exported actor as an mp4, for ``torchrl-sc eval video=true``.

An episode runs on a pixel-rendering :class:`~torchrl.envs.GymEnv` through TorchRL's
:class:`~torchrl.record.VideoRecorder`, with MuJoCo's offscreen renderer (``MUJOCO_GL=egl``,
else ``osmesa``); the frames go to one mp4 (``imageio`` + ``imageio-ffmpeg``, the ``video``
extra), written atomically. Which renderer works is found in a fresh process
(:func:`probe_backends`): PyOpenGL binds its platform once per process. The errors a user
sees are :mod:`torchrl_sc.evaluate`'s (:class:`~torchrl_sc.evaluate.VideoUnavailable`).
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import torch

from torchrl_sc.export import load_actor

__all__ = ["missing_writer", "probe_backends", "record_episode"]

# run in a fresh process (PyOpenGL binds its platform once per process); one line out, and
# os._exit skips the GL objects' __del__ noise of a failed start
_PROBE = """
import os, sys
try:
    import gymnasium as gym
    env = gym.make({env!r}, render_mode="rgb_array", width=16, height=16)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (16, 16, 3) and frame.any(), "the rendered frame is blank"
except BaseException as err:
    print((type(err).__name__ + ": " + str(err)).splitlines()[0][:200], flush=True)
    os._exit(1)
os._exit(0)
"""


def missing_writer() -> str | None:
    """The pip package of the mp4 writer that is not installed here (``None``: both are).

    Examples:
        >>> missing_writer() in (None, "imageio", "imageio-ffmpeg")
        True
    """
    for module, package in (("imageio", "imageio"), ("imageio_ffmpeg", "imageio-ffmpeg")):
        if importlib.util.find_spec(module) is None:
            return package
    return None


def probe_backends(env_id: str, backends: list[str]) -> tuple[str | None, list[str]]:
    """Try each ``MUJOCO_GL`` backend in a fresh process, rendering one small frame of
    ``env_id``: ``(the first that works or None, one line per backend that failed)``."""
    failures = []
    for backend in backends:
        env = {**os.environ, "MUJOCO_GL": backend}
        if backend in ("egl", "osmesa"):
            env["PYOPENGL_PLATFORM"] = backend
        try:
            proc = subprocess.run(
                [sys.executable, "-c", _PROBE.format(env=env_id)],
                env=env,
                capture_output=True,
                text=True,
                timeout=300,
                check=False,
            )
        except subprocess.TimeoutExpired:
            failures.append(f"MUJOCO_GL={backend}: timed out")
            continue
        if proc.returncode == 0:
            return backend, failures
        lines = [line.strip() for line in (proc.stdout + proc.stderr).splitlines() if line.strip()]
        failures.append(f"MUJOCO_GL={backend}: {lines[0] if lines else f'exit code {proc.returncode}'}")
    return None, failures


class _Mp4Sink:
    """What :class:`~torchrl.record.VideoRecorder` logs to: writes its ``[1, T, C, H, W]``
    uint8 video as one mp4 (imageio's ffmpeg writer), atomically."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.frames = 0

    def log_video(self, name: str, video: torch.Tensor, step: int | None = None, **kwargs: Any) -> None:
        import imageio.v2 as iio

        frames = video.reshape(-1, *video.shape[-3:]).permute(0, 2, 3, 1).contiguous().numpy()
        tmp = self.path.with_name(f".{self.path.stem}.tmp.mp4")
        try:
            writer = iio.get_writer(
                tmp, fps=kwargs.get("fps", 30), codec="libx264", macro_block_size=2, ffmpeg_log_level="error"
            )
            with writer:
                for frame in frames:
                    writer.append_data(frame)
            os.replace(tmp, self.path)
        finally:
            if tmp.exists():
                tmp.unlink()
        self.frames = len(frames)


def record_episode(
    weights: Path, env_id: str, path: Path, *, seed: int, max_steps: int, backend: str
) -> dict[str, Any]:
    """One episode of the exported actor ``weights`` (``NAME.pt``) on a pixel GymEnv of
    ``env_id`` (seeded with ``seed``, at most ``max_steps`` steps) through a VideoRecorder
    into ``path``, rendered by ``backend`` (``MUJOCO_GL``): ``path``, ``frames``, ``steps``
    and the episode's ``return``."""
    os.environ["MUJOCO_GL"] = backend
    if backend in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    from torchrl.envs import Compose, DoubleToFloat, GymEnv, TransformedEnv
    from torchrl.record import VideoRecorder

    policy = load_actor(weights, env_bounds=True)
    sink = _Mp4Sink(path)
    base = GymEnv(env_id, from_pixels=True, pixels_only=False)
    fps = int(base._env.metadata.get("render_fps", 30))  # the gymnasium env it wraps: real time
    recorder = VideoRecorder(sink, tag=path.stem, in_keys=["pixels"], skip=1, fps=fps)
    env = TransformedEnv(base, Compose(DoubleToFloat(in_keys=["observation"]), recorder))
    try:
        env.set_seed(seed)
        with torch.no_grad():
            td = env.rollout(max_steps, policy, break_when_any_done=True)
        recorder.dump()
    finally:
        env.close()
    return {
        "path": str(path),
        "frames": sink.frames,
        "steps": int(td.numel()),
        "return": float(td["next", "reward"].sum()),
    }
