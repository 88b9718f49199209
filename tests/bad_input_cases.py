"""Every bad input of ``torchrl-sc train`` that docs/bad-input.md lists, and the code that
regenerates that table from what the CLI prints: ``python -m tests.bad_input_cases``
(from the repository root). ``tests/test_bad_input.py`` runs each case and checks the
table."""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from unittest import mock

DOC = Path(__file__).resolve().parent.parent / "docs" / "bad-input.md"

# (what is tried, the options); "{tmp}" is a fresh folder, shown as <tmp> in the table
CASES: list[tuple[str, list[str]]] = [
    ("negative frames", ["frames=-5"]),
    ("zero frames", ["frames=0"]),
    ("non-numeric frames", ["frames=abc"]),
    ("NaN frames", ["frames=nan"]),
    ("inf frames", ["frames=inf"]),
    ("fractional frames", ["frames=1.5"]),
    ("negative seed", ["seed=-1"]),
    ("population size 0", ["pop_size=0"]),
    ("population size 1", ["pop_size=1"]),
    ("non-numeric population size", ["pop_size=ten"]),
    ("elite fraction out of range", ["elite_fraction=1.5"]),
    ("NaN elite fraction", ["elite_fraction=nan"]),
    ("mutation probability > 1", ["mutation_prob=2"]),
    ("NaN discount", ["gamma=nan"]),
    ("inf discount", ["gamma=inf"]),
    ("zero discount", ["gamma=0"]),
    ("negative learning rate", ["actor_lr=-1"]),
    ("zero critic learning rate", ["critic_lr=0"]),
    ("zero tau", ["tau=0"]),
    ("zero batch size", ["batch_size=0"]),
    ("buffer smaller than a batch", ["buffer_size=10"]),
    ("zero trials", ["trials=0"]),
    ("zero sync period", ["sync_period=0"]),
    ("zero threads", ["threads=0"]),
    ("zero test episodes", ["test_episodes=0"]),
    ("zero eval period", ["eval_every=0"]),
    ("negative updates per frame", ["updates_per_frame=-1"]),
    ("negative learning starts", ["learning_starts=-1"]),
    ("non-boolean flag", ["layer_norm=maybe"]),
    ("non-boolean progress bar", ["progress_bar=2"]),
    ("backend neither fast nor core", ["backend=maybe"]),
    ("the old fast= option", ["fast=true"]),
    ("C kernels with the core backend", ["backend=core", "native_kernels=true"]),
    ("GC probability 1", ["sc.x=1.0"]),
    ("NaN GC probability", ["sc.x=nan"]),
    ("zero IC alpha", ["sc.alpha=0"]),
    ("IC alpha giving no candidate", ["sc.alpha=0.05"]),
    ("negative IC sigma", ["sc.sigma=-1"]),
    ("zero k", ["sc.k=0"]),
    ("huge k (larger than the buffer)", ["sc.k=1e9"]),
    ("k larger than a small buffer", ["buffer_size=1000", "sc.k=5000"]),
    ("SC warm-up threshold at the buffer's capacity", ["buffer_size=60000", "sc.min_real_buffer=60000"]),
    ("SC warm-up threshold above the buffer's capacity", ["buffer_size=60000", "sc.min_real_buffer=70000"]),
    ("unknown candidates", ["sc.candidates=worst"]),
    ("unknown perturbation", ["sc.perturb=some"]),
    ("unknown PDERL pairing", ["algo=pderl", "pderl.pairing=slot"]),
    ("negative warm-up", ["sc.min_real_buffer=-1"]),
    ("non-boolean elite protection", ["sc.elite_protection=2"]),
    ("PDERL memory of 1", ["algo=pderl", "pderl.memory=1"]),
    ("more CEM parents than individuals", ["algo=cemrl", "cem.parents=100"]),
    ("all CEM actors with gradients", ["algo=cemrl", "cem.grad_actors=10"]),
    ("zero TD3 policy delay", ["algo=td3", "td3.policy_delay=0"]),
    ("unknown critic", ["critic=wide"]),
    ("authors' critic on CEM-RL", ["algo=cemrl", "critic=authors"]),
    ("unknown logger", ["logger=xyz"]),
    ("unknown key", ["bogus=1"]),
    ("unknown key (typo)", ["fames=100"]),
    ("unknown nested key", ["sc.bogus=1"]),
    ("option without a value", ["frames"]),
    ("unknown algo", ["algo=ppo"]),
    ("algo typo", ["algo=serl"]),
    ("algo in capitals", ["algo=SERL-G"]),
    ("env-id typo", ["env=Hoper-v5"]),
    ("env-id typo (2)", ["env=Walker-v5"]),
    ("empty env id", ["env="]),
    ("discrete env", ["env=CartPole-v1"]),
    ("module:EnvId whose module is missing", ["env=no_such_module:MyEnv-v0"]),
    ("module:EnvId the module does not register", ["env=tests._custom_env:Nope-v0"]),
    ("empty log_dir", ["log_dir="]),
    ("log_dir that is a file", ["log_dir={tmp}/a_file"]),
    ("log_dir under a file", ["log_dir={tmp}/a_file/runs"]),
    ("log_dir not writable", ["log_dir={tmp}/read_only/runs"]),
    ("checkpoint period without a unit", ["checkpoint_every=5"]),
    ("zero checkpoint period", ["checkpoint_every=0min"]),
    ("fractional generation period", ["checkpoint_every=1.5gen"]),
    ("resume folder that does not exist", ["resume={tmp}/no_such_run"]),
    ("resume folder without a checkpoint", ["resume={tmp}/a_folder"]),
    ("resume with another option", ["resume={tmp}/a_run", "seed=3"]),
    ("resume with a smaller frames budget", ["resume={tmp}/a_run", "frames=10"]),
    ("resume of a truncated checkpoint", ["resume={tmp}/truncated_run"]),
    ("resume of a checkpoint without its checksums", ["resume={tmp}/unchecked_run"]),
    ("resume of a run without config.json", ["resume={tmp}/no_config_run"]),
    ("resume of a run whose config.json is corrupt", ["resume={tmp}/bad_config_run"]),
]


