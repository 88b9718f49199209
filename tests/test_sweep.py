"""``torchrl-sc sweep``: grid expansion and names, bad input refused before anything is
written, real sweeps of tiny Hopper-v5 runs (local processes and a local Ray instance),
re-runs that skip completed runs and resume interrupted ones, SIGTERM, the status table."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import torchrl_sc
from torchrl_sc.cli import main
from torchrl_sc.configs.checks import ConfigError
from torchrl_sc.lab.runfolder import hold_run_lock, run_lock_holder
from torchrl_sc.lab.sweep import parse_sweep_args, read_run, sweep_status
from torchrl_sc.lab.sweep.grid import check_run_folders, check_same_sweep

# tiny runs: a few generations of 3 actors, a checkpoint after every generation
TINY = [
    "env=Hopper-v5",
    "pop_size=3",
    "trials=1",
    "test_episodes=1",
    "buffer_size=600",
    "batch_size=64",
    "learning_starts=200",
    "sc.k=500",
    "sc.min_real_buffer=300",  # below buffer_size, or SC never warms up (refused)
    "updates_per_frame=0.25",
    "checkpoint_every=1gen",
    "eval_every=2",
]
ROOT = str(Path(torchrl_sc.__file__).resolve().parents[1])


def _files(folder: Path) -> dict[str, float]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


def _generations(run_dir: Path) -> list[int]:
    with open(run_dir / "progress.csv") as f:
        return [int(row["generation"]) for row in csv.DictReader(f)]


def _summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


# ----------------------------------------------------------------------------- the grid
def test_grid_expansion_and_names(tmp_path):
    plan = parse_sweep_args(
        ["algo=erl,serl-g", "env=Hopper-v5,Walker2d-v5", "sc.x=0.2,0.60", "seeds=2", f"sweep_dir={tmp_path / 's'}"]
    )
    names = [r.name for r in plan.runs]
    assert len(names) == len(set(names)) == 16
    assert names[:3] == ["Hopper-v5__erl__0__sc.x=0.2", "Hopper-v5__erl__0__sc.x=0.6", "Hopper-v5__erl__1__sc.x=0.2"]
    assert "Walker2d-v5__serl-g__1__sc.x=0.6" in names
    run = plan.runs[1]
    assert run.options == {"env": "Hopper-v5", "algo": "erl", "seed": "0", "sc.x": "0.6"}
    assert plan.configs[run.name]["sc"]["x"] == 0.6 and plan.configs[run.name]["seed"] == 0
    assert plan.budgets[run.name] == 20_000  # TrainConfig's default frames
    assert not (tmp_path / "s").exists()  # parsing writes nothing
    # explicit seeds, a single value is no axis (not in the name)
    plan = parse_sweep_args(["algo=erl", "seed=3,7", "sc.x=0.2", f"sweep_dir={tmp_path / 's'}"])
    assert [r.name for r in plan.runs] == ["Hopper-v5__erl__3", "Hopper-v5__erl__7"]
    # backend= is the training backend, an axis like any train option; runner= runs the runs
    plan = parse_sweep_args(["algo=erl", "backend=fast,core", "runner=local", f"sweep_dir={tmp_path / 's'}"])
    assert [r.name for r in plan.runs] == ["Hopper-v5__erl__0__backend=fast", "Hopper-v5__erl__0__backend=core"]
    assert [plan.configs[r.name]["backend"] for r in plan.runs] == ["fast", "core"] and plan.runner == "local"


def test_experiments_are_the_papers_grids(tmp_path, capsys):
    where = f"sweep_dir={tmp_path / 's'}"
    main_ = parse_sweep_args(["experiment=paper-main", where])
    assert len(main_.runs) == 6 * 3 * 6  # envs x algos x seeds (Section 5.3: 6 runs)
    assert main_.budgets["Ant-v5__erl__0"] == 6_000_000 and main_.budgets["Hopper-v5__serl-i__5"] == 3_000_000
    small = parse_sweep_args(["experiment=paper-main", "env=Hopper-v5", "frames=1000000", "seeds=3", where])
    assert [r.name for r in small.runs] == [
        f"Hopper-v5__{a}__{s}" for a in ("erl", "serl-g", "serl-i") for s in range(3)
    ]
    assert set(small.budgets.values()) == {1_000_000}
    sweep = parse_sweep_args(["experiment=alpha-sigma", "seeds=1", where])  # two blocks, alpha=1 sigma=0.01 once
    names = [r.name for r in sweep.runs]
    assert len(names) == 2 * (4 + 2)
    assert "Hopper-v5__serl-i__0__sc.alpha=1.0__sc.sigma=0.01" in names
    assert "Walker2d-v5__serl-i__0__sc.alpha=1.0__sc.sigma=0.02" in names
    ep = parse_sweep_args(["experiment=elite-protection", "seeds=1", where])
    assert {r.options["sc.elite_protection"] for r in ep.runs} == {"true", "false"}
    assert {r.options["algo"] for r in parse_sweep_args(["experiment=cemrl", "seeds=1", where]).runs} == {
        "cemrl",
        "scemrl-g",
        "scemrl-i",
    }
    ic = parse_sweep_args(["experiment=ic-candidates", "seeds=1", where])
    assert sorted((r.options["algo"], r.options["sc.candidates"]) for r in ic.runs) == [
        ("serl-i", "best"),
        ("serl-i", "rl"),
        ("spderl-i", "best"),
        ("spderl-i", "rl"),
    ]
    assert {ic.configs[r.name]["sc"]["candidates"] for r in ic.runs} == {"rl", "best"}
    assert set(ic.budgets.values()) == {3_000_000}
    k = parse_sweep_args(["experiment=k-sweep", "seeds=1", where])
    assert len(k.runs) == 2 * 2 * 4  # envs x algos x k
    assert sorted({int(r.options["sc.k"]) for r in k.runs}) == [5000, 10000, 25000, 50000]
    assert k.configs["Walker2d-v5__serl-i__0__sc.k=5000"]["sc"]["k"] == 5000
    x = parse_sweep_args(["experiment=x-sweep", "sc.x=0.2,0.8", "seeds=1", where])  # the command line wins
    assert sorted({r.options["sc.x"] for r in x.runs}) == ["0.2", "0.8"]
    assert main(["sweep", "experiment=list"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in out] == [
        "paper-main",
        "x-sweep",
        "alpha-sigma",
        "k-sweep",
        "elite-protection",
        "ic-candidates",
        "pderl",
        "cemrl",
    ]


@pytest.mark.parametrize(
    "args, message",
    [
        (["workers=0"], "workers: must be an integer >= 1, got '0'"),
        (["workers=1.5"], "workers: must be an integer >= 1"),
        (["runner=slurm"], "runner: must be local or ray, got 'slurm'"),
        (["seeds=0"], "seeds: must be an integer >= 1"),
        (["refresh=0"], "refresh: must be a number of seconds > 0"),
        (["retry_failed=maybe"], "retry_failed: must be true or false"),
        (["experiment=paper"], "experiment: must be one of paper-main"),
        (["address=ray://x:10001"], "address: only with runner=ray"),
        (["seeds=2", "seed=0,1"], "seeds: give seeds=N or seed=a,b,c, not both"),
        (["log_dir=elsewhere"], "log_dir: not a sweep option"),
        (["resume=somewhere"], "resume: not a sweep option"),
        (["algo=erl,"], "algo: empty value"),
        (["sc.x=0.2,0.20"], "sc.x: a value is listed twice"),
        (["algo=erl", "algo=ddpg"], "algo: given twice"),
        (["algo=erl,ppo"], "algo: must be one of"),
        (
            ["sc.x=0.2,1.5", "algo=serl-g"],
            "sc.x: must be a number in [0, 1), got 1.5 (run Hopper-v5__serl-g__0__sc.x=1.5)",
        ),
        (["frames=1000,-5"], "frames: must be an integer > 0, got -5"),
        (["seed=0,-1"], "seed: must be an integer >= 0, got -1"),
        (["env=Hopper-v5,Hoper-v5"], "env: unknown gymnasium id 'Hoper-v5'"),
        (["bogus=1,2"], "unknown option 'bogus'"),
        (["experiment=x-sweep", "sc.x=1"], "sc.x: must be a number in [0, 1), got 1.0"),
        (["status"], "status: give torchrl-sc sweep status SWEEP_DIR"),
    ],
)
def test_bad_input_is_refused_before_anything_is_written(tmp_path, capsys, args, message):
    target = tmp_path / "s"
    argv = args if args == ["status"] else [*args, f"sweep_dir={target}"]
    assert main(["sweep", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
    assert not target.exists()


def test_a_bare_sweep_prints_its_usage_and_starts_nothing(tmp_path, monkeypatch, capsys):
    # it used to start training the demo job's grid under ./sweeps/grid
    monkeypatch.chdir(tmp_path)
    assert main(["sweep"]) == 2
    out = capsys.readouterr().out
    assert out.startswith("usage: torchrl-sc sweep ") and "experiments (experiment=NAME" in out
    assert list(tmp_path.iterdir()) == []


def test_ray_missing_is_one_line(tmp_path, capsys, monkeypatch):
    import torch  # noqa: F401  (loaded: the options are checked in this process, where ray is patched out)

    monkeypatch.setitem(sys.modules, "ray", None)  # as if ray were not installed
    assert main(["sweep", "runner=ray", f"sweep_dir={tmp_path / 's'}"]) == 2
    err = capsys.readouterr().err
    assert "runner: ray needs the 'ray' package" in err and err.count("\n") == 1
    assert not (tmp_path / "s").exists()


# ----------------------------------------------------------------------------- local runs
SMALL = ["algo=erl,serl-g", "seeds=2", "frames=400", "workers=2", "refresh=2", *TINY]


@pytest.fixture(scope="module")
def finished_sweep(tmp_path_factory):
    """A 2 x 2 local sweep (erl, serl-g x seeds 0, 1), two runs at a time, run to the end:
    its folder, exit code and what it printed."""
    root = tmp_path_factory.mktemp("sweep")
    cwd = os.getcwd()
    os.chdir(root)  # MuJoCo's log, if any, lands here
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):
            rc = main(["sweep", f"sweep_dir={root / 's'}", *SMALL])
    finally:
        os.chdir(cwd)
    return root / "s", rc, printed.getvalue()


def test_local_sweep_runs_every_combination(finished_sweep):
    sweep_dir, rc, printed = finished_sweep
    assert rc == 0, printed
    # started seed by seed (both algorithms at seed 0 first), named and listed in grid order
    started = [line.split()[1] for line in printed.splitlines() if line.lstrip().startswith("fresh ")]
    assert started == ["Hopper-v5__erl__0", "Hopper-v5__serl-g__0", "Hopper-v5__erl__1", "Hopper-v5__serl-g__1"]
    assert list(json.loads((sweep_dir / "sweep.json").read_text())["runs"]) == [
        "Hopper-v5__erl__0",
        "Hopper-v5__erl__1",
        "Hopper-v5__serl-g__0",
        "Hopper-v5__serl-g__1",
    ]
    names = sorted(p.name for p in sweep_dir.iterdir() if p.is_dir())
    assert names == ["Hopper-v5__erl__0", "Hopper-v5__erl__1", "Hopper-v5__serl-g__0", "Hopper-v5__serl-g__1"]
    for name in names:
        run = sweep_dir / name
        summary = _summary(run)
        assert summary["status"] == "completed" and summary["frames"] >= 400, summary
        assert (summary["algo"], summary["seed"]) == (name.split("__")[1], int(name.split("__")[2]))
        gens = _generations(run)
        assert gens == list(range(1, len(gens) + 1)) and len(gens) == summary["generations"]
        assert "sweep: fresh" in (run / "train.log").read_text()
        config = json.loads((run / "config.json").read_text())
        assert config["log_dir"] == str(sweep_dir) and config["progress_bar"] is False
    meta = json.loads((sweep_dir / "sweep.json").read_text())
    assert sorted(meta["runs"]) == names
    assert meta["runs"]["Hopper-v5__serl-g__1"]["config"]["sc"]["k"] == 500
    assert meta["commit"] is None or len(meta["commit"].split("+")[0]) == 40
    assert meta["grid"][0]["algo"] == ["erl", "serl-g"]


def test_rerun_skips_completed_runs_and_refuses_another_grid(finished_sweep, capsys):
    sweep_dir, rc, _ = finished_sweep
    assert rc == 0
    runs = sorted(p for p in sweep_dir.iterdir() if p.is_dir())
    before = {p.name: _files(p) for p in runs}
    capsys.readouterr()
    assert main(["sweep", f"sweep_dir={sweep_dir}", *SMALL]) == 0
    assert len(json.loads((sweep_dir / "sweep.json").read_text())["history"]) == 2
    out = capsys.readouterr().out
    assert "4 runs; 4 completed (skipped), 0 to resume, 0 to start" in out
    assert {p.name: _files(p) for p in runs} == before  # not one file touched
    # another grid into the same folder: refused, nothing changes
    assert main(["sweep", f"sweep_dir={sweep_dir}", "algo=erl", "seeds=2", "frames=2000", *TINY]) == 2
    assert "holds run Hopper-v5__erl__0 with options" in capsys.readouterr().err
    assert main(["sweep", f"sweep_dir={sweep_dir}", "algo=erl", "seeds=1", "frames=400", *TINY]) == 2
    assert "is not in this grid" in capsys.readouterr().err
    # a grid that only adds runs is accepted
    check_same_sweep(parse_sweep_args([f"sweep_dir={sweep_dir}", *SMALL[:1], "seeds=3", *SMALL[2:]]))
    assert {p.name: _files(p) for p in runs} == before
    # a run folder whose config.json is another run's: refused before anything runs
    config_path = sweep_dir / "Hopper-v5__erl__0" / "config.json"
    text = config_path.read_text()
    plan = parse_sweep_args([f"sweep_dir={sweep_dir}", *SMALL])
    check_run_folders(plan)
    try:
        config_path.write_text(json.dumps(json.loads(text) | {"seed": 1}))  # seed 1's run moved into seed 0's folder
        with pytest.raises(ConfigError, match=r"holds a run with seed=1, this grid gives it seed=0"):
            check_run_folders(plan)
        assert main(["sweep", f"sweep_dir={sweep_dir}", *SMALL]) == 2
        assert "holds a run with seed=1" in capsys.readouterr().err
    finally:
        config_path.write_text(text)
    # the same options in another order are the same grid; device=auto matches the device
    # config.json records (the one it resolved to)
    check_same_sweep(parse_sweep_args([f"sweep_dir={sweep_dir}", *SMALL[:5], *reversed(TINY)]))
    check_run_folders(parse_sweep_args([f"sweep_dir={sweep_dir}", *SMALL, "device=auto"]))
    with pytest.raises(ConfigError, match=r"holds a run with threads=1, this grid gives it threads=2"):
        check_run_folders(parse_sweep_args([f"sweep_dir={sweep_dir}", *SMALL, "threads=2"]))


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the peak RSS in /proc")
def test_the_sweep_parent_never_imports_torch(finished_sweep, tmp_path):
    # the parent starts and watches its runs for the sweep's whole length: it held the
    # 750-900 MB of torch it imported only to check the options
    sweep_dir, rc, _ = finished_sweep
    assert rc == 0
    script = f"""
