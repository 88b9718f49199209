"""Evaluate a saved actor of a run folder: ``torchrl-sc eval RUN_DIR [key=value ...]``.

Everything comes from the run folder's exported model (``champion.pt`` + ``champion.json``,
:mod:`torchrl_sc.export`): the architecture, the weights and the env id. The episodes run on
a :class:`~torchrl_sc.collectors.population.PopulationCollector` (all side by side, seeded
per episode, the ``tanh`` actions mapped onto the env's bounds as in training); the result
goes to ``RUN_DIR/eval.json``. ``video=true`` also records one episode with TorchRL's
:class:`~torchrl.record.VideoRecorder` on a pixel-rendering :class:`~torchrl.envs.GymEnv`,
through MuJoCo's offscreen renderer (``MUJOCO_GL=egl``, else ``osmesa``), into
``RUN_DIR/videos/NAME__seedS.mp4`` (mp4 writer: ``imageio`` + ``imageio-ffmpeg``, the
``video`` extra).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import torch

from torchrl_sc.configs import checks
from torchrl_sc.configs.options import EVAL_OPTIONS
from torchrl_sc.export import MODEL_FILES, ModelFileError, load_actor, load_spec
from torchrl_sc.faults import one_line
from torchrl_sc.files import atomic_write
from torchrl_sc.video import missing_writer, probe_backends, record_episode

__all__ = ["EvalError", "VideoUnavailable", "evaluate_run", "format_result", "parse_eval_args", "video_backend"]


class EvalError(ValueError):
    """Bad input to :func:`evaluate_run`: a one-line message naming the option or file.

    Examples:
        >>> try:
        ...     evaluate_run("no/such/run")
        ... except EvalError as err:
        ...     print(err)
        run_dir: 'no/such/run' is not a folder
    """


class VideoUnavailable(EvalError):
    """``video=true`` where no video can be made: no mp4 writer, or MuJoCo cannot render
    offscreen. The message says what is missing.

    Examples:
        >>> issubclass(VideoUnavailable, EvalError)
        True
    """


def _parse_bool(key: str, text: str) -> bool:
    if text.lower() in ("true", "1", "yes"):
        return True
    if text.lower() in ("false", "0", "no"):
        return False
    raise EvalError(f"{key}: must be true or false, got {text!r}")


def parse_eval_args(args: list[str]) -> tuple[str, dict[str, Any]]:
    """``["RUN_DIR", "key=value", ...]`` -> ``(run_dir, keyword arguments of evaluate_run)``.

    Examples:
        >>> parse_eval_args(["runs/x", "episodes=3", "video=true"])
        ('runs/x', {'episodes': 3, 'video': True})
    """
    run_dir, pairs = checks.split_command(args, "run_dir", "eval RUN_DIR", EVAL_OPTIONS, EvalError)
    options: dict[str, Any] = {}
    for key, text in pairs:
        if key in ("episodes", "video_steps"):
            options[key] = checks.parse_int(key, text, 1, EvalError)
        elif key == "seed":
            options[key] = checks.parse_int(key, text, 0, EvalError)
        elif key == "video":
            options[key] = _parse_bool(key, text)
        else:
            options[key] = text
    return run_dir, options


# ----------------------------------------------------------------------------- video
def video_backend(env_id: str) -> str:
    """The ``MUJOCO_GL`` backend that renders ``env_id`` offscreen here (``$MUJOCO_GL`` if
    set, else the first of ``egl``, ``osmesa`` that works), checked in a fresh process.

    Raises:
        VideoUnavailable: no mp4 writer, or no backend renders; the message names what is
            missing.

    Examples:
        >>> try:  # "egl" where MuJoCo renders offscreen, a one-line reason elsewhere
        ...     video_backend("Hopper-v5") in ("egl", "osmesa", "glfw")
        ... except VideoUnavailable as err:
        ...     str(err).startswith("video=true")
        True
    """
    package = missing_writer()
    if package is not None:
        raise VideoUnavailable(
            f"video=true needs an mp4 writer: {package} is not installed (pip install 'torchrl_sc[video]')"
        )
    chosen = os.environ.get("MUJOCO_GL")
    backend, failures = probe_backends(env_id, [chosen] if chosen else ["egl", "osmesa"])
    if backend is not None:
        return backend
    raise VideoUnavailable(
        "video=true: MuJoCo cannot render offscreen here ("
        + "; ".join(failures)
        + "); install EGL (Debian: libegl1 + libgl1-mesa-dri) or OSMesa (libosmesa6), or use video=false"
    )


# ----------------------------------------------------------------------------- evaluation
def _check_options(episodes: Any, seed: Any, actor: Any, video: Any, video_steps: Any, device: Any) -> torch.device:
    def is_int(v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool)

    if not is_int(episodes) or episodes < 1:
        raise EvalError(f"episodes: must be an integer >= 1, got {episodes!r}")
    if not checks.RULES["seed"].test(seed):  # train's rule of a seed, as an EvalError
        raise EvalError(checks.RULES["seed"].message(seed))
    if actor not in MODEL_FILES:
        raise EvalError(f"actor: must be one of {', '.join(MODEL_FILES)}, got {actor!r}")
    if not isinstance(video, bool):
        raise EvalError(f"video: must be true or false, got {video!r}")
    if video_steps is not None and (not is_int(video_steps) or video_steps < 1):
        raise EvalError(f"video_steps: must be an integer >= 1, got {video_steps!r}")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise EvalError(f"device: must be a torch device such as cpu or cuda, got {device!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise EvalError("device: cuda is not available on this machine (use device=cpu)")
    return dev


def evaluate_run(
    run_dir: str | os.PathLike,
    *,
    episodes: int = 10,
    seed: int = 0,
    actor: str = "champion",
    video: bool = False,
    video_steps: int | None = None,
    device: str | torch.device = "cpu",
) -> dict[str, Any]:
    """Test a saved actor of ``run_dir`` on its env and write ``run_dir/eval.json``.

    Every input is checked, and with ``video=True`` the renderer too
    (:func:`video_backend`), before any episode runs.

    Args:
        run_dir: a run folder with exported models (``torchrl-sc train`` writes them).

    Keyword Args:
        episodes: test episodes (no exploration noise), run side by side.
        seed: seeds the episodes' reset seeds (reported in the result).
        actor: ``"champion"`` (``champion.pt``), ``"rl"`` (``rl_actor.pt``) or ``"mean"``
            (``cem_mean.pt``).
        video: also record one more episode (its env seeded with ``seed``; not one of the
            ``episodes``: the return is reported apart) to ``run_dir/videos/``.
        video_steps: cap on the video's length (default: the env's episode limit).
        device: where the actor runs.

    Returns:
        The result also stored in ``eval.json`` under the actor's name: ``env``,
        ``episodes``, ``mean``, ``std`` (population std over episodes), ``returns``,
        ``lengths``, ``episode_seeds``, the model's ``sha256`` and ``video`` (or ``None``).

    Raises:
        EvalError: one line naming the bad option or file (nothing is written).

    Examples:
        >>> import tempfile
        >>> from torchrl_sc import make_actor
        >>> from torchrl_sc.export import save_actor
        >>> run = tempfile.mkdtemp()
        >>> _ = save_actor(f"{run}/champion.pt", make_actor(11, 3), env="Hopper-v5")
        >>> result = evaluate_run(run, episodes=2)
        >>> result["env"], len(result["returns"]), (Path(run) / "eval.json").exists()
        ('Hopper-v5', 2, True)
    """
    dev = _check_options(episodes, seed, actor, video, video_steps, device)
    folder = Path(run_dir)
    if not folder.is_dir():
        raise EvalError(f"run_dir: {str(run_dir)!r} is not a folder")
    weights, spec, policy = _load_model(folder, actor, dev)
    env_id = spec["env"]["id"]
    backend = video_backend(env_id) if video else None
    result: dict[str, Any] = {
        "actor": actor,
        "model": weights.name,
        "sha256": spec.get("sha256"),
        "env": env_id,
        "episodes": episodes,
        "seed": seed,
        **_test_episodes(policy, env_id, episodes, seed, dev),
        "device": str(dev),
        "video": None,
    }
    if backend is not None:
        (folder / "videos").mkdir(exist_ok=True)
        steps = video_steps or (spec["env"].get("max_episode_steps") or 1000)
        path = folder / "videos" / f"{weights.stem}__seed{seed}.mp4"
        try:
            result["video"] = record_episode(weights, env_id, path, seed=seed, max_steps=steps, backend=backend)
        except Exception as err:  # the probe passed, but this process cannot render
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            raise VideoUnavailable(f"video=true: rendering failed in this process ({first})") from None
    _store(folder / "eval.json", actor, result)
    return result


def _load_model(folder: Path, actor: str, dev: torch.device) -> tuple[Path, dict[str, Any], Any]:
    """``(weights file, spec, policy)`` of ``actor`` in the run folder, its spec naming an
    env whose sizes are the weights' (else one :class:`EvalError` naming the file)."""
    weights = folder / MODEL_FILES[actor]
    if not weights.is_file():
        present = [name for name, file in MODEL_FILES.items() if (folder / file).is_file()]
        have = f"it has actor={', '.join(present)}" if present else "it has no exported model (champion.pt ...)"
        raise EvalError(f"{weights}: no such file; {have}")
    try:
        spec = load_spec(weights)
        policy = load_actor(weights, device=dev)
    except ModelFileError as err:
        raise EvalError(str(err)) from None
    env_id = (spec.get("env") or {}).get("id")
    if env_id is None:
        raise EvalError(f"{weights.with_suffix('.json')}: its spec names no env to evaluate on")
    _check_env_matches(weights, spec, env_id)
    return weights, spec, policy