def _fake_run(tmp: Path, name: str, *, config: str | None = "{}") -> Path:
    """A run folder with a small but complete checkpoint and ``config`` as config.json."""
    import torch

    from torchrl_sc.checkpoint import DurableCheckpoint

    run = tmp / name
    DurableCheckpoint(net=torch.nn.Linear(2, 1)).save(run / "checkpoints" / "checkpoint-000000000100")
    if config is not None:
        (run / "config.json").write_text(config)
    return run


@contextlib.contextmanager
def prepared(tmp: Path) -> Iterator[None]:
    """The folder the cases use: ``a_file`` (a file), ``read_only/`` (a folder this
    process may not write to: denied through ``os.access`` too, since root may write
    anywhere)."""
    (tmp / "a_file").write_text("not a folder")
    (tmp / "a_folder").mkdir()
    _fake_run(tmp, "a_run")
    truncated = _fake_run(tmp, "truncated_run") / "checkpoints" / "checkpoint-000000000100"
    payload = max((p for p in truncated.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    payload.write_bytes(payload.read_bytes()[: payload.stat().st_size // 2])
    unchecked = _fake_run(tmp, "unchecked_run") / "checkpoints" / "checkpoint-000000000100"
    (unchecked / "checksums.json").unlink()
    _fake_run(tmp, "no_config_run", config=None)
    _fake_run(tmp, "bad_config_run", config="{not json")
    (tmp / "read_only").mkdir()
    (tmp / "read_only").chmod(0o500)
    real_access = os.access

    def access(path, mode, *args, **kwargs):
        if Path(path).resolve() == (tmp / "read_only").resolve() and mode & os.W_OK:
            return False
        return real_access(path, mode, *args, **kwargs)

    try:
        with mock.patch("os.access", access):
            yield
    finally:
        (tmp / "read_only").chmod(0o700)


def argv(options: list[str], tmp: Path) -> list[str]:
    """``train OPTIONS`` with ``{tmp}`` filled in and, unless given, ``log_dir={tmp}/runs``."""
    args = [o.replace("{tmp}", str(tmp)) for o in options]
    if not any(a.startswith(("log_dir=", "resume=")) for a in args):
        args.append(f"log_dir={tmp}/runs")
    return ["train", *args]


def snapshot(tmp: Path) -> list[str]:
    """Everything under ``tmp`` (to check that nothing was written)."""
    return sorted(str(p.relative_to(tmp)) for p in tmp.rglob("*"))


def run(options: list[str]) -> tuple[int, str]:
    """Run the CLI in-process on a fresh folder; (exit code, stderr with <tmp>)."""
    from torchrl_sc.cli import main

    with tempfile.TemporaryDirectory() as name:
        tmp = Path(name)
        err = io.StringIO()
        with prepared(tmp), contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = main(argv(options, tmp))
        return code, err.getvalue().strip().replace(str(tmp), "<tmp>")


def render(rows: list[tuple[str, list[str], str, int]]) -> str:
    """The markdown of docs/bad-input.md from (what, options, stderr line, exit code)."""

    def cell(text: str) -> str:
        return "`" + text.replace("|", "\\|") + "`"

    lines = [
        "# Bad input: what `torchrl-sc train` says",
        "",
        "Every value is checked before anything runs. Each input below gives one line on",
        "stderr naming the option and what it accepts, exit code 2, and writes nothing (no run",
        "folder, no file in `log_dir`). `<tmp>` is the folder the case ran in. Generated from",
        "what the CLI prints by `python -m tests.bad_input_cases`; `tests/test_bad_input.py`",
        "runs every row and checks that this table is current.",
        "",
        "Faults during a run are not in this table: an env that raises or returns a NaN",
        "reward stops the run with one line naming the env, the individual and the step,",
        'exit code 1 and `summary.json` with `"status": "failed"`; a NaN / inf RL loss raises',
        "`TrainingDivergedError` (`RL loss is NaN at update N: ...`; for CEM-RL's gradient actors,",
        "`CEM-RL actor loss is NaN at actor step N: gradient actor(s) [...]`, raised before they are",
        "written back into the population); a NaN / inf surrogate",
        "makes that generation real (`sc/fallback`); SIGINT / SIGTERM end the run after the",
        'current generation with a checkpoint, `"status": "interrupted"` and exit code 130 / 143',
        "(`docs/checkpoints.md`).",
        "",
        "| input tried | options | the one-line error | exit code |",
        "|---|---|---|---|",
    ]
    for what, options, line, code in rows:
        shown = " ".join(options).replace("{tmp}", "<tmp>")
        lines.append(f"| {what} | {cell(shown)} | {cell(line)} | {code} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    rows = []
    for what, options in CASES:
        code, line = run(options)
        rows.append((what, options, line, code))
    DOC.write_text(render(rows))
    print(f"wrote {DOC} ({len(rows)} rows)")


if __name__ == "__main__":
    main()