import contextlib, io, sys
from torchrl_sc.cli import main
with contextlib.redirect_stdout(io.StringIO()) as out:
    rc = main(["sweep", "sweep_dir={sweep_dir}", *{SMALL!r}])
peak_mb = int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0]) // 1024
heavy = [m for m in ("torch", "tensordict", "torchrl", "gymnasium", "mujoco") if m in sys.modules]
print(rc, heavy, peak_mb < 200, "4 completed (skipped)" in out.getvalue())
"""
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=300, check=False
    )
    assert done.stdout.splitlines()[-1:] == ["0 [] True True"], done.stdout + done.stderr[-2000:]


def test_status_view_reads_the_folders(finished_sweep, capsys):
    sweep_dir, rc, _ = finished_sweep
    assert rc == 0
    assert main(["sweep", "status", str(sweep_dir)]) == 0
    first = capsys.readouterr().out
    assert main(["sweep", "status", f"sweep_dir={sweep_dir}"]) == 0  # the sweep command's own spelling
    assert capsys.readouterr().out == first
    lines = first.splitlines()
    assert lines[0].split()[:2] == ["run", "status"] and lines[-1] == "4 runs: 4 completed"
    row = next(line for line in lines if line.startswith("Hopper-v5__serl-g__1 "))
    summary = _summary(sweep_dir / "Hopper-v5__serl-g__1")
    fields = row.split()
    assert fields[1] == "completed" and fields[2] == f"{summary['frames']:,}" and fields[4] == "400"
    assert float(fields[6]) == pytest.approx(summary["final_test_return"], abs=0.05)
    assert fields[-1] == "-"  # no ETA for a completed run


def test_report_on_the_sweep(finished_sweep, tmp_path, capsys):
    """``torchrl-sc sweep`` then ``torchrl-sc report``, end to end (the report is
    :mod:`torchrl_sc.lab.report`'s; here: that it reads a sweep folder as the sweep writes it)."""
    pytest.importorskip("matplotlib")
    pytest.importorskip("rliable")
    sweep_dir, rc, _ = finished_sweep
    assert rc == 0
    before = {p.name: _files(p) for p in sweep_dir.iterdir() if p.is_dir()}
    assert main(["report", str(sweep_dir), f"out={tmp_path / 'r'}"]) == 0
    text = (tmp_path / "r" / "report.md").read_text()
    assert "runs: 4 in 2 groups; 4 finished" in text
    assert "| Hopper-v5 | erl | 0, 1 | 400 |" in text and "| Hopper-v5 | serl-g | 0, 1 | 400 |" in text
    assert (tmp_path / "r" / "figures" / "curves_Hopper-v5.png").stat().st_size > 0
    assert {p.name: _files(p) for p in sweep_dir.iterdir() if p.is_dir()} == before  # read only


def test_status_of_unfinished_runs(tmp_path):
    run = tmp_path / "Hopper-v5__erl__0"
    (run / "scalars" / "time").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"frames": 10_000}))
    rows = ["generation,frames,champion_return", "1,1000,12.5", "2,2500,", "3,4000,40.0", "4,5000,"]
    (run / "progress.csv").write_text("\n".join(rows) + "\n")
    (run / "scalars" / "time" / "fps.csv").write_text("1000,20.0\n5000,50.0\n")
    p = read_run(run, 0, live=True)
    assert (p.status, p.frames, p.budget, p.champion, p.fps, p.eta_s) == ("running", 5000, 10_000, 40.0, 50.0, 100.0)
    old = time.time() - 3600
    os.utime(run / "progress.csv", (old, old))
    assert read_run(run, 0).status == "stopped"  # no process, no summary: started, not running
    assert read_run(tmp_path / "Hopper-v5__erl__1", 3000).status == "pending"
    (tmp_path / "sweep.json").write_text(
        json.dumps(
            {
                "runs": {
                    "Hopper-v5__erl__0": {"options": ["frames=10000"]},
                    "Hopper-v5__erl__1": {"options": ["frames=3000"]},
                }
            }
        )
    )
    lines = sweep_status(tmp_path)
    assert lines[1].split() == ["Hopper-v5__erl__0", "stopped", "5,000", "/", "10,000", "50%", "40.0", "50", "1m40s"]
    assert lines[2].split()[:6] == ["Hopper-v5__erl__1", "pending", "0", "/", "3,000", "0%"]
    with pytest.raises(ConfigError, match=r"has no sweep\.json"):
        sweep_status(tmp_path / "nothing")