def _test_episodes(policy: Any, env_id: str, episodes: int, seed: int, dev: torch.device) -> dict[str, Any]:
    """``episodes`` test episodes of ``policy`` side by side (no noise, not stored): the
    result's ``mean``, ``std`` (population std), ``returns``, ``lengths``, ``episode_seeds``."""
    from torchrl_sc.collectors.population import PopulationCollector

    collector = PopulationCollector(env_id, seed=seed, device=dev)
    try:
        res = collector.rollout(policy, episodes, store=False)
    finally:
        collector.shutdown()
    returns = res.returns[0].tolist()
    mean = sum(returns) / len(returns)
    std = math.sqrt(sum((r - mean) ** 2 for r in returns) / len(returns))
    return {
        "mean": mean,
        "std": std,
        "returns": returns,
        "lengths": res.lengths[0].tolist(),
        "episode_seeds": res.seeds[0].tolist(),
    }


def _check_env_matches(weights: Path, spec: dict[str, Any], env_id: str) -> None:
    """The spec's env exists and its observation / action sizes are the weights' (a spec
    edited to another env, or weights copied from another run, fail here in one line
    instead of with a shape error mid-episode).

    Args:
        weights: the actor's ``NAME.pt`` (named in the message).
        spec: its loaded spec (:func:`~torchrl_sc.export.load_spec`).
        env_id: the spec's env id.

    Raises:
        EvalError: the env id is unknown, or its sizes differ from the architecture's.

    Examples:
        >>> spec = {"architecture": {"obs_dim": 17, "action_dim": 6}}
        >>> try:
        ...     _check_env_matches(Path("champion.pt"), spec, "Hopper-v5")
        ... except EvalError as err:
        ...     print(err)
        champion.json: env Hopper-v5 has observation size 11 and action size 3, the weights in champion.pt take 17 and 6 (a spec edited to another env, or weights of another run?)
    """
    from torchrl_sc.envs.batched import check_env_id

    try:
        obs_dim, action_dim = check_env_id(env_id)
    except ValueError as err:
        raise EvalError(f"{weights.with_suffix('.json')}: {one_line(err, 300)}") from None
    arch = spec["architecture"]
    if (int(arch["obs_dim"]), int(arch["action_dim"])) != (obs_dim, action_dim):
        raise EvalError(
            f"{weights.with_suffix('.json')}: env {env_id} has observation size {obs_dim} and action size "
            f"{action_dim}, the weights in {weights} take {arch['obs_dim']} and {arch['action_dim']} "
            "(a spec edited to another env, or weights of another run?)"
        )


def _store(path: Path, actor: str, result: dict[str, Any]) -> None:
    """Merge ``result`` under ``actor`` into ``eval.json`` (other actors' results kept)."""
    data: dict[str, Any] = {}
    if path.is_file():
        try:
            old = json.loads(path.read_text())
            data = old if isinstance(old, dict) else {}
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            data = {}
    data[actor] = result
    atomic_write(path, lambda f: f.write(json.dumps(data, indent=2).encode()))


def format_result(result: dict[str, Any]) -> str:
    """The one-line report of :func:`evaluate_run`'s result.

    Examples:
        >>> format_result({"model": "champion.pt", "env": "Hopper-v5", "mean": 1234.54, "std": 67.8, "episodes": 10})
        'champion on Hopper-v5: 1234.5 +- 67.8 over 10 episodes'
    """
    name = Path(result["model"]).stem
    return f"{name} on {result['env']}: {result['mean']:.1f} +- {result['std']:.1f} over {result['episodes']} episodes"
