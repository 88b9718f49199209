"""Save and load actors as weights plus the architecture they need.

An exported actor is two files side by side:

* ``NAME.pt``: the actor network's plain ``state_dict`` (a ``dict`` of CPU tensors, keys such
  as ``"0.weight"``), written with :func:`torch.save` and read back with
  ``torch.load(..., weights_only=True)``: no pickled code;
* ``NAME.json``: the architecture spec, i.e. the arguments of
  :func:`torchrl_sc.population.make_actor` (``obs_dim``, ``action_dim``, ``hidden``,
  ``layer_norm``, the TensorDict keys), the env id and its action bounds (the actor's
  ``tanh`` outputs in ``[-1, 1]`` are mapped affinely onto them, as the collectors do), the
  SHA-256 of the weights file, the library versions and free ``metadata`` (algorithm, seed,
  generation, fitness ...).

:func:`load_actor` rebuilds a TorchRL policy (a :class:`~tensordict.nn.TensorDictModule`
reading ``"observation"`` and writing ``"action"``) from these two files alone. The library's
trainers write ``champion``, ``rl_actor`` and (CEM family) ``cem_mean`` into the run folder
through :func:`~torchrl_sc.trainers.export.export_models`, with every checkpoint
(:class:`~torchrl_sc.trainers.export.ExportHook` does it on a user's own trainer). Writes are atomic
(a temporary file in the same folder, then :func:`os.replace`), the weights before the spec,
so a reader never sees a spec without its weights; the checksum catches a spec that was
paired with other weights.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn

from torchrl_sc.architecture import actor_architecture, actor_keys, as_net, check_architecture
from torchrl_sc.files import atomic_write
from torchrl_sc.population import Population, make_actor
from torchrl_sc.versions import versions

__all__ = [
    "ModelFileError",
    "load_actor",
    "load_spec",
    "save_actor",
    "save_population_member",
]

FORMAT = "torchrl_sc.actor"
FORMAT_VERSION = 1

#: what :func:`export_models` writes into a run folder: actor name -> weights file
MODEL_FILES: dict[str, str] = {"champion": "champion.pt", "rl": "rl_actor.pt", "mean": "cem_mean.pt"}


class ModelFileError(ValueError):
    """A model file that cannot be used: missing, unreadable, corrupt, or not an actor
    spec this version understands. The message is one line naming the file.

    Examples:
        >>> try:
        ...     load_actor("no/such/champion.pt")
        ... except ModelFileError as err:
        ...     print(err)
        no/such/champion.json: no such file (an exported actor is NAME.pt + NAME.json)
    """


# ----------------------------------------------------------------------------- helpers
@functools.lru_cache(maxsize=32)
def _env_info(env_id: str) -> tuple[int, int, tuple[float, ...], tuple[float, ...], int | None]:
    """``(obs_dim, action_dim, low, high, max_episode_steps)`` of a gymnasium id."""
    import gymnasium as gym

    from torchrl_sc.envs.batched import check_env_id

    obs_dim, action_dim = check_env_id(env_id)
    env = gym.make(env_id)  # gym.make imports a module:EnvId's module, gym.spec does not
    try:
        low = tuple(float(v) for v in env.action_space.low.reshape(-1))
        high = tuple(float(v) for v in env.action_space.high.reshape(-1))
        steps = env.spec.max_episode_steps if env.spec is not None else None
    finally:
        env.close()
    return obs_dim, action_dim, low, high, steps


def _spec_path(path: Path) -> Path:
    return path.with_suffix(".json")


def _check_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    if path.suffix != ".pt":
        raise ValueError(f"path: must name the weights file NAME.pt (the spec goes to NAME.json), got {str(path)!r}")
    if not path.parent.is_dir():
        raise ValueError(f"path: folder {str(path.parent)!r} does not exist")
    return path


def _write(
    path: Path,
    weights: dict[str, torch.Tensor],
    arch: dict[str, Any],
    *,
    keys: tuple[str, str],
    env: str | None,
    metadata: Mapping[str, Any] | None,
) -> Path:
    """Validate everything, then write ``path`` (weights) and its spec, atomically."""
    env_spec = None
    if env is not None:
        if not isinstance(env, str):
            raise ValueError(f"env: must be a gymnasium id (a string) or None, got {type(env).__name__}")
        obs_dim, action_dim, low, high, max_steps = _env_info(env)
        if (obs_dim, action_dim) != (arch["obs_dim"], arch["action_dim"]):
            raise ValueError(
                f"env: {env} has obs_dim={obs_dim}, action_dim={action_dim}; the actor has "
                f"obs_dim={arch['obs_dim']}, action_dim={arch['action_dim']}"
            )
        env_spec = {"id": env, "action_low": list(low), "action_high": list(high), "max_episode_steps": max_steps}
    try:
        meta_text = json.dumps(dict(metadata or {}))
    except TypeError as err:
        raise ValueError(f"metadata: must be JSON-serialisable ({err})") from None
    blob = _serialise(weights)
    spec = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "weights": path.name,
        "sha256": hashlib.sha256(blob).hexdigest(),
        "builder": "torchrl_sc.population.make_actor",
        "architecture": {**arch, "observation_key": keys[0], "action_key": keys[1]},
        "output": "tanh, in [-1, 1]; mapped affinely onto env.action_low .. env.action_high",
        "env": env_spec,
        "versions": versions(),
        "metadata": json.loads(meta_text),
    }
    atomic_write(path, lambda f: f.write(blob))
    atomic_write(_spec_path(path), lambda f: f.write(json.dumps(spec, indent=2).encode()))
    return path


def _serialise(weights: dict[str, torch.Tensor]) -> bytes:
    buf = io.BytesIO()
    torch.save(weights, buf)
    return buf.getvalue()


# ----------------------------------------------------------------------------- saving
def save_actor(
    path: str | os.PathLike,
    actor: nn.Module,
    *,
    env: str | None = None,
    obs_dim: int | None = None,
    action_dim: int | None = None,
    hidden: Sequence[int] | None = None,
    layer_norm: bool | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``actor``'s weights to ``path`` (``NAME.pt``) and its spec to ``NAME.json``.

    The architecture is read off the actor and checked to be one that
    :func:`~torchrl_sc.population.make_actor` rebuilds; the optional ``obs_dim``,
    ``action_dim``, ``hidden`` and ``layer_norm`` are checked against it. Everything is
    validated before anything is written.

    Args:
        path: the weights file, ending in ``.pt``, in an existing folder.
        actor: a :func:`~torchrl_sc.population.make_actor` actor (or its bare
            :func:`~torchrl_sc.population.make_actor_net` network), on any device.

    Keyword Args:
        env: the gymnasium id it acts in (its action bounds are stored; its sizes must match
            the actor's), or ``None``.
        obs_dim, action_dim, hidden, layer_norm: expected architecture (``None``: not checked).
        metadata: JSON-serialisable facts stored with it (algorithm, seed, fitness ...).

    Returns:
        ``path``.

    Raises:
        ValueError: one line naming the bad argument.

    Examples:
        >>> import tempfile
        >>> from torchrl_sc.population import make_actor
        >>> folder = tempfile.mkdtemp()
        >>> path = save_actor(f"{folder}/actor.pt", make_actor(11, 3), env="Hopper-v5", metadata={"seed": 0})
        >>> load_spec(path)["architecture"]["hidden"], load_spec(path)["env"]["id"]
        ([64, 64], 'Hopper-v5')
    """
    if not isinstance(actor, nn.Module):
        raise ValueError(f"actor: must be a torch.nn.Module, got {type(actor).__name__}")
    path = _check_path(path)
    net = as_net(actor)
    arch = actor_architecture(net)
    check_architecture(arch, obs_dim=obs_dim, action_dim=action_dim, hidden=hidden, layer_norm=layer_norm)
    weights = {k: v.detach().to("cpu", copy=True).contiguous() for k, v in net.state_dict().items()}
    if any(v.is_meta for v in weights.values()):
        raise ValueError("actor: has no weights (meta tensors); export a population member instead")
    return _write(path, weights, arch, keys=actor_keys(actor), env=env, metadata=metadata)