def test_status_of_a_resumed_run_is_running_not_its_old_summary(tmp_path):
    # an interrupted run that a sweep resumed keeps its old summary.json until it ends again
    run = tmp_path / "Hopper-v5__erl__0"
    (run / "scalars" / "time").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"frames": 10_000}))
    (run / "progress.csv").write_text("generation,frames,champion_return\n1,1000,12.5\n")
    (run / "summary.json").write_text(json.dumps({"status": "interrupted", "frames": 1000}))
    (run / "timing.json").write_text(json.dumps({"frames_per_s": 7.0}))
    (run / "scalars" / "time" / "fps.csv").write_text("1000,20.0\n")
    hour_ago = time.time() - 3600
    for f in ("progress.csv", "summary.json"):
        os.utime(run / f, (hour_ago, hour_ago))
    assert read_run(run, 0).status == "interrupted"  # nothing since the summary
    (run / "train.log").write_text("== sweep: resume\n")  # the resumed process writes its log
    os.utime(run / "summary.json", (hour_ago - 10, hour_ago - 10))
    p = read_run(run, 0)
    assert (p.status, p.frames, p.fps) == ("running", 1000, 20.0)
    (run / "summary.json").write_text(json.dumps({"status": "completed", "frames": 10_000}))
    assert read_run(run, 0).status == "completed"  # a newer summary wins again


