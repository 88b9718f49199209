"""The lean DDPG / TD3 updates replayed as CUDA graphs where the networks live on a GPU
(:class:`tensordict.nn.CudaGraphModule`, as TorchRL's own scripts use it): one launch per
update instead of ~190 kernel launches from Python. The same updates in the same order:
each call is one update, graphed or not (docs/performance.md, "The GPU path";
``tests/test_cuda_graph.py``).
"""

from __future__ import annotations

import torch
from tensordict.nn import CudaGraphModule

from torchrl_sc.fast._warn import info_once

__all__ = ["GraphedUpdates"]


class _Same:
    """Equal to another ``_Same`` of the same object only (a key entry that holds its
    object, so that its ``id`` cannot be reused, and never compares tensor values: that
    would wait for the device)."""

    __slots__ = ("obj",)

    def __init__(self, obj) -> None:
        self.obj = obj

    def __eq__(self, other) -> bool:
        return isinstance(other, _Same) and other.obj is self.obj

    __hash__ = None  # type: ignore[assignment]


def _adam_settings(optimizer: torch.optim.Optimizer) -> tuple:
    """What :func:`~torchrl_sc.fast.lean.flat_adam_` reads of an optimiser on the host (a
    tensor ``lr`` by identity and version)."""
    group = optimizer.param_groups[0]
    lr = group["lr"]
    lr = (_Same(lr), lr._version) if isinstance(lr, torch.Tensor) else lr
    return lr, tuple(group["betas"]), group["eps"], len(optimizer.param_groups)


class GraphedUpdates:
    """What the lean steppers (:mod:`torchrl_sc.fast.steppers`) add to run each update
    through a CUDA graph on a CUDA layout: the update functions take only tensors, read
    nothing of a tensor on the host, and are called through :meth:`_graphed`.

    Examples:
        >>> from torchrl_sc import DDPGAgent
        >>> stepper = DDPGAgent(3, 1, backend="fast").stepper
        >>> stepper.cuda_graph  # on by default; without effect on this CPU layout
        True
    """

    _name = ""
    #: where the networks live on a CUDA device: replay each lean update as one CUDA graph.
    #: ``False`` (on the class or the instance) for eager updates. Without effect on the CPU.
    cuda_graph: bool = True
    #: the calls before the capture (eager, on a side stream); the capture is the next one
    graph_warmup: int = 3

    def _init_graphs(self) -> None:
        self._graphs: dict[tuple, tuple[tuple, CudaGraphModule]] = {}  # (groups, settings, shapes) -> (key, graph)
        self._gamma_cache: tuple | None = None

    def _gamma(self) -> float:
        """The TD(0) estimator's ``gamma`` as a float, read again only when the estimator, its
        ``gamma`` tensor or that tensor's version changes (a read of a GPU tensor waits for
        the device, and cannot happen inside a CUDA-graph capture)."""
        estimator = self.loss.value_estimator
        gamma = estimator.gamma
        key = (_Same(estimator), _Same(gamma), getattr(gamma, "_version", None))
        if self._gamma_cache is None or self._gamma_cache[0] != key:
            self._gamma_cache = (key, float(gamma))
        return self._gamma_cache[1]

    def _graphed(self, fn, groups: tuple[str, ...], settings: tuple, *args: torch.Tensor):
        """``fn(*args)``, an update of the networks ``groups``; on a CUDA layout (with
        :attr:`cuda_graph`) through a :class:`~tensordict.nn.CudaGraphModule` of ``fn``:
        each call is one update either way (the warmup calls run ``fn``, the capture call
        runs it once on copies of the inputs and records it, later calls copy the inputs
        in and replay).

        A graph bakes in what ``fn`` reads on the host: ``settings`` (clipping), the
        estimator's gamma and the hyper-parameters of the groups' optimisers are its key,
        and a new graph is captured when the key changes. Their states are bound to the
        layout here, outside the graph, so that a ``load_state_dict`` reaches the buffers
        the graph updates.
        """
        if not self._graph_applies():
            return fn(*args)
        layout, every = self._layout, self._optimizers()
        optims = {g: every[g] for g in groups}
        for group, optimizer in optims.items():
            if not layout.bound(group, optimizer):
                layout.bind_optimizer(group, optimizer)
        key = (settings, self._gamma(), *(_adam_settings(o) for o in optims.values()))
        slot = (groups, settings, tuple(a.shape for a in args))
        entry = self._graphs.get(slot)
        if entry is None or entry[0] != key:
            info_once(f"torchrl_sc.fast: the lean {self._name} update replays as a CUDA graph")
            graph = CudaGraphModule(fn, warmup=self.graph_warmup, device=layout.params.device)
            entry = self._graphs[slot] = (key, graph)
        return entry[1](*args)

    def _graph_applies(self) -> bool:
        """Whether updates replay as CUDA graphs: :attr:`cuda_graph` and a CUDA layout."""
        return self.cuda_graph and self._layout.params.device.type == "cuda"

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        raise NotImplementedError
