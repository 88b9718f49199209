"""What ``torch.compile`` makes of the whole DDPG step, against the fast backend's lean update.

The lean-update issue asks for ``torch.compile`` of the whole step as a baseline to beat.
``rl_update.py``'s ``compiled`` path compiles the core's TorchRL update (``DDPGLoss`` on
TensorDicts, backward, clipping, both Adam steps); this script gives ``torch.compile`` its
best case instead: the agent's own networks (the authors' two-stream critic with LayerNorm,
the actor with LayerNorm + tanh; Hopper sizes, batch 128) called on parameter lists through
``torch.func.functional_call``, no TensorDict, the loss and its backward one inductor graph
(``fullgraph=True``; AOTAutograd compiles the backward), and the rest as the fastest eager
ops torch has: ``clip_grad_norm_(foreach=True)``, ``Adam(fused=True)``, one
``_foreach_lerp_`` for the targets. Paths, in the same process, every repeat, order
rotated:

* ``lean``: ``DDPGAgent(backend="fast").update`` (the default);
* ``eager``: the functional step without ``torch.compile`` (what the compiler starts from);
* ``inductor``: the functional step, loss + backward compiled (inductor's defaults);
* ``inductor_cpp_wrapper``: the same with ``torch._inductor.config.cpp_wrapper = True``
  (the graph's kernels called from generated C++ instead of Python).

Every path draws its batches from the same pre-filled tensors. Before timing, the functional
step's first losses are checked against the agent's TorchRL ``DDPGLoss`` on the same batch
(the functional form computes the library's losses), and each compiled step's against the
eager form's (compilation must not change the math beyond float reassociation).
Compilation runs in a temporary cache directory that is removed at the end (a cold compile, timed; nothing left behind). One thread.

    python benchmarks/compile_whole_step.py            # ~5-10 minutes on a 2-core CPU (two compiles)
    python benchmarks/compile_whole_step.py --quick

Writes ``benchmarks/results/compile_whole_step[_quick].json``; ``ratio`` is the median over
repeats of (inductor's ms per update / lean's) within a repeat.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from _common import write_result
from rl_update import ACT, OBS, make_data, td_batch
from torch.func import functional_call

from torchrl_sc import DDPGAgent

BATCH = 128


def make_losses(actor: torch.nn.Module, critic: torch.nn.Module):
    """``DDPGLoss``'s two losses as a function of parameter lists, on the agent's own networks
    (``functional_call``: the modules' structure, the lists' values): the TD(0) value loss and
    ``-Q(s, pi(s))`` with the critic detached (the actor's loss moves the actor only)."""
    actor_names = [name for name, _ in actor.named_parameters()]
    critic_names = [name for name, _ in critic.named_parameters()]

    def pi(p, s):
        return functional_call(actor, dict(zip(actor_names, p)), (s,))

    def q(p, s, a):
        return functional_call(critic, dict(zip(critic_names, p)), (s, a))

    def losses(A, C, TA, TC, s, a, r, s2, term, gamma: float):
        with torch.no_grad():
            y = r + gamma * (1 - term) * q(TC, s2, pi(TA, s2))
        loss_value = (q(C, s, a) - y).pow(2).mean()
        loss_actor = -q([c.detach() for c in C], s, pi(A, s)).mean()
        return loss_actor, loss_value

    return losses


class FunctionalStep:
    """One DDPG update on parameter lists taken from ``agent`` (copies: the agent is not moved),
    with the agent's gamma, learning rates, critic clip and soft-update rate."""

    def __init__(self, agent: DDPGAgent, compiled: bool) -> None:
        self.A = [p.detach().clone().requires_grad_() for p in agent.loss.actor_network.module.parameters()]
        self.C = [p.detach().clone().requires_grad_() for p in agent.loss.value_network.module.parameters()]
        self.TA = [p.detach().clone() for p in self.A]
        self.TC = [p.detach().clone() for p in self.C]
        stepper = agent.stepper
        self.opt_a = torch.optim.Adam(self.A, lr=stepper.actor_optim.param_groups[0]["lr"], fused=True)
        self.opt_c = torch.optim.Adam(self.C, lr=stepper.critic_optim.param_groups[0]["lr"], fused=True)
        self.gamma = float(agent.loss.value_estimator.gamma)
        self.clip = stepper.critic_grad_clip
        self.tau = 1 - agent.target_updater.eps
        losses = make_losses(agent.loss.actor_network.module, agent.loss.value_network.module)
        self.fn = torch.compile(losses, fullgraph=True) if compiled else losses

    def __call__(self, s, a, r, s2, term) -> tuple[torch.Tensor, torch.Tensor]:
        loss_actor, loss_value = self.fn(self.A, self.C, self.TA, self.TC, s, a, r, s2, term, self.gamma)
        self.opt_a.zero_grad(set_to_none=False)
        self.opt_c.zero_grad(set_to_none=False)
        (loss_actor + loss_value).backward()
        torch.nn.utils.clip_grad_norm_(self.C, self.clip, foreach=True)
        self.opt_c.step()
        self.opt_a.step()
        with torch.no_grad():
            torch._foreach_lerp_(self.TA + self.TC, self.A + self.C, self.tau)
        return loss_actor.detach(), loss_value.detach()


def _check_losses(got: list[float], want: list[float], what: str) -> None:
    """Exit with one line when ``got`` differs from ``want`` beyond float reassociation."""
    if any(abs(g - w) > 1e-5 * max(1.0, abs(w)) for g, w in zip(got, want)):
        raise SystemExit(f"{what}: first losses {got} differ from {want}")


def _remove_new(folder: Path, before: set[Path] | None) -> None:
    """Remove what was added under ``folder`` since ``before`` (``None``: it did not exist;
    then the folder goes, with its parent if that is left empty)."""
    if before is None:
        shutil.rmtree(folder, ignore_errors=True)
        if folder.parent.is_dir() and not any(folder.parent.iterdir()):
            folder.parent.rmdir()
        return
    for path in sorted(set(folder.rglob("*")) - before, key=lambda p: len(p.parts), reverse=True):
        if path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
        else:
            path.unlink(missing_ok=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    n, repeats = (30, 2) if args.quick else (100, 12)
    data = make_data()
    size = data["s"].shape[0]
    gen = torch.Generator().manual_seed(0)
    agent = DDPGAgent(OBS, ACT, backend="fast")
    assert agent.stepper.fused, "the fast backend's lean DDPG update did not engage"

    def rows():
        idx = torch.randint(size, (BATCH,), generator=gen)
        return data["s"][idx], data["a"][idx], data["r"][idx], data["s2"][idx], data["term"][idx]

    cache = tempfile.mkdtemp(prefix="compile_whole_step_")
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = cache  # a cold compile, removed at the end
    import torch._inductor.codecache as codecache
    import torch._inductor.config as inductor_config

    # the C++ headers inductor precompiles live outside TORCHINDUCTOR_CACHE_DIR (in
    # ``$TMPDIR/torchinductor_$USER``): what this run adds there is removed at the end too
    headers = Path(codecache._HEADER_DIR)
    headers_before = set(headers.rglob("*")) if headers.exists() else None

    steps, compile_s = {}, {}
    probe_idx = torch.randint(size, (BATCH,), generator=gen)
    probe = tuple(data[k][probe_idx] for k in ("s", "a", "r", "s2", "term"))
    with torch.no_grad():  # the library's losses on the same batch, before anything steps
        core = agent.loss(td_batch(data, probe_idx))
    core_losses = [float(core["loss_actor"]), float(core["loss_value"])]
    try:
        reference = FunctionalStep(agent, compiled=False)
        ref_losses = [float(x) for x in reference(*probe)]
        _check_losses(ref_losses, core_losses, "functional step vs DDPGLoss")
        print(f"functional step: first losses {ref_losses} equal DDPGLoss's", flush=True)
        for name, cpp_wrapper in (("inductor", False), ("inductor_cpp_wrapper", True)):
            torch._dynamo.reset()
            inductor_config.cpp_wrapper = cpp_wrapper
            step = FunctionalStep(agent, compiled=True)
            t0 = time.perf_counter()
            got = [float(x) for x in step(*probe)]  # the first call compiles
            compile_s[name] = time.perf_counter() - t0
            _check_losses(got, ref_losses, f"{name} vs the eager form")
            steps[name] = step
            print(f"{name}: compiled in {compile_s[name]:.1f} s; first losses equal the eager form's", flush=True)
        steps["eager"] = FunctionalStep(agent, compiled=False)
        runners = {name: (lambda step=step: step(*rows())) for name, step in steps.items()}
        runners["lean"] = lambda: agent.update(td_batch(data, torch.randint(size, (BATCH,), generator=gen)))
        for runner in runners.values():  # warm-up
            for _ in range(20):
                runner()
        names = list(runners)
        ms: dict[str, list[float]] = {name: [] for name in names}
        for i in range(repeats):
            for name in names[i % len(names) :] + names[: i % len(names)]:
                t0 = time.perf_counter()
                for _ in range(n):
                    runners[name]()
                ms[name].append((time.perf_counter() - t0) / n * 1e3)
    finally:
        inductor_config.cpp_wrapper = False
        shutil.rmtree(cache, ignore_errors=True)
        _remove_new(headers, headers_before)

    def paired(a: str, b: str) -> float:
        return statistics.median(x / y for x, y in zip(ms[a], ms[b]))

    medians = {name: statistics.median(v) for name, v in ms.items()}
    ratios = {f"{name}/lean": paired(name, "lean") for name in names if name != "lean"}
    print(
        "ms per update: "
        + ", ".join(f"{k} {v:.2f}" for k, v in medians.items())
        + "; paired "
        + ", ".join(f"{k} {v:.2f}" for k, v in ratios.items()),
        flush=True,
    )
    payload = {
        "ratio": ratios["inductor/lean"],
        "ratio_definition": "ms per DDPG update of the functional step compiled by inductor (loss + backward one "
        "graph) / of the fast backend's lean update, median over repeats of the ratio within a repeat "
        "(> 1: the lean update is faster)",
        "paired_ratios": ratios,
        "ms_per_update": medians,
        "ms_per_update_per_repeat": ms,
        "compile_s": compile_s,
        "torch": torch.__version__,
        "nets": "the agent's own (functional_call): authors' two-stream critic (11 | 3 -> 200 + 200 -> 300 + "
        "LayerNorm -> 1), actor 11 -> 64 -> 64 -> 3",
        "losses_checked": {"DDPGLoss": core_losses, "functional_eager": ref_losses},
        "batch": BATCH,
        "updates_per_repeat": n,
        "repeats": repeats,
        "threads": 1,
    }
    path = write_result("compile_whole_step" + ("_quick" if args.quick else ""), payload)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