def test_status_reads_the_run_folders_lock_not_file_times(tmp_path):
    # an interrupted run whose train.log was written after its summary.json (the sweep's
    # last lines) read 'running', with an ETA: its lock file says no process trains it
    run = tmp_path / "Hopper-v5__erl__0"
    (run / "scalars" / "time").mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({"frames": 10_000}))
    (run / "progress.csv").write_text("generation,frames,champion_return\n1,1000,12.5\n")
    (run / "summary.json").write_text(json.dumps({"status": "interrupted", "frames": 1000}))
    (run / "scalars" / "time" / "fps.csv").write_text("1000,20.0\n")
    with hold_run_lock(run, "run_dir"):  # what train does: the lock file stays when it ends
        assert read_run(run, 0).status == "running"
    hour_ago = time.time() - 3600
    os.utime(run / "summary.json", (hour_ago, hour_ago))
    (run / "train.log").write_text("== sweep: interrupted\n")  # written after summary.json
    assert read_run(run, 0).status == "interrupted"
    (run / "summary.json").unlink()  # killed before it wrote one, its progress.csv fresh
    assert read_run(run, 0).status == "stopped"
    (tmp_path / "sweep.json").write_text(json.dumps({"runs": {run.name: {"options": ["frames=10000"]}}}))
    assert sweep_status(tmp_path)[-1] == "1 runs: 1 stopped"  # no 'sweep: ... frames left' line: none runs


