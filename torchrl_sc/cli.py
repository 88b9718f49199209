"""``torchrl-sc``: the command-line entry point.

``torchrl-sc train [key=value ...]`` validates every value, creates the run directory
``{log_dir}/{env}__{algo}__{seed}__{time}``, trains with a progress bar and ends with a
summary (also written to ``summary.json``). With no overrides it runs the embedded default:
a short ERL run on Hopper-v5.
"""

from __future__ import annotations

import difflib
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

from torchrl_sc.configs.overrides import parse_overrides
from torchrl_sc.configs.train import ALGOS, ConfigError, TrainConfig
from torchrl_sc.faults import TrainingFault, one_line

__all__ = ["error_exit", "main", "summarize", "train"]

USAGE = "usage: torchrl-sc train [key=value ...]   (torchrl-sc --help for every option)"

# ``torchrl-sc train`` with no options: a short demo that finishes in a few minutes on a
# 2-core CPU. Table 3 uses 5 trials per individual on Hopper; once the population stands up
# (1,000-step episodes) one generation is then ~50k frames, i.e. ~50k gradient updates. The
# demo evaluates each individual once; any option given switches to the plain defaults.
DEMO_JOB = ["algo=serl-i", "env=Hopper-v5", "frames=20000", "trials=1"]


def _help() -> str:
    lines = [
        "torchrl-sc: evolutionary RL with a Surrogate-assisted Controller, on TorchRL.",
        "",
        USAGE,
        "",
        "commands:",
        "  train      train one run; prints progress and a summary, writes logs to the run dir.",
        "             With no options it runs the demo job: " + " ".join(DEMO_JOB) + ";",
        "             with any option, unset options take the defaults below (Table 3 presets).",
        "",
        "algorithms (algo=...):",
        *[f"  {name:<9} {text}" for name, text in ALGOS.items()],
        "",
        "options (key=value, defaults shown; None = from the paper's Table 3 for the env",
        "  or the algorithm family's default, see each option):",
        *TrainConfig.help_lines(),
        "",
        "metrics: train/frames, train/generation, train/pop_frames, train/rl_frames,",
        "  train/updates, train/real, pop/best_fitness, pop/mean_fitness (real returns, real",
        "  generations only), sc/best_q, sc/mean_q (surrogate), eval/champion_return,",
        "  eval/final_score, eval/rl_return, eval/mu_return (CEM mean), rl/explore_return,",
        "  rl/{elite,selected,discarded}_rate, sc/* (S-variants), cem/actor_loss, time/*.",
        "",
        "example: torchrl-sc train algo=erl env=Hopper-v5 frames=100000 seed=1",
    ]
    return "\n".join(lines)


def _make_logger(cfg: TrainConfig, run_name: str) -> Any:
    if cfg.logger == "none":
        return None
    if cfg.logger == "csv":
        from torchrl.record.loggers.csv import CSVLogger

        return CSVLogger(exp_name=run_name, log_dir=cfg.log_dir)
    if cfg.logger == "tensorboard":
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name=run_name, log_dir=cfg.log_dir)
    from torchrl.record.loggers.wandb import WandbLogger

    return WandbLogger(exp_name=run_name, save_dir=os.path.join(cfg.log_dir, run_name), project="torchrl_sc")


