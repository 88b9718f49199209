"""Checkpoints of a training run and exact resume, on :mod:`torchrl.checkpoint`.

A checkpoint is a :class:`torchrl.checkpoint.Checkpoint` directory (a JSON manifest and one
TensorDict payload per component, no pickled code) holding everything the run needs to
continue exactly where it stopped: every registered trainer module (population and genetic
memories, evolution and SC state with their generators, the ranking's champion record,
collectors' episode-seed streams and exploration noise, test history, log positions), the
RL agent (networks, targets,
optimisers), the replay buffer's filled rows and write cursor, the trainer's counters and
the process-global RNGs (python, numpy, torch).

Checkpoints are taken at generation boundaries, where no episode is in flight, by
:class:`~torchrl_sc.trainers.checkpointing.CheckpointHook` (every ``checkpoint_every`` minutes or generations, at the end of
the run and when a stop is requested), into ``RUN_DIR/checkpoints/`` through a
:class:`torchrl.checkpoint.CheckpointRotation` that keeps the newest two. Each write is
atomic (:class:`DurableCheckpoint`): the checkpoint is written to a hidden folder beside its
final name, every file is fsynced, then the folder is renamed into place and the parent
folder fsynced; the previous checkpoint is deleted only after that. A kill at any instant,
mid-write included, leaves the previous complete checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import shutil
import time
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.checkpoint import Checkpoint

from torchrl_sc.files import DiskFullError, disk_full

__all__ = [
    "CheckpointError",
    "CheckpointSchedule",
    "CompactReplayBuffer",
    "DurableCheckpoint",
    "checkpoint_tensors",
    "latest_checkpoint",
    "state_bytes",
    "verify_checkpoint",
]

CHECKPOINT_DIR = "checkpoints"
CHECKSUMS = "checksums.json"
_SCHEDULE = re.compile(r"^\s*(?:(\d+(?:\.\d*)?|\.\d+)\s*(min|gen)|off)\s*$")


class CheckpointError(ValueError):
    """A checkpoint or a resume folder cannot be used (one-line message naming it).

    Examples:
        >>> try:
        ...     latest_checkpoint("/no/such/run")
        ... except CheckpointError as err:
        ...     print(err)
        resume: /no/such/run is not a folder
    """


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def verify_checkpoint(path: str | Path) -> Path:
    """Check a checkpoint against the sizes and SHA-256 sums written with it, before any
    work; returns the path.

    Raises:
        CheckpointError: a file is missing, truncated or altered (one line naming it).

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     path = DurableCheckpoint(net=torch.nn.Linear(2, 1)).save(f"{tmp}/ckpt")
        ...     _ = verify_checkpoint(path)
        ...     _ = (path / "manifest.json").write_text("{}")
        ...     try:
        ...         verify_checkpoint(path)
        ...     except CheckpointError as err:
        ...         "manifest.json" in str(err)
        True
    """
    root = Path(path)
    try:
        sums = json.loads((root / CHECKSUMS).read_text())
    except (OSError, ValueError):
        raise CheckpointError(f"resume: {root} is not a complete checkpoint (no readable {CHECKSUMS})") from None
    for name, (size, digest) in sums.items():
        file = root / name
        if not file.is_file():
            raise CheckpointError(f"resume: {root} is damaged ({name} is missing)")
        if file.stat().st_size != size:
            raise CheckpointError(f"resume: {root} is damaged ({name}: {file.stat().st_size} bytes, {size} written)")
        if _sha256(file) != digest:
            raise CheckpointError(f"resume: {root} is damaged ({name} differs from what was written)")
    return root


def state_bytes(value: Any) -> int:
    """The bytes of every tensor in a state (dicts, lists, TensorDicts): what a
    checkpoint's payload of it takes on disk, give or take its small JSON schema.

    Examples:
        >>> state_bytes({"w": torch.zeros(10), "more": [torch.zeros(2, dtype=torch.float64)], "n": 3})
        56
    """
    if isinstance(value, torch.Tensor):
        return value.numel() * value.element_size()
    if isinstance(value, TensorDictBase):
        return sum(state_bytes(v) for v in value.values(True, True))
    if isinstance(value, Mapping):
        return sum(state_bytes(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return sum(state_bytes(v) for v in value)
    return 0


class DurableCheckpoint(Checkpoint):
    """:class:`torchrl.checkpoint.Checkpoint` whose saves survive a crash or power loss,
    and whose damage is detected before use.

    TorchRL stages a save in a hidden folder and renames it into place; this subclass
    has it stage into a hidden folder of its own, records every file's size and SHA-256
    (``checksums.json``, checked by :func:`verify_checkpoint`), fsyncs every file and folder
    of it, renames it into place and fsyncs the parent, so the rename is durable and a
    reader never sees a partial checkpoint under the final name. Loading is TorchRL's.

    Examples:
        >>> import tempfile, torch
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     path = DurableCheckpoint(net=torch.nn.Linear(2, 1)).save(f"{tmp}/ckpt")
        ...     sorted(p.name for p in Path(tmp).iterdir()), (path / "checksums.json").is_file()
        (['ckpt'], True)
    """

    #: room kept on top of the payload's tensors (schemas, manifest, checksums, filesystem blocks)
    SLACK_BYTES = 1 << 20

    def expected_bytes(self) -> int:
        """The space a save needs: every component's tensors, plus :attr:`SLACK_BYTES`
        and 1%."""
        payload = sum(state_bytes(c.state_dict()) for c in self.components.values())
        return payload + payload // 100 + self.SLACK_BYTES

    def save(self, path: str | Path, **kwargs: Any) -> Path:  # type: ignore[override]
        """Write the checkpoint at ``path``, atomically; first check the free space
        against :meth:`expected_bytes` (a payload is written through a memory map, and a
        full tmpfs answers that with SIGBUS, which cannot be caught).

        Raises:
            DiskFullError: not enough free space, or a write failed with ``ENOSPC`` /
                ``EDQUOT``; nothing is left of this save, the previous checkpoint is intact.
        """
        destination = Path(path).expanduser().absolute()
        try:
            destination.parent.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise (disk_full(err, destination.parent) or err) from None
        needed = self.expected_bytes()
        free = shutil.disk_usage(destination.parent).free
        if free < needed:
            raise DiskFullError(destination, needed=needed, free=free)
        staged = destination.parent / f".{destination.name}.durable-{uuid.uuid4().hex}"
        try:
            self._save_staged(staged, destination, **kwargs)
        except OSError as err:
            full = disk_full(err, destination)
            if full is None:
                raise
            raise DiskFullError(destination, needed=needed, free=full.free) from err
        finally:
            if staged.exists():
                Checkpoint._remove_path(staged)
        return destination

    def _save_staged(self, staged: Path, destination: Path, **kwargs: Any) -> None:
        """Stage, checksum, fsync, rename into place (the previous checkpoint stays until then)."""
        super().save(staged, **kwargs)
        sums = {
            str(f.relative_to(staged)): [f.stat().st_size, _sha256(f)] for f in sorted(staged.rglob("*")) if f.is_file()
        }
        (staged / CHECKSUMS).write_text(json.dumps(sums, indent=1))
        for root, _dirs, files in os.walk(staged):
            for name in files:
                _fsync(Path(root) / name)
            _fsync(Path(root))
        if destination.exists():  # the same step saved again: replace it whole
            old = destination.parent / f".{destination.name}.old-{uuid.uuid4().hex}"
            os.replace(destination, old)
            os.replace(staged, destination)
            Checkpoint._remove_path(old)
        else:
            os.replace(staged, destination)
        _fsync(destination.parent)


class CompactReplayBuffer:
    """A checkpoint view of a TorchRL replay buffer that stores only its filled rows.

    ``TensorDictReplayBuffer.state_dict()`` holds the storage at full capacity (a
    :class:`~torchrl.data.LazyTensorStorage` allocates all of it at the first write: ~120 MB
    for Hopper at a 1e6 capacity, after any number of transitions). This view saves the
    first ``len(buffer)`` rows, which are all of the data whether or not the buffer has
    wrapped, plus the buffer's own state (writer cursor and write count, sampler, counters);
    loading writes the rows back at the same positions, so sampling continues exactly.

    Args:
        replay_buffer: a TorchRL replay buffer with a tensor storage.

    Examples:
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000))
        >>> _ = rb.extend(TensorDict(x=torch.arange(5.0), batch_size=[5]))
        >>> state = CompactReplayBuffer(rb).state_dict()
        >>> state["rows"]["x"].shape
        torch.Size([5])
        >>> fresh = TensorDictReplayBuffer(storage=LazyTensorStorage(1000))
        >>> CompactReplayBuffer(fresh).load_state_dict(state)
        >>> len(fresh), fresh.write_count
        (5, 5)
    """

    def __init__(self, replay_buffer: Any) -> None:
        self.replay_buffer = replay_buffer

    def state_dict(self) -> dict[str, Any]:
        rb = self.replay_buffer
        state = rb.state_dict()
        n = len(rb)
        storage = rb.storage
        rows = storage._storage[:n] if n else None  # TorchRL's storage attribute (no public view of it)
        state["_storage"] = {"_len": n, "initialized": bool(n), "max_size": storage.max_size}
        state["rows"] = rows.to_dict() if rows is not None else {}
        return state

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        rb = self.replay_buffer
        state = dict(state_dict)
        info, rows = state.pop("_storage"), state.pop("rows")
        n = int(info["_len"])
        if int(info["max_size"]) != rb.storage.max_size:
            raise CheckpointError(
                f"replay buffer: the checkpoint's capacity {info['max_size']} differs from this run's {rb.storage.max_size}"
            )
        if n:
            rb.storage.set(torch.arange(n), TensorDict(rows, batch_size=[n]))
        state["_storage"] = rb.storage.state_dict()  # as just written, at full capacity
        rng = state.get("_rng")
        generator = getattr(rb, "_rng", None)  # TorchRL's attribute (set_rng has no getter)
        if rng is not None and generator is not None:
            # into the buffer's own generator: TorchRL's load would replace it by a new one,
            # and the generator may be shared (a trainer's TorchRNG)
            generator.set_state(rng[0])
            state["_rng"] = None
        rb.load_state_dict(state)


class CheckpointSchedule:
    """When to checkpoint: ``"10min"`` (wall-clock minutes), ``"25gen"`` (generations) or
    ``"off"`` (only at the end of the run and on a stop request).

    Args:
        every: the schedule string.

    Examples:
        >>> CheckpointSchedule("10min").minutes, CheckpointSchedule("5gen").generations
        (10.0, 5)
        >>> CheckpointSchedule("off").due(generation=100, now=1e9)
        False
    """

    def __init__(self, every: str) -> None:
        match = _SCHEDULE.match(every) if isinstance(every, str) else None
        value = float(match.group(1)) if match and match.group(1) else None
        if match is None or (value is not None and (value <= 0 or not math.isfinite(value))):
            raise ValueError(f"checkpoint_every: must be N min, N gen (N > 0) or off, e.g. 10min, got {every!r}")
        unit = match.group(2)
        if unit == "gen" and value is not None and not value.is_integer():
            raise ValueError(f"checkpoint_every: generations must be a whole number, got {every!r}")
        self.every = every
        self.minutes = value if unit == "min" else None
        self.generations = int(value) if unit == "gen" and value is not None else None
        self.off = value is None  # only at the end of the run and on a stop request
        self.last_time = time.monotonic()
        self.last_generation = 0

    def due(self, *, generation: int, now: float | None = None) -> bool:
        """Whether a checkpoint is due at the end of ``generation``."""
        if self.generations is not None:
            return generation - self.last_generation >= self.generations
        if self.minutes is not None:
            now = time.monotonic() if now is None else now
            return now - self.last_time >= 60.0 * self.minutes
        return False

    def saved(self, generation: int) -> None:
        self.last_time = time.monotonic()
        self.last_generation = generation


def latest_checkpoint(run_dir: str | Path) -> Path:
    """The newest checkpoint of a run folder, verified (:func:`verify_checkpoint`).

    Raises:
        CheckpointError: ``run_dir`` is not a folder, holds no checkpoint, or its newest is
            damaged (the message names an older complete one, if there is one).

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     try:
        ...         latest_checkpoint(tmp)
        ...     except CheckpointError as err:
        ...         "no checkpoint" in str(err)
        True
    """
    run = Path(run_dir)
    if not run.is_dir():
        raise CheckpointError(f"resume: {run_dir} is not a folder")
    folder = run / CHECKPOINT_DIR
    found = sorted(
        (int(m.group(1)), p)
        for p in (folder.iterdir() if folder.is_dir() else ())
        if p.is_dir() and (m := re.fullmatch(r"checkpoint-(\d+)", p.name))
    )
    if not found:
        raise CheckpointError(f"resume: {run_dir} has no checkpoint (no {CHECKPOINT_DIR}/checkpoint-* folder)")
    try:
        return verify_checkpoint(found[-1][1])
    except CheckpointError as err:
        for _step, older in reversed(found[:-1]):
            try:
                verify_checkpoint(older)
            except CheckpointError:
                continue
            raise CheckpointError(
                f"{err}; the previous one, {older.name}, is complete: move the damaged folder away to resume from it"
            ) from None
        raise


def checkpoint_tensors(path: str | Path) -> dict[str, torch.Tensor]:
    """Every tensor of a checkpoint (parameters, optimiser moments, replay rows, generator
    and RNG states), by a dotted path; read without building a trainer. Two runs that
    should be the same are, to the bit, when these are equal (wall-clock figures are Python
    floats and not among them).

    Examples:
        >>> import tempfile
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     path = DurableCheckpoint(net=torch.nn.Linear(2, 1)).save(f"{tmp}/ckpt")
        ...     sorted(checkpoint_tensors(path))
        ['net.bias', 'net.weight']
    """
    out: dict[str, torch.Tensor] = {}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, torch.Tensor):
            out[prefix] = value
        elif isinstance(value, Mapping):
            for key, item in value.items():
                walk(f"{prefix}.{key}", item)
        elif isinstance(value, (list, tuple)):
            for i, item in enumerate(value):
                walk(f"{prefix}.{i}", item)

    for name in Checkpoint.manifest(path)["components"]:
        walk(name, Checkpoint.read_component(path, name))
    return out