def _sigterm_pending(pid: int) -> bool:
    """Whether SIGTERM waits, undelivered, for the (stopped) process ``pid`` (Linux /proc)."""
    status = Path(f"/proc/{pid}/status").read_text().splitlines()
    masks = [int(line.split()[1], 16) for line in status if line.startswith(("SigPnd:", "ShdPnd:"))]
    return any(mask & (1 << (signal.SIGTERM - 1)) for mask in masks)


@pytest.mark.slow  # five processes, ~40 s: the single-run signal tests (test_interrupts) stay in the default tier
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads a signal's pending bit in /proc")
def test_sigterm_stops_the_runs_and_the_next_sweep_resumes_them(tmp_path, monkeypatch, capsys):
    """SIGTERM to a sweep: both running children checkpoint and exit, the sweep exits 143
    with the command to resume; the same command then resumes those runs from their
    checkpoints (``config.json`` untouched, ``progress.csv`` continued without a repeated
    row) and starts the run that never began."""
    monkeypatch.chdir(tmp_path)
    sweep_dir = tmp_path / "s"
    args = [f"sweep_dir={sweep_dir}", "algo=erl", "seed=0,1,2", "frames=1000", "workers=2", "refresh=1", *TINY]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([ROOT, os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen(
        [sys.executable, "-m", "torchrl_sc.cli", "sweep", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    started = [sweep_dir / "Hopper-v5__erl__0", sweep_dir / "Hopper-v5__erl__1"]
    # Each child is frozen (SIGSTOP) as soon as it has its first checkpoint, and thawed only
    # once the sweep's SIGTERM is pending in it: on a fast machine a 1,000-frame run would
    # otherwise finish between "both have a checkpoint" and the signal reaching it.
    frozen: dict[Path, int] = {}
    deadline = time.monotonic() + 150
    while len(frozen) < len(started) and time.monotonic() < deadline and proc.poll() is None:
        for run in started:
            if run not in frozen and list((run / "checkpoints").glob("checkpoint-*")):
                pid = run_lock_holder(run)
                if pid and pid > 0:
                    os.kill(pid, signal.SIGSTOP)
                    frozen[run] = pid
        time.sleep(0.01)
    assert len(frozen) == len(started) and proc.poll() is None, proc.communicate()[0]
    proc.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 60
    while not all(_sigterm_pending(pid) for pid in frozen.values()) and time.monotonic() < deadline:
        time.sleep(0.05)
    for pid in frozen.values():
        os.kill(pid, signal.SIGCONT)
    out, _ = proc.communicate(timeout=150)
    assert proc.returncode == 143, out
    assert f"resume with: torchrl-sc sweep sweep_dir={sweep_dir} " in out
    before = {}
    for run in started:
        summary = _summary(run)
        assert summary["status"] == "interrupted" and summary["signal"] == "SIGTERM" and summary["frames"] < 1000
        before[run] = ((run / "config.json").stat().st_mtime_ns, _generations(run))
        assert before[run][1]
    assert not (sweep_dir / "Hopper-v5__erl__2").exists()  # never started

    assert main(["sweep", *[a.replace("workers=2", "workers=3") for a in args]]) == 0
    out = capsys.readouterr().out
    assert "2 to resume, 1 to start" in out
    assert "   resume Hopper-v5__erl__0" in out and "   resume Hopper-v5__erl__1" in out
    assert "    fresh Hopper-v5__erl__2" in out
    for name in ("Hopper-v5__erl__0", "Hopper-v5__erl__1", "Hopper-v5__erl__2"):
        summary = _summary(sweep_dir / name)
        assert summary["status"] == "completed" and summary["frames"] >= 1000
        gens = _generations(sweep_dir / name)
        assert gens == list(range(1, len(gens) + 1)) and len(gens) == summary["generations"]
    for run, (mtime, gens) in before.items():
        assert (run / "config.json").stat().st_mtime_ns == mtime  # resumed, not started again
        assert _generations(run)[: len(gens)] == gens
        assert "sweep: resume" in (run / "train.log").read_text()


# ----------------------------------------------------------------------------- Ray
@pytest.mark.slow  # starts a Ray instance, ~20-35 s
def test_ray_runner_on_a_local_instance(tmp_path, monkeypatch, capsys):
    ray = pytest.importorskip("ray")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([ROOT, os.environ.get("PYTHONPATH", "")]))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        sweep_dir = tmp_path / "s"
        rc = main(
            ["sweep", "runner=ray", f"sweep_dir={sweep_dir}", "algo=erl,serl-i", "frames=400", "refresh=2", *TINY]
        )
        assert ray.is_initialized()  # the sweep leaves the instance it was given running
    finally:
        ray.shutdown()
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "runner ray" in out
    for name in ("Hopper-v5__erl__0", "Hopper-v5__serl-i__0"):
        summary = _summary(sweep_dir / name)
        assert summary["status"] == "completed" and summary["algo"] == name.split("__")[1]
        assert "sweep: fresh" in (sweep_dir / name / "train.log").read_text()
    assert not (sweep_dir / ".stop").exists()


@pytest.mark.slow  # starts a Ray instance
def test_a_ray_task_gives_its_child_only_its_own_gpu(tmp_path, monkeypatch):
    """Two one-GPU tasks on a node of two (declared) GPUs: each child sees its own, also with
    RAY_EXPERIMENTAL_NOSET_CUDA_VISIBLE_DEVICES, which stops Ray from setting it (every child
    would then take cuda:0)."""
    ray = pytest.importorskip("ray")
    from torchrl_sc.lab.sweep.ray_tasks import ray_child

    monkeypatch.setenv("RAY_EXPERIMENTAL_NOSET_CUDA_VISIBLE_DEVICES", "1")
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1")  # what every worker would see unset
    ray.init(num_cpus=2, num_gpus=2, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1, num_gpus=1)(ray_child)
        code = "import os, time; time.sleep(2); print('visible', os.environ.get('CUDA_VISIBLE_DEVICES'))"
        logs = [tmp_path / f"{i}.log" for i in range(2)]
        refs = [task.remote(["python", "-c", code], str(log), str(tmp_path / ".stop"), {}) for log in logs]
        assert ray.get(refs, timeout=120) == [0, 0]
    finally:
        ray.shutdown()
    seen = sorted(log.read_text().split()[-1] for log in logs)
    assert seen == ["0", "1"], seen


# ----------------------------------------------------------------------------- torchrl-sc report
def test_report_is_imported_only_when_asked_for(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "torchrl_sc.lab.report", None)  # as if the package could not be imported
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: report: cannot import torchrl_sc.lab.report") and err.count("\n") == 1
    calls = []
    fake = type(sys)("torchrl_sc.lab.report")
    fake.report_command = lambda args: calls.append(args) or 0
    monkeypatch.setitem(sys.modules, "torchrl_sc.lab.report", fake)
    assert main(["report", str(tmp_path), "out=x"]) == 0 and calls == [[str(tmp_path), "out=x"]]


# ----------------------------------------------------------------------------- train run_dir=
def test_train_run_dir_never_reuses_a_run_folder(tmp_path, capsys):
    used = tmp_path / "used"
    used.mkdir()
    (used / "config.json").write_text("{}")
    assert main(["train", f"run_dir={used}", "frames=100"]) == 2
    err = capsys.readouterr().err
    assert "run_dir:" in err and "already holds a run; continue it with resume=" in err and err.count("\n") == 1
    assert sorted(p.name for p in used.iterdir()) == ["config.json"]
    (tmp_path / "file").write_text("x")
    assert main(["train", f"run_dir={tmp_path / 'file'}", "frames=100"]) == 2
    assert "run_dir: must be a folder" in capsys.readouterr().err
    assert main(["train", f"run_dir={tmp_path / 'a'}", f"run_dir={tmp_path / 'b'}"]) == 2
    assert "run_dir: give one" in capsys.readouterr().err
    assert main(["train", f"resume={used}", f"run_dir={tmp_path / 'b'}"]) == 2
    assert "resume: give resume=RUN_DIR alone" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


# ----------------------------------------------------------------------------- one process per run folder
def _hold_lock(run_dir: Path) -> subprocess.Popen:
    """Another process holding the run folder's lock, as a live ``train`` there does (an
    earlier sweep's child that outlived its driver)."""
    code = (
        "import sys\nfrom torchrl_sc.lab.runfolder import hold_run_lock\n"
        "with hold_run_lock(sys.argv[1], 'run_dir'):\n    print('held', flush=True)\n    sys.stdin.read()\n"
    )
    env = dict(os.environ, PYTHONPATH=ROOT)
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(run_dir)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_run_folder_is_trained_by_one_process_at_a_time(finished_sweep, tmp_path, capsys):
    from torchrl_sc.lab.runfolder import run_lock_holder

    sweep_dir = tmp_path / "s"
    fresh = sweep_dir / "Hopper-v5__erl__0"
    fresh.mkdir(parents=True)
    (fresh / "train.log").write_text("an earlier sweep's child, still running, writes here\n")
    done = tmp_path / "done"  # a run with checkpoints, to resume
    import shutil

    shutil.copytree(finished_sweep[0] / "Hopper-v5__erl__0", done)
    holders = {fresh: _hold_lock(fresh), done: _hold_lock(done)}
    try:
        assert run_lock_holder(fresh) == holders[fresh].pid
        # train by hand into either folder: refused in one line, nothing written
        before = _files(done)
        assert main(["train", f"resume={done}"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1
        assert f"resume: {str(done)!r} is being trained by another process (pid {holders[done].pid})" in err
        assert _files(done) == before
        assert main(["train", f"run_dir={fresh}", "frames=400", *TINY]) == 2
        assert f"run_dir: {str(fresh)!r} is being trained by another process" in capsys.readouterr().err
        # a sweep re-run leaves the folder alone (a fresh start would clear it) and says why
        assert main(["sweep", f"sweep_dir={sweep_dir}", "algo=erl", "frames=400", *TINY]) == 1
        out = capsys.readouterr().out
        assert "0 to start, 0 failed earlier, 1 in use by another process" in out
        assert f"Hopper-v5__erl__0: being trained by process {holders[fresh].pid}; not started here" in out
        assert sorted(p.name for p in fresh.iterdir()) == [".train.lock", "train.log"]
        # sweep status: running, from the lock alone, though its files are an hour old
        hour_ago = time.time() - 3600
        os.utime(fresh / "train.log", (hour_ago, hour_ago))
        assert read_run(fresh, 400).status == "running"
    finally:
        for proc in holders.values():
            proc.kill()  # as kill -9: the operating system drops the lock
            proc.wait()
    assert run_lock_holder(fresh) is None and run_lock_holder(done) is None
    assert read_run(fresh, 400).status == "pending"
    # a run folder of code older than the lock (no lock file) with logs written just now:
    # in use, not resumed a second time
    old_code = tmp_path / "s2" / "Hopper-v5__erl__0"
    old_code.mkdir(parents=True)
    (old_code / "config.json").write_text((done / "config.json").read_text())  # erl, seed 0, 400 frames
    (old_code / "progress.csv").write_text("generation,frames\n1,100\n")
    assert main(["sweep", f"sweep_dir={tmp_path / 's2'}", "algo=erl", "frames=400", *TINY]) == 1
    out = capsys.readouterr().out
    assert "Hopper-v5__erl__0: its logs were written in the last 10 min by code without a run-folder lock" in out
    assert sorted(p.name for p in old_code.iterdir()) == ["config.json", "progress.csv"]


def test_a_ray_sweep_checks_a_runs_device_where_it_runs(tmp_path):
    """The driver of a Ray sweep may have no GPU while its workers do: ``device=cuda`` is
    checked for its spelling there (the run checks it again on its worker) and reserves one
    GPU per task; ``auto`` reserves none, so Ray hides the GPUs and the run takes the CPU."""
    pytest.importorskip("ray")
    import torch

    from torchrl_sc.lab.sweep.ray_tasks import task_resources

    def plan(*options):
        return parse_sweep_args([f"sweep_dir={tmp_path / 's'}", "algo=erl", "frames=400", *TINY, *options])

    ray = plan("runner=ray", "device=cuda,auto", "threads=2")
    devices = {name: config["device"] for name, config in ray.configs.items()}
    assert devices == {"Hopper-v5__erl__0__device=cuda": "cuda", "Hopper-v5__erl__0__device=auto": "cpu"}
    resources = {name: task_resources(config) for name, config in ray.configs.items()}
    assert resources == {"Hopper-v5__erl__0__device=cuda": (2, 1), "Hopper-v5__erl__0__device=auto": (2, 0)}
    with pytest.raises(ConfigError, match=r"device: with runner=ray each run's task sees its one GPU only; use cuda"):
        plan("runner=ray", "device=cuda:1")
    with pytest.raises(ConfigError, match=r"device: must be cpu, cuda, cuda:N or auto, got 'gpu'"):
        plan("runner=ray", "device=gpu")
    if not torch.cuda.is_available():  # the local runner runs here, so here is where it is checked
        with pytest.raises(ConfigError, match=r"device: 'cuda' asked for, but CUDA is not available here"):
            plan("device=cuda")
    (local,) = plan("device=auto").configs.values()  # resolved on this machine
    assert local["device"] == ("cuda" if torch.cuda.is_available() else "cpu")


# ----------------------------------------------------------------------------- failures
def test_failed_runs_are_reported_not_retried(tmp_path):
    """A run whose ``summary.json`` says failed is reported with its log and not run again
    (the sweep exits 1 without starting anything); ``retry_failed=true`` would run it."""
    import io

    from torchrl_sc.lab.sweep.jobs import Job
    from torchrl_sc.lab.sweep.runner import _outcome, decide, run_sweep

    plan = parse_sweep_args([f"sweep_dir={tmp_path / 's'}", "algo=erl", "frames=400", *TINY])
    run = tmp_path / "s" / "Hopper-v5__erl__0"
    run.mkdir(parents=True)
    (run / "summary.json").write_text(json.dumps({"status": "failed", "error": "env: Hopper-v5 raised in step 3"}))
    out = io.StringIO()
    assert run_sweep(plan, out=out) == 1
    text = out.getvalue()
    assert (
        f"Hopper-v5__erl__0: failed earlier, not run again (retry_failed=true runs it); see {run / 'train.log'}" in text
    )
    assert "0 to resume, 0 to start, 1 failed earlier" in text
    assert sorted(p.name for p in run.iterdir()) == ["summary.json"]  # nothing started
    assert decide(run) == "failed" and decide(run, retry_failed=True) == "fresh"
    (run / "checkpoints" / "checkpoint-000000000100").mkdir(parents=True)
    assert decide(run, retry_failed=True) == "resume"
    # how an ended child is reported
    job = Job(plan.runs[0], run, "resume", [])
    (run / "train.log").write_text("...\nerror: resume: checkpoint-000000000100 is damaged\n")
    status, line = _outcome(job, 2)
    assert status == "died" and line == (
        f"Hopper-v5__erl__0: died (exit code 2: error: resume: checkpoint-000000000100 is damaged); see {run / 'train.log'}"
    )
    with open(run / "train.log", "a") as log:  # the next session's lines: the earlier error is not its
        log.write("== 2026-12-17 12:00:00 sweep: resume: ...\n")
    assert _outcome(job, -9)[1] == f"Hopper-v5__erl__0: died (killed by signal 9); see {run / 'train.log'}"
    assert _outcome(job, 1) == (
        "failed",
        f"Hopper-v5__erl__0: failed: env: Hopper-v5 raised in step 3 (log: {run / 'train.log'})",
    )
    (run / "summary.json").write_text(json.dumps({"status": "completed"}))
    assert _outcome(job, 0) == ("completed", None)