def _run_dir(cfg: TrainConfig) -> tuple[str, Path]:
    """A new run folder name: an existing folder is never reused (a ``-2``, ``-3`` ... suffix)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    env = cfg.env.replace(":", "-").replace("/", "-")  # module:EnvId, namespace/EnvId
    base = f"{env}__{cfg.algo}__{cfg.seed}__{stamp}"
    name, k = base, 1
    while (Path(cfg.log_dir) / name).exists():
        k += 1
        name = f"{base}-{k}"
    return name, Path(cfg.log_dir) / name


def error_exit(err: BaseException) -> tuple[int, str] | None:
    """The exit code and the one-line message of an error that ends ``torchrl-sc``:
    bad input (:class:`~torchrl_sc.configs.options.ConfigError`, raised before anything
    is written) exits 2, a fault during training
    (:class:`~torchrl_sc.faults.TrainingFault`: an env failed, the RL agent diverged)
    exits 1; ``None`` for anything else (a bug: its traceback is kept).

    Examples:
        >>> error_exit(ConfigError("frames: must be an integer > 0, got -5"))
        (2, 'error: frames: must be an integer > 0, got -5')
        >>> error_exit(KeyError("x")) is None
        True
    """
    if isinstance(err, ConfigError):
        return 2, f"error: {one_line(err, 2000)}"
    if isinstance(err, TrainingFault):
        return 1, f"error: {one_line(err, 2000)}"
    return None


def summarize(trainer: Any, wall_time: float) -> dict[str, Any]:
    """The summary of a :class:`~torchrl_sc.trainers.hybrid.HybridTrainer`, at the end of
    its run or in the middle of it (what it has done so far)."""
    st = trainer.state
    hist = trainer.test_hook.history
    timings = {k: round(v, 3) for k, v in st.timings.items()}
    parts = sum(v for k, v in st.timings.items())
    return {
        "algo": trainer.config.algo,
        "env": trainer.config.env,
        "seed": trainer.config.seed,
        "frames": int(trainer.collected_frames),
        "pop_frames": trainer.log_hook.total_pop_frames,
        "rl_frames": trainer.log_hook.total_rl_frames,
        "test_frames": int(trainer.test_frames),
        "generations": st.generation,
        "updates": trainer.updates_done,
        # the headline: mean of the last champion tests (the authors' Tracker averages 10);
        # the maximum over tests is biased upwards and kept only for reference
        "final_score": trainer.test_hook.final_score,
        "final_score_window": min(trainer.test_hook.final_window, len(trainer.test_hook.champion_tests)),
        "champion_tests": len(trainer.test_hook.champion_tests),
        "max_test_return": trainer.test_hook.max_champion_return,
        "final_test_return": trainer.test_hook.champion_tests[-1] if trainer.test_hook.champion_tests else None,
        "final_rl_return": hist[-1].get("eval/rl_return") if hist else None,
        "final_mu_return": hist[-1].get("eval/mu_return") if hist else None,
        "wall_time_s": round(wall_time, 2),
        "frames_per_s": round(trainer.collected_frames / max(wall_time, 1e-9), 1),
        "time_s": timings,
        "time_share": {k: round(v / wall_time, 3) for k, v in st.timings.items()},
        "untimed_s": round(wall_time - parts, 3),
        "rl_selection": dict(st.rl_roles),
    }


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Validate ``cfg``, train, write ``config.json``/``summary.json``; return the summary."""
    cfg = cfg.validate().resolved()
    from torchrl_sc.trainers.build import make_trainer

    run_name, run_dir = _run_dir(cfg)
    try:
        run_dir.mkdir(parents=True)  # never exist_ok: a run folder is never overwritten
    except OSError as err:
        raise ConfigError(f"log_dir: cannot create the run folder {str(run_dir)!r}: {err.strerror or err}") from None
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    logger = _make_logger(cfg, run_name)
    trainer = make_trainer(cfg, logger=logger, run_dir=run_dir)
    t0 = time.perf_counter()

    def write_summary(status: str, error: str | None = None) -> dict[str, Any]:
        summary = {"status": status, **({"error": error} if error else {})}
        summary |= summarize(trainer, time.perf_counter() - t0)
        summary["run_dir"] = str(run_dir)
        summary["python"] = platform.python_version()
        (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary

    try:
        trainer.train()
    except TrainingFault as err:  # an env failed / the RL agent diverged: keep what was done
        write_summary(err.status, one_line(err, 2000))
        raise
    return write_summary("completed")


def _print_summary(summary: dict[str, Any]) -> None:
    def fmt(v: Any) -> str:
        return "n/a" if v is None else f"{v:.1f}"

    share = summary["time_share"]
    print(
        "\n".join(
            [
                f"== {summary['algo']} on {summary['env']}, seed {summary['seed']} ==",
                f"frames           {summary['frames']} (population {summary['pop_frames']}, RL {summary['rl_frames']}; test episodes {summary['test_frames']}, not counted)",
                f"generations      {summary['generations']}   gradient updates {summary['updates']}",
                f"final score      {fmt(summary['final_score'])} (mean of the last {summary['final_score_window']} champion tests)   "
                f"last test {fmt(summary['final_test_return'])}   RL actor {fmt(summary['final_rl_return'])}",
                f"time             {summary['wall_time_s']:.1f} s   {summary['frames_per_s']:.0f} frames/s   "
                + "  ".join(f"{k} {100 * v:.0f}%" for k, v in share.items()),
                f"logs             {summary['run_dir']}  (progress.csv, scalars/, summary.json)",
            ]
        )
    )


def job_overrides(options: list[str]) -> list[str]:
    """The overrides ``train`` runs with: the demo job when no option is given."""
    return list(options) if options else list(DEMO_JOB)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_help())
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    if command != "train":
        hint = " (did you mean 'train'?)" if difflib.get_close_matches(command, ["train"], n=1) else ""
        print(f"error: unknown command {command!r}{hint}; {USAGE}", file=sys.stderr)
        return 2
    if any(a in ("-h", "--help") for a in rest):
        print(_help())
        return 0
    if not rest:
        print("demo job: " + " ".join(DEMO_JOB) + "  (give any option for the paper presets)")
    rest = job_overrides(rest)
    try:
        cfg = parse_overrides(rest).validate()
        summary = train(cfg)
    except Exception as err:
        code_line = error_exit(err)
        if code_line is None:
            raise
        print(code_line[1], file=sys.stderr)
        return code_line[0]
    _print_summary(summary)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