def save_population_member(
    path: str | os.PathLike,
    population: Population,
    index: int,
    *,
    env: str | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> Path:
    """Write individual ``index`` of ``population`` like :func:`save_actor`.

    The individual's weights are one row of the stacked parameters (``population.params
    [index]``, a single indexing of every leaf, no loop over individuals); the architecture
    is the population's template.

    Args:
        path: the weights file, ending in ``.pt``.
        population: a :class:`~torchrl_sc.population.Population` of
            :func:`~torchrl_sc.population.make_actor` actors.
        index: the individual, in ``[0, len(population))``.

    Keyword Args:
        env, metadata: as in :func:`save_actor`.

    Examples:
        >>> import tempfile
        >>> from torchrl_sc.population import make_actor
        >>> pop = Population.from_factory(lambda: make_actor(11, 3), n=4)
        >>> path = save_population_member(f"{tempfile.mkdtemp()}/best.pt", pop, 2, env="Hopper-v5")
        >>> obs = torch.randn(5, 11)
        >>> torch.equal(load_actor(path).module(obs), pop.individual(2).module(obs))
        True
    """
    if not isinstance(population, Population):
        raise ValueError(f"population: must be a torchrl_sc Population, got {type(population).__name__}")
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(population):
        raise ValueError(f"index: must be an integer in [0, {len(population) - 1}], got {index!r}")
    path = _check_path(path)
    arch = actor_architecture(population.template)
    row: TensorDictBase = population.params[index].flatten_keys(".")
    weights = {str(k): v.detach().to("cpu", copy=True).contiguous() for k, v in row.items()}
    return _write(path, weights, arch, keys=population.io_keys, env=env, metadata=metadata)


# ----------------------------------------------------------------------------- loading
def _resolve(path: str | os.PathLike) -> Path:
    path = Path(path)
    if path.is_dir():
        path = path / MODEL_FILES["champion"]
    return path.with_suffix(".pt") if path.suffix == ".json" else path


def load_spec(path: str | os.PathLike) -> dict[str, Any]:
    """The spec (``NAME.json``) of an exported actor.

    Args:
        path: ``NAME.pt``, ``NAME.json`` or a run folder (its ``champion``).

    Raises:
        ModelFileError: the spec is missing, not JSON, or not an actor spec.

    Examples:
        >>> import tempfile
        >>> from torchrl_sc.population import make_actor
        >>> path = save_actor(f"{tempfile.mkdtemp()}/a.pt", make_actor(3, 1, hidden=(8,)))
        >>> spec = load_spec(path)
        >>> spec["format"], spec["architecture"]["obs_dim"], spec["env"]
        ('torchrl_sc.actor', 3, None)
    """
    spec_path = _spec_path(_resolve(path))
    if not spec_path.is_file():
        raise ModelFileError(f"{spec_path}: no such file (an exported actor is NAME.pt + NAME.json)")
    try:
        spec = json.loads(spec_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ModelFileError(f"{spec_path}: not a readable JSON spec ({type(err).__name__})") from None
    if not isinstance(spec, dict) or spec.get("format") != FORMAT:
        raise ModelFileError(f"{spec_path}: not a torchrl_sc actor spec (no format {FORMAT!r})")
    if spec.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(
            f"{spec_path}: format_version {spec.get('format_version')!r}; this torchrl_sc reads {FORMAT_VERSION}"
        )
    arch = spec.get("architecture")
    needed = ("obs_dim", "action_dim", "hidden", "layer_norm", "observation_key", "action_key")
    if not isinstance(arch, dict) or any(k not in arch for k in needed):
        raise ModelFileError(f"{spec_path}: architecture must give {', '.join(needed)}")
    return spec


class _ToBounds(nn.Module):
    """``a in [-1, 1] -> center + half * a`` (the collectors' map onto the env's bounds)."""

    def __init__(self, low: Sequence[float], high: Sequence[float]) -> None:
        super().__init__()
        low_t, high_t = torch.tensor(low, dtype=torch.float32), torch.tensor(high, dtype=torch.float32)
        self.register_buffer("offset", (high_t + low_t) / 2)
        self.register_buffer("scale", (high_t - low_t) / 2)

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        return self.offset + self.scale * action.clamp(-1.0, 1.0)


def _read_weights(weights_path: Path, sha256: str | None) -> dict[str, torch.Tensor]:
    """The ``state_dict`` in ``weights_path``, checked against its spec's ``sha256``."""
    if not weights_path.is_file():
        raise ModelFileError(f"{weights_path}: no such file (the weights named by its spec)")
    blob = weights_path.read_bytes()
    if sha256 is not None and hashlib.sha256(blob).hexdigest() != sha256:
        raise ModelFileError(f"{weights_path}: checksum differs from its spec's sha256 (corrupt or replaced file)")
    try:
        weights = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for a bad file
        raise ModelFileError(f"{weights_path}: not a readable weights file ({type(err).__name__})") from None
    if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
        raise ModelFileError(f"{weights_path}: must hold a state_dict (a dict of tensors)")
    return weights


def load_actor(
    path: str | os.PathLike, *, device: torch.device | str = "cpu", env_bounds: bool = False
) -> TensorDictModuleBase:
    """Rebuild an exported actor from its two files alone.

    Args:
        path: ``NAME.pt``, ``NAME.json`` or a run folder (its ``champion.pt``).

    Keyword Args:
        device: where the returned module lives.
        env_bounds: append the affine map of the ``tanh`` output onto the env's action
            bounds stored in the spec (a :class:`~tensordict.nn.TensorDictSequential`), for a
            plain TorchRL rollout on an env whose bounds are not ``[-1, 1]``. Default
            ``False``: the :func:`~torchrl_sc.population.make_actor` module itself, outputs
            in ``[-1, 1]`` (MuJoCo's bounds, and what the library's collectors expect).

    Returns:
        A TorchRL policy reading ``"observation"`` and writing ``"action"`` (the keys of the
        spec), in eval mode, with the saved weights bit for bit.

    Raises:
        ModelFileError: a file is missing, unreadable, corrupt or does not match its spec.

    Examples:
        >>> import tempfile
        >>> from tensordict import TensorDict
        >>> from torchrl_sc.population import make_actor
        >>> actor = make_actor(11, 3)
        >>> path = save_actor(f"{tempfile.mkdtemp()}/actor.pt", actor)
        >>> td = TensorDict(observation=torch.randn(4, 11), batch_size=[4])
        >>> torch.equal(load_actor(path)(td.clone())["action"], actor(td.clone())["action"])
        True
    """
    spec = load_spec(path)
    weights_path = _resolve(path).with_name(spec.get("weights", _resolve(path).name))
    weights = _read_weights(weights_path, spec.get("sha256"))
    arch = spec["architecture"]
    try:
        actor = make_actor(
            int(arch["obs_dim"]),
            int(arch["action_dim"]),
            hidden=[int(w) for w in arch["hidden"]],
            layer_norm=bool(arch["layer_norm"]),
            observation_key=arch["observation_key"],
            action_key=arch["action_key"],
        )
        actor.module.load_state_dict(weights, strict=True)
    except (RuntimeError, ValueError, TypeError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ModelFileError(f"{weights_path}: weights do not fit the spec's architecture ({first})") from None
    policy: TensorDictModuleBase = actor
    if env_bounds:
        if spec.get("env") is None:
            raise ModelFileError(f"{_spec_path(weights_path)}: env_bounds=True needs the spec's env, which is null")
        key = arch["action_key"]
        bounds = _ToBounds(spec["env"]["action_low"], spec["env"]["action_high"])
        policy = TensorDictSequential(actor, TensorDictModule(bounds, in_keys=[key], out_keys=[key]))
    return policy.to(device).eval()
