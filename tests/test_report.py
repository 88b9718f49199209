"""``torchrl-sc report``: the pure statistics against hand computations, a synthetic sweep
whose answers are known, bad input, and an end-to-end report on a small sweep of real
``torchrl_sc.cli.train`` runs."""

from __future__ import annotations

import csv
import itertools
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rliable")
pytest.importorskip("matplotlib")

from torchrl_sc.lab.provenance import source_commit
from torchrl_sc.lab.report import report_command, stats, write_report
from torchrl_sc.lab.report.accounting import erl_flops, paper_flops, surrogate_counts
from torchrl_sc.lab.report.paper import TABLE6
from torchrl_sc.lab.report.runs import Run, find_runs, group_runs

# ----------------------------------------------------------------------------- statistics


def test_bootstrap_band_of_constant_curves_is_the_constant():
    curves = np.tile(np.array([3.0, -1.0, 2500.0]), (4, 1))
    mean, lo, hi = stats.bootstrap_band(curves, reps=500, seed=1)
    for a in (mean, lo, hi):
        np.testing.assert_array_equal(a, [3.0, -1.0, 2500.0])


def test_bootstrap_band_brackets_the_mean_and_keeps_nan_columns():
    rng = np.random.default_rng(0)
    curves = rng.normal(size=(5, 4))
    curves[2, 3] = np.nan
    mean, lo, hi = stats.bootstrap_band(curves, reps=500)
    assert np.all(lo[:3] <= mean[:3]) and np.all(mean[:3] <= hi[:3]) and np.all(lo[:3] < hi[:3])
    np.testing.assert_allclose(mean[:3], curves[:, :3].mean(0))
    assert np.isnan(mean[3]) and np.isnan(lo[3]) and np.isnan(hi[3])


def test_interpolate_never_extrapolates_past_the_last_frame():
    out = stats.interpolate([100, 200, 300], [1.0, np.nan, 5.0], [50, 100, 250, 300, 301])
    np.testing.assert_allclose(out, [np.nan, 1.0, 4.0, 5.0, np.nan])


def test_frames_to_target_on_a_hand_made_curve():
    # two seeds, both 10 per frame, logged at different frames; seed b stops at 250
    a = ([0, 100, 200, 300], [0.0, 1000.0, 2000.0, 3000.0])
    b = ([0, 150, 250], [0.0, 1500.0, 2500.0])
    assert stats.common_grid([a, b]).tolist() == [0, 100, 150, 200, 250]
    assert stats.mean_curve_reach([a, b], 1800.0) == (200.0, 250.0)  # first logged frame >= 1800
    assert stats.mean_curve_reach([a, b], 2600.0) == (None, 250.0)  # seed b never got there
    assert stats.first_reach(*a, 2500.0) == 300.0
    assert stats.first_reach([0, 10], [-20.0, -4.0], -5.0) == 10.0  # Reacher: negative target


def test_iqm_and_probability_of_improvement_match_their_definitions():
    from scipy.stats import trim_mean

    scores = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 100.0]
    iqm, lo, hi = stats.iqm_interval(scores, reps=300)
    assert iqm == pytest.approx(trim_mean(scores, 0.25)) and lo <= iqm <= hi
    assert stats.improvement_probability([3.0, 4.0], [1.0, 2.0], reps=300)[0] == 1.0
    assert stats.improvement_probability([1.0, 2.0], [1.0, 2.0], reps=300)[0] == 0.5  # ties count 1/2


def test_appendix_c_equations_with_table6_against_a_hand_computation():
    # Eq. 7: 3e6 * (11,136 + 128 * (2 * 11,136 + 3 * 249,800 + 499,600 + 22,272))
    per_update = 2 * 11_136 + 3 * 249_800 + 499_600 + 22_272
    assert per_update == 1_293_544
    f_erl = 3_000_000 * (11_136 + 128 * per_update)
    assert f_erl == 496_754_304_000_000
    f = paper_flops(TABLE6)
    assert f["F_ERL"] == f_erl
    assert f["eq8_surrogate"] == 390 * 10 * 50_000 * (11_136 + 249_800) == 50_882_520_000_000
    assert f["eq9_surrogate"] == 240 * 20 * 50_000 * (11_136 + 249_800) == 62_624_640_000_000
    assert f["F_eq8"] == f_erl + f["eq8_surrogate"] and f["F_eq9"] == f_erl + f["eq9_surrogate"]
    assert erl_flops(2, 1, b=1, A_f=1, C_f=0, A_b=0, C_b=0) == 4.0


def _progress(path: Path, rows: list[dict]) -> None:
    fields = ("generation", "frames", "pop_frames", "rl_frames", "updates", "real", "best_fitness", "best_q")
    fields += ("champion_return", "rl_return", "mu_return", "final_score")
    with open(path / "progress.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for i, r in enumerate(rows, 1):
            w.writerow({"generation": i, **r})


def test_surrogate_counts_follow_the_controls_definitions(tmp_path):
    """GC scores n individuals in its surrogate generations (Eq. 8's G_s n k), IC n_c in
    each preselected real generation (Eq. 9's G n_c k): the corrected labels."""
    cfg = {"env": "Hopper-v5", "pop_size": 10, "buffer_size": 10**6, "sc": {"k": 100, "alpha": 1.0}}
    rows = [
        {"frames": 50, "real": 1, "best_q": ""},  # cold: no surrogate
        {"frames": 500, "real": 0, "best_q": 1.0},  # GC surrogate generation, buffer 50 states
        {"frames": 500, "real": 1, "best_q": 1.0},  # real, scored for accuracy, buffer 500 -> k = 100
    ]
    _progress(tmp_path, rows)
    gc = surrogate_counts(Run(tmp_path, {**cfg, "algo": "serl-g"}))
    assert gc["sc_generations"] == 1 and gc["sc_individual_states"] == 10 * 50
    assert gc["accuracy_individual_states"] == 10 * 100
    rows[1]["real"] = 1
    _progress(tmp_path, rows)
    ic = surrogate_counts(Run(tmp_path, {**cfg, "algo": "serl-i"}))
    assert ic["sc_generations"] == 2 and ic["sc_individual_states"] == 20 * 50 + 20 * 100
    assert ic["accuracy_individual_states"] == 50 + 100  # the elite, scored apart


# ----------------------------------------------------------------------------- synthetic sweep


def _config(algo: str, seed: int, **extra) -> dict:
    cfg = {"algo": algo, "env": "Hopper-v5", "frames": 400_000, "seed": seed, "pop_size": 10, "batch_size": 128}
    cfg.update({"buffer_size": 10**6, "layer_norm": True, "critic": "authors", "log_dir": f"runs/{seed}"})
    cfg["sc"] = {"x": extra.pop("x", 0.6), "k": 50_000, "alpha": 1.0}
    return cfg | extra


def _fake_run(root: Path, name: str, cfg: dict, slope: float, last: int, *, finished: bool) -> None:
    """Champion test return = slope * frames, one generation per 10k frames up to ``last``."""
    d = root / name
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps(cfg))
    frames = list(range(10_000, last + 1, 10_000))
    scores = [slope * f for f in frames]
    rows = [
        {"frames": f, "updates": f, "real": 1, "best_q": "", "champion_return": s, "final_score": s}
        for f, s in zip(frames, scores)
    ]
    _progress(d, rows)
    (d / "scalars" / "time").mkdir(parents=True)
    (d / "scalars" / "time" / "total.csv").write_text(f"{last},{last / 100}\n")
    if finished:
        (d / "summary.json").write_text(json.dumps({"status": "completed", "final_score": scores[-1]}))
        (d / "timing.json").write_text(json.dumps({"wall_time_s": last / 100, "frames_per_s": 100.0}))
        with open(d / "progress.csv", "a") as f:
            f.write("999,12")  # a half-written last line, as from a run being written
    else:
        # a resumed run: the previous session's summary and timing stay until it ends again
        (d / "summary.json").write_text(json.dumps({"status": "interrupted", "final_score": 1.0}))
        (d / "timing.json").write_text(json.dumps({"wall_time_s": 1.0, "frames_per_s": 5.0}))
        with open(d / "progress.csv", "a") as f:  # cut inside its last field: every column there
            f.write(f"{last + 10_000},{last + 10_000},1,,{slope * (last + 10_000)},{str(slope * (last + 10_000))[:2]}")


def _synthetic_sweep(root: Path) -> Path:
    # ERL: 0.005 per frame to 400k (final 2000); SERL-I: 0.01 per frame (target 2500 at 250k)
    for seed in (0, 1):
        _fake_run(root / "erl", f"erl{seed}", _config("erl", seed), 0.005, 400_000, finished=True)
        _fake_run(root / "serl-i", f"serli{seed}", _config("serl-i", seed), 0.01, 400_000, finished=True)
    # SERL-G at two x: the x=0.2 group has an unfinished seed that stopped at 200k
    _fake_run(root, "g2a", _config("serl-g", 0, x=0.2), 0.02, 400_000, finished=True)
    _fake_run(root, "g2b", _config("serl-g", 1, x=0.2), 0.02, 200_000, finished=False)
    _fake_run(root, "g6", _config("serl-g", 0, x=0.6), 0.001, 400_000, finished=True)
    # a SERL-I seed that has just started: a config and progress.csv's header, nothing else
    (root / "serl-i" / "serli2").mkdir()
    (root / "serl-i" / "serli2" / "config.json").write_text(json.dumps(_config("serl-i", 2)))
    _progress(root / "serl-i" / "serli2", [])
    return root


@pytest.fixture
def synthetic_sweep(tmp_path) -> Path:
    return _synthetic_sweep(tmp_path / "sweep")


@pytest.fixture(scope="module")
def synthetic_report(tmp_path_factory) -> tuple[Path, str]:
    """The synthetic sweep and its report (written once for the tests that only read it)."""
    tmp = tmp_path_factory.mktemp("synthetic")
    root = _synthetic_sweep(tmp / "sweep")
    return root, write_report(root, tmp / "out", reps=200, points=20, commit="abc1234").read_text()


def _table_row(text: str, section: str, group: str) -> list[str]:
    body = text.split(section, 1)[1]
    for line in body.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0] == group:
            return cells
    raise AssertionError(f"no row {group!r} after {section!r}")


def test_synthetic_sweep_gives_the_known_frames_to_target(synthetic_report):
    synthetic_sweep, text = synthetic_report
    groups = group_runs(find_runs(synthetic_sweep))
    assert [(g.label, g.seeds) for g in groups] == [
        ("erl", [0, 1]),
        ("serl-g sc.x=0.2", [0, 1]),
        ("serl-g sc.x=0.6", [0]),
        ("serl-i", [0, 1, 2]),
    ]
    assert groups[1].runs[1].status == "interrupted" and groups[1].runs[1].frames == 200_000
    assert "- code commit(s): `abc1234` (given with `commit=`, not recorded by the runs)" in text
    assert "- sweep folder: `../sweep` (relative to this report)" in text  # no path of this machine
    section = "## Frames to reach the paper's target"
    # columns: group, n, running mean (seed-mean curve, per-seed mean, per seed), paper, raw
    # (seed-mean curve, per seed), per-seed mean on the Tracker's CSV; here running = raw
    serl_i = _table_row(text, section, "serl-i")
    assert serl_i[2] == "**0.250**" and serl_i[4] == "0.250, 0.250, n.r. (0)" and serl_i[5] == "0.786"
    assert serl_i[3] == "2 of 3 seeds reached it" and serl_i[6] == "**0.250**"
    erl = _table_row(text, section, "erl")
    assert erl[2] == "not reached by 0.400" and erl[5] == "2.519" and erl[3] == "0 of 2 seeds reached it"
    # the unfinished seed shortens its group's mean curve to 200k; 0.02 * 130k = 2600
    g2 = _table_row(text, section, "serl-g sc.x=0.2")
    assert g2[2] == "**0.130**" and g2[4] == "0.130, 0.130" and g2[3] == "0.130"
    # the Tracker's CSV has every 4th test: 40k, 80k, 120k, 160k (3200 >= 2500)
    assert g2[8] == "0.160"
    g6 = _table_row(text, section, "serl-g sc.x=0.6")
    assert g6[2] == "not reached by 0.400" and g6[4] == "n.r. (0.400)"
    # scores at 1/4 ... 4/4 of the 400k budget: the running mean at the last test by then
    budget = "## Score at fixed budgets"
    assert "| group | at 100k frames: mean [95% CI] | at 200k frames" in text
    assert _table_row(text, budget, "serl-i")[1:] == [
        f"{v:.1f} [{v:.1f}, {v:.1f}] (2 of 3 seeds got there)" for v in (1000.0, 2000.0, 3000.0, 4000.0)
    ]
    assert _table_row(text, budget, "serl-g sc.x=0.2")[3:] == [
        "6000.0 [6000.0, 6000.0] (1 of 2 seeds got there)",
        "8000.0 [8000.0, 8000.0] (1 of 2 seeds got there)",
    ]
    final = _table_row(text, "## Final scores", "serl-i")
    assert final[2] == "4000.0 ± 0.0" and final[3].startswith("4000.0 [4000.0, 4000.0]") and final[4].startswith("1.00")
    g2 = _table_row(text, "## Final scores", "serl-g sc.x=0.2")
    # the unfinished seed's score is its last complete row's, at the frames it reached
    assert g2[5] == "8000.0 (0.400 M), 4000.0 (0.200 M)" and "1 of 2 unfinished" in g2[-1]
    assert final[1] == "2 of 3"  # the new seed has no score yet
    assert _table_row(text, section, "serl-i")[1] == "2 of 3"  # nor a champion test in the mean curve
    assert _table_row(text, section, "erl")[1] == "2"
    # wall time: the scalars of the resumed run, not its previous session's timing.json
    wall = text.split("## Wall time", 1)[1].split("## FLOPs", 1)[0]
    times = [line for line in wall.splitlines() if "serl-g sc.x=0.2" in line]
    assert len(times) == 2 and all("| 100 |" in line for line in times), times


def _glance(text: str, env: str = "Hopper-v5") -> dict[str, dict[str, str]]:
    """The at-a-glance table of ``env``: {row name: {column name: cell}}."""
    body = text.split("## At a glance", 1)[1].split(f"### {env}", 1)[1].split("\n## ", 1)[0]
    lines = [
        [c.strip() for c in line.strip().strip("|").split("|")] for line in body.splitlines() if line.startswith("|")
    ]
    columns = lines[0][1:]
    return {row[0]: dict(zip(columns, row[1:])) for row in lines[2:]}


def test_the_glance_table_repeats_each_sections_numbers(synthetic_report):
    text = synthetic_report[1]
    glance = _glance(text)
    columns = ["ERL", "serl-g sc.x=0.2 (1 of 2 unfinished)", "serl-g sc.x=0.6", "SERL-I (1 of 3 unfinished)"]
    assert list(glance["the paper's Table 5, 6 runs (M)"]) == columns
    assert glance["seeds"] == dict(zip(columns, ["0, 1", "0, 1", "0", "0, 1, 2"]))  # the groups' sizes differ
    labels = ["erl", "serl-g sc.x=0.2", "serl-g sc.x=0.6", "serl-i"]
    reach, budget, final = "## Frames to reach", "## Score at fixed budgets", "## Final scores"
    for column, label in zip(columns, labels):
        r, b, f = (_table_row(text, s, label) for s in (reach, budget, final))
        assert glance["**frames to 2,500, running mean, seed-mean curve (M)**"][column] == r[2]
        assert glance["the paper's Table 5, 6 runs (M)"][column] == r[5]
        assert glance["second: frames to 2,500, raw champion test, seed-mean curve (M)"][column] == r[6].strip("*")
        scores = [glance[f"score at {k}k frames, mean [95% bootstrap CI]"][column] for k in (100, 200, 300, 400)]
        assert scores == b[1:]
        assert glance["final score (at 0.200-0.400 M), mean ± std"][column] == f[2]
        assert glance["P(improvement over ERL) [95% CI]"][column] == f[4]
    # the per-seed crossings, with their mean where every seed reached the target
    assert glance["frames to 2,500, running mean, per seed (M)"]["serl-g sc.x=0.2 (1 of 2 unfinished)"] == (
        "0.130, 0.130 (mean 0.130)"
    )
    assert glance["frames to 2,500, running mean, per seed (M)"][columns[3]] == "0.250, 0.250, n.r. (0)"
    # KS against the family's plain hybrid: plain groups only (the KS section's pair)
    ks = glance["Table 4 analogue: KS p-value of the areas under the curves, vs ERL"]
    # (a SERL-I seed without a test yet: no frames every run covers, no p-value, in both tables)
    assert ks[columns[3]] == _table_row(text, "## KS test", "serl-i vs erl")[5] == "n/a"
    assert ks["ERL"] == ks["serl-g sc.x=0.6"] == "-"
    # FLOPs per million frames: the runs' own counts, not the paper's
    flops = glance["FLOPs per million frames (Appendix C convention)"]
    assert all(re.fullmatch(r"\d+\.\d T", v) for v in flops.values()), flops


def test_each_family_is_compared_with_its_own_plain_hybrid(tmp_path):
    # finals: ERL 2000, SERL-I 4000, PDERL 8000, SPDERL-I 4000: SPDERL-I is above ERL and
    # below PDERL, so the probability tells which reference it was compared with
    root = tmp_path / "sweep"
    for seed in (0, 1):
        for algo, slope in (("erl", 0.005), ("serl-i", 0.01), ("pderl", 0.02), ("spderl-i", 0.01)):
            _fake_run(root, f"{algo}{seed}", _config(algo, seed), slope, 400_000, finished=True)
    text = write_report(root, tmp_path / "out", reps=100, points=20).read_text()
    assert "| P(improvement over ERL / PDERL) [95% CI] |" in text
    final = "## Final scores"
    assert _table_row(text, final, "serl-i")[4].startswith("1.00") and _table_row(text, final, "serl-i")[4].endswith(
        " vs ERL"
    )
    assert _table_row(text, final, "spderl-i")[4].startswith("0.00")  # vs PDERL, not ERL
    assert _table_row(text, final, "spderl-i")[4].endswith(" vs PDERL")
    assert _table_row(text, final, "erl")[4] == _table_row(text, final, "pderl")[4] == "—"  # references
    glance = _glance(text)
    ks = glance["Table 4 analogue: KS p-value of the areas under the curves, vs ERL / PDERL"]
    assert ks["SPDERL-I"] == "0.333 vs PDERL" and ks["SERL-I"] == "0.333 vs ERL" and ks["PDERL"] == "-"
    assert glance["P(improvement over ERL / PDERL) [95% CI]"]["SPDERL-I"] == _table_row(text, final, "spderl-i")[4]
    # the PDERL family alone: its own reference, named as such in the column and the figure
    for seed in (0, 1):
        for algo in ("erl", "serl-i"):
            shutil.rmtree(root / f"{algo}{seed}")
    text = write_report(root, tmp_path / "out2", reps=100, points=20).read_text()
    assert (
        "| P(improvement over PDERL) [95% CI] |" in text
        and "over ERL" not in text.split(final, 1)[1].split("## SC diagnostics", 1)[0]
    )
    assert _table_row(text, final, "spderl-i")[4] == "0.00 [0.00, 0.00]"  # one reference: not named per row
    # no reference in the sweep: nothing to compare with
    for seed in (0, 1):
        shutil.rmtree(root / f"pderl{seed}")
    text = write_report(root, tmp_path / "out3", reps=100, points=20).read_text()
    assert _table_row(text, final, "spderl-i")[4] == "—"


def test_the_header_names_the_runs_a_stopped_sweep_has_not_started(tmp_path):
    root = tmp_path / "sweep"
    _fake_run(root, "Hopper-v5__erl__0", _config("erl", 0), 0.005, 100_000, finished=True)
    _fake_run(root, "Hopper-v5__serl-i__0", _config("serl-i", 0), 0.01, 50_000, finished=False)
    (root / "Hopper-v5__erl__1").mkdir()  # started, killed before it wrote its config: not readable
    names = ["Hopper-v5__erl__0", "Hopper-v5__serl-i__0", "Hopper-v5__erl__1", "Hopper-v5__serl-i__1"]
    (root / "sweep.json").write_text(json.dumps({"runs": {n: {"options": []} for n in names}}))
    text = write_report(root, tmp_path / "out", reps=100, points=10).read_text()
    header = text.split("## Learning curves", 1)[0]
    assert "- runs: 2 in 2 groups; 1 finished, 1 unfinished" in header
    assert (
        "- not here: 2 of the 4 runs `sweep.json` lists have no readable run folder (not started yet, or left "
        "out of a snapshot while running): Hopper-v5__erl__1, Hopper-v5__serl-i__1"
    ) in header
    (root / "sweep.json").write_text(json.dumps({"runs": {n: {} for n in names[:2]}}))
    assert "not here" not in write_report(root, tmp_path / "out2", reps=100, points=10).read_text()


def test_every_panel_draws_each_seed_over_its_own_frames(tmp_path, monkeypatch):
    """A seed that ran further than the others stays visible: the mean stops at the common
    frames, the seed's faint line does not (SC and Fig. 8 panels as well as the curves)."""
    from matplotlib.figure import Figure

    from torchrl_sc.lab.report import figures
    from torchrl_sc.lab.report.analysis import band

    long, short = np.linspace(0, 900_000, 10), np.linspace(0, 300_000, 4)
    b = band([(long, np.full(10, 0.5)), (short, np.full(4, 0.25))], points=10, reps=100)
    drawn: list[Figure] = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: drawn.append(fig) or path)
    colour = figures.colours(["serl-g"])
    figures.sc_figure(tmp_path / "sc.png", "Hopper-v5", {"serl-g": b}, {"serl-g": b}, colour)
    rates = {"serl-g": {role: b for role in ("elite", "selected", "discarded")}}
    figures.rl_rates_figure(tmp_path / "rl.png", "Hopper-v5", rates, colour, returns={"serl-g": b})
    axes = [ax for fig in drawn for ax in fig.axes]
    assert len(axes) == 6
    for ax in axes:
        seeds = sorted(float(line.get_xdata()[-1]) for line in ax.get_lines() if line.get_alpha() == 0.25)
        (mean,) = [line for line in ax.get_lines() if line.get_label().startswith("serl-g (n=2")]
        assert seeds == [300, 900], ax.get_title()  # both seeds, each to its own last frame (in k)
        assert float(mean.get_xdata()[-1]) == pytest.approx(300)  # the mean: the common frames only
        assert ax.get_xlabel() == "frames (thousands)"


def test_an_option_older_runs_lack_does_not_split_their_group():
    """A sweep spanning commits: runs from before an option existed lack it in config.json.
    Without a default (resolved per env) they stay with the runs that have it (one group, ERL
    still the baseline) unless those disagree; with one, they count as having the default."""
    old = [Run(Path(f"o{s}"), _config("erl", s)) for s in (0, 1)]
    new = [Run(Path("n2"), _config("erl", 2, new_option=3))]
    (group,) = group_runs(old + new)
    assert group.seeds == [0, 1, 2] and group.baseline
    split = group_runs([*old, *new, Run(Path("n3"), _config("erl", 3, new_option=4))])
    assert [(g.label, g.seeds) for g in split] == [
        ("erl new_option=3", [2]),
        ("erl new_option=4", [3]),
        ("erl new_option=None", [0, 1]),
    ]
    # an option with a default: the runs without it ran with that, so only a run that
    # changed it stands apart
    assert "mutation_prob" not in old[0].config
    changed = Run(Path("m4"), _config("erl", 4, mutation_prob=0.5))
    same = Run(Path("m5"), _config("erl", 5, mutation_prob=0.9))  # Table 2's value, the default
    assert [(g.label, g.seeds) for g in group_runs([*old, changed, same])] == [
        ("erl mutation_prob=0.5", [4]),
        ("erl mutation_prob=0.9", [0, 1, 5]),
    ]


def test_a_run_without_env_sizes_is_left_out_of_the_flops_not_a_crash(synthetic_sweep, tmp_path, monkeypatch):
    """A running run that exported no model yet, whose env does not load where the report
    runs (a user's module:Env): its FLOPs are left out, with the reason, and the rest stands."""
    import torchrl_sc.envs.batched as batched

    def no_env(env_id):
        raise ValueError(f"env: cannot import {env_id!r}")

    monkeypatch.setattr(batched, "check_env_id", no_env)
    text = write_report(synthetic_sweep, tmp_path / "out", reps=200, points=20).read_text()
    flops = text.split("## FLOPs (Appendix C)", 1)[1]
    assert (
        "Left out (no exported model yet, and the env does not load here): erl0: env: cannot import 'Hopper-v5'"
        in flops
    )
    assert "No run of a DDPG-based family" in flops  # every synthetic run lacks an exported model


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([], "sweep_dir: give the sweep folder first"),
        (["reps=5"], "sweep_dir: give the sweep folder first"),
        (["{missing}"], "sweep_dir: '{missing}' is not a folder"),
        (["{empty}"], "sweep_dir: no run folder"),
        (["{sweep}", "colour=red"], "unknown option 'colour'"),
        (["{sweep}", "reps"], "expected key=value, got 'reps'"),
        (["{sweep}", "reps=ten"], "reps: must be an integer >= 100, got 'ten'"),
        (["{sweep}", "points=3"], "points: must be an integer >= 10, got 3"),
        (["{sweep}", "out={file}"], "out: '{file}' exists and is not a folder"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(synthetic_sweep, tmp_path, capsys, args, message):
    names = {"missing": str(tmp_path / "nope"), "empty": str(tmp_path / "empty"), "sweep": str(synthetic_sweep)}
    names["file"] = str(tmp_path / "a_file")
    (tmp_path / "empty").mkdir()
    (tmp_path / "a_file").write_text("x")
    before = sorted(p for p in tmp_path.rglob("*"))
    assert report_command([a.format(**names) for a in args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and message.format(**names) in err
    assert sorted(p for p in tmp_path.rglob("*")) == before


def test_without_rliable_the_report_names_the_extra(synthetic_sweep, tmp_path, monkeypatch, capsys):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "rliable" else real(name, *a))
    assert report_command([str(synthetic_sweep), f"out={tmp_path / 'out'}"]) == 2
    assert 'pip install -e ".[report]"' in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- end to end

# tiny real runs: 3 individuals, 1 episode each, few updates (seconds each on a loaded CPU)
TINY = [
    "env=Hopper-v5",
    "frames=700",
    "pop_size=3",
    "trials=1",
    "test_episodes=1",
    "buffer_size=2000",
    "batch_size=16",
    "learning_starts=100",
    "updates_per_frame=0.1",
    "progress_bar=false",
    "checkpoint_every=off",
    "sc.min_real_buffer=100",
    "sc.k=300",
]


@pytest.fixture(scope="module")
def real_sweep(tmp_path_factory) -> Path:
    from torchrl_sc import cli
    from torchrl_sc.configs.overrides import parse_overrides

    root = tmp_path_factory.mktemp("real_sweep")
    for algo, seeds in (("erl", (0, 1)), ("serl-g", (0, 1)), ("serl-i", (0,))):
        for seed in seeds:
            cli.train(parse_overrides([f"algo={algo}", f"seed={seed}", f"log_dir={root / algo}", *TINY]).validate())
    # a killed SERL-I seed: a finished run's copy without summary / timing, its last rows cut off
    src = next((root / "serl-i").iterdir())
    dst = root / "serl-i" / (src.name + "-killed")
    shutil.copytree(src, dst)
    (dst / "config.json").write_text(json.dumps(json.loads((dst / "config.json").read_text()) | {"seed": 1}))
    (dst / "summary.json").unlink()
    (dst / "timing.json").unlink()
    lines = (dst / "progress.csv").read_text().splitlines(keepends=True)
    (dst / "progress.csv").write_text("".join(lines[: max(2, len(lines) // 2)]))
    return root


def test_end_to_end_report_on_real_runs(real_sweep, tmp_path, capsys):
    out = tmp_path / "report"
    assert report_command([str(real_sweep), f"out={out}", "reps=200", "points=40", "commit=abc1234"]) == 0
    assert capsys.readouterr().out.startswith(f"report: {out / 'report.md'}")
    text = (out / "report.md").read_text()
    for section in (
        "## Learning curves",
        "## Frames to reach the paper's target (Table 5 analogue)",
        "## Score at fixed budgets",
        "## KS test on the areas under the learning curves (Table 4 analogue)",
        "## Final scores",
        "## SC diagnostics",
        "## Wall time and frames/s",
        "## FLOPs (Appendix C)",
        "the labels are swapped",
        "## Provenance: which code wrote which frames",
    ):
        assert section in text, section
    # the running mean the headline uses is over champion tests, not rows: in SERL-G's
    # surrogate generations there is no test, and no final_score either
    surrogate_rows = 0
    for run in sorted((real_sweep / "serl-g").iterdir()):
        with open(run / "progress.csv") as f:
            rows = list(csv.DictReader(f))
        tests = [float(r["champion_return"]) for r in rows if r["champion_return"]]
        surrogate_rows += len(rows) - len(tests)
        logged = [float(r["final_score"]) for r in rows if r["champion_return"]]
        assert [r["final_score"] for r in rows if not r["champion_return"]] == [""] * (len(rows) - len(tests))
        assert logged == pytest.approx([np.mean(tests[max(0, i - 9) : i + 1]) for i in range(len(tests))])
    assert surrogate_rows > 0
    # the tiny sweep's budget is 700 frames: budgets in plain frames, and Table 4's pairs
    assert "| group | at 175 frames: mean [95% CI] | at 350 frames" in text
    ks = {r[0]: r for r in (_table_row(text, "## KS test", p) for p in ("serl-i vs erl", "serl-g vs erl"))}
    assert ks["serl-i vs erl"][1] == "2 / 2" and ks["serl-g vs erl"][1] == "2 / 2"
    assert "- runs: 6 in 3 groups; 5 finished, 1 unfinished" in text
    # the runs recorded their commit (sessions.json): commit= is not needed, not used
    recorded = source_commit()
    if recorded is not None:
        assert f"- code commit(s): `{recorded}`\n" in text
        assert "abc1234" not in text
    else:  # an installed wheel: the runs recorded no commit, so commit= names it
        assert "- code commit(s): `abc1234` (given with `commit=`, not recorded by the runs)" in text
    assert "1 of 2 unfinished" in text and "not reached by" in text
    images = re.findall(r"!\[[^\]]*\]\((figures/[^)]+\.png)\)", text)
    assert len(images) == 5 and len(set(images)) == 5
    from matplotlib.image import imread

    for rel in images:
        img = imread(out / rel)
        assert img.shape[0] > 300 and img.shape[1] > 800, rel
        assert float(np.std(img[..., :3])) > 0.05, f"{rel} looks blank"  # drawn on, not a flat colour
    # Fig. 8's three rate panels, the RL actor's test return and its frame share: 21 in at 110 dpi
    assert imread(out / "figures/rl_rates_Hopper-v5.png").shape[1] > 2200
    # the RL actor's share of the training frames at the end, by hand from progress.csv
    row = _table_row(text, "RL actor by quarter", "erl")
    shares = []
    for run in sorted((real_sweep / "erl").iterdir()):
        with open(run / "progress.csv") as f:
            last = list(csv.DictReader(f))[-1]
        shares.append(float(last["rl_frames"]) / float(last["frames"]))
    assert row[-1].endswith(f"/ {100 * sum(shares) / len(shares):.1f}%") and 0 < sum(shares) < len(shares)
    # IC's kept candidates: the mean over its runs of each run's last-quarter mean, by hand
    per_run = []
    for run in sorted((real_sweep / "serl-i").iterdir()):
        with open(run / "scalars" / "sc" / "kept_candidates.csv") as f:
            values = [float(row[1]) for row in csv.reader(f)]
        per_run.append(sum(values[len(values) * 3 // 4 :]) / len(values[len(values) * 3 // 4 :]))
    sc_rows = {g: _table_row(text, "## SC diagnostics", g) for g in ("serl-g", "serl-i")}
    assert sc_rows["serl-i"][-1] == f"{sum(per_run) / len(per_run):.1f}" and sc_rows["serl-g"][-1] == "n/a"
    # the counted FLOPs of a real run: frames x A_f + updates x b (2 A_f + 3 C_f + C_b + A_b) + surrogate
    row = _table_row(text, "FLOPs these runs spent", "Hopper-v5")  # first row: erl
    assert row[1] == "erl" and row[9] == "0.000e+00" and not math.isnan(float(row[11]))


# ----------------------------------------------------------------------------- issue 23


def _curve_run(root: Path, name: str, cfg: dict, frames: list[int], champion: list, final: list) -> Path:
    """A finished run folder whose progress.csv logs ``champion`` / ``final`` (None: an
    empty cell, as in a surrogate generation) at ``frames``."""
    d = root / name
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps(cfg))
    blank = lambda v: "" if v is None else v
    rows = [
        {"frames": f, "updates": f, "real": int(c is not None), "champion_return": blank(c), "final_score": blank(s)}
        for f, c, s in zip(frames, champion, final)
    ]
    _progress(d, rows)
    (d / "summary.json").write_text(json.dumps({"status": "completed", "final_score": final[-1]}))
    return d


def test_the_headline_running_mean_is_over_tests_not_rows(tmp_path):
    """Tests every other row (surrogate generations between them): 10 tests of 1,000, then
    4,000s. The running mean of the last 10 tests is 1,000 + 300 (k - 10) at test k, so it
    first reaches 2,500 at test 15 (row 29, 29k frames); a window of 10 rows would cross at
    test 11 already. The raw test crosses at test 11 (21k); the authors' CSV (tests 4, 8,
    12, 16, ...) at test 16 (31k)."""
    tests = [1000.0] * 10 + [4000.0] * 20
    hand = [float(np.mean(tests[max(0, k - 9) : k + 1])) for k in range(len(tests))]
    assert hand[14] == 2500.0 and hand[13] < 2500.0
    frames, champion, final = [], [], []
    for k, (c, m) in enumerate(zip(tests, hand)):
        frames += [(2 * k + 1) * 1000, (2 * k + 2) * 1000]
        champion += [c, None]
        final += [m, None]
    root = tmp_path / "sweep"
    for seed in (0, 1):
        _curve_run(root, f"serl-g{seed}", _config("serl-g", seed), frames, champion, final)
    text = write_report(root, tmp_path / "out", reps=100, points=20).read_text()
    row = _table_row(text, "## Frames to reach the paper's target", "serl-g")
    assert row[2] == "**0.029**" and row[3] == "0.029" and row[4] == "0.029, 0.029"
    assert row[6] == "**0.021**" and row[8] == "0.031"
    assert "over the last 10 champion *tests*, not rows" in text


def test_scores_at_fixed_budgets_are_the_running_mean_at_the_last_test_by_then(tmp_path):
    """Budgets 1/4 ... 4/4 of a 3,000-frame sweep; two seeds; no interpolation between tests."""
    root = tmp_path / "sweep"
    frames = [500, 1000, 1500, 2000, 2500, 3000]
    _curve_run(root, "a", _config("erl", 0, frames=3000), frames, [1.0] * 6, [10.0, 20.0, None, 40.0, 50.0, 60.0])
    _curve_run(root, "b", _config("erl", 1, frames=3000), frames, [1.0] * 6, [30.0, 40.0, 50.0, 60.0, 70.0, 80.0])
    groups = group_runs(find_runs(root))
    from torchrl_sc.lab.report import analysis

    t = analysis.budget_scores(groups, "Hopper-v5", reps=500)
    assert t["budgets"] == [750, 1500, 2250, 3000]
    cells = t["rows"][0]["cells"]
    # at 750: a 10, b 30; at 1500: a 20 (its 1500 row has no test), b 50; at 2250: 40, 60
    assert [c["values"] for c in cells] == [[10.0, 30.0], [20.0, 50.0], [40.0, 60.0], [60.0, 80.0]]
    for c in cells:
        mean, lo, hi = (float(a[0]) for a in stats.bootstrap_band(np.array(c["values"])[:, None], reps=500))
        assert (c["mean"], c["low"], c["high"]) == (mean, lo, hi) == (np.mean(c["values"]), lo, hi)
        assert min(c["values"]) <= lo <= mean <= hi <= max(c["values"])


def test_ks_table_on_hand_made_curves_equals_scipys_test_on_the_areas(tmp_path):
    from scipy.stats import ks_2samp

    from torchrl_sc.lab.report import analysis

    root = tmp_path / "sweep"
    frames = [1000, 2000, 3000, 4000]
    curves = {
        "erl": [[0, 10, 20, 30], [0, 20, 20, 20], [5, 5, 5, 5]],
        "serl-g": [[0, 30, 60, 90], [0, 10, 20, 30], [10, 40, 40, 40]],
        "serl-i": [[50, 60, 70, 80], [40, 40, 40, 40], [0, 100, 100, 100]],
    }
    for algo, runs in curves.items():
        for seed, values in enumerate(runs):
            fs = frames if (algo, seed) != ("serl-i", 2) else [*frames, 5000]  # a longer seed
            vs = values if len(fs) == 4 else [*values, 1000]
            _curve_run(root, f"{algo}{seed}", _config(algo, seed), fs, vs, vs)

    def area(v):  # trapezoids over 1000-4000 frames, divided by the range
        return sum((a + b) / 2 * 1000 for a, b in itertools.pairwise(v)) / 3000

    rows = {
        (r["method"].algo, r["baseline"].algo): r for r in analysis.ks_table(group_runs(find_runs(root)), "Hopper-v5")
    }
    assert list(rows) == [("serl-i", "erl"), ("serl-g", "erl"), ("serl-i", "serl-g")]
    for (a, b), r in rows.items():
        assert (r["low"], r["high"]) == (1000.0, 4000.0)  # the longer seed does not extend it
        assert r["areas"] == [pytest.approx([area(v) for v in curves[a]]), pytest.approx([area(v) for v in curves[b]])]
        assert r["p"] == pytest.approx(ks_2samp([area(v) for v in curves[a]], [area(v) for v in curves[b]]).pvalue)
        assert r["min_p"] == pytest.approx(ks_2samp([0, 1, 2], [3, 4, 5]).pvalue)
    assert stats.ks_min_pvalue(3, 3) == pytest.approx(0.1)  # exact two-sided KS, n = m = 3
    text = write_report(root, tmp_path / "out", reps=100, points=20).read_text()
    assert f"{ks_2samp([0, 1, 2], [3, 4, 5]).pvalue:.3g} for 3 against 3" in text
    row = _table_row(text, "## KS test", "serl-i vs serl-g")
    assert row[5] == f"{rows[('serl-i', 'serl-g')]['p']:.3g}" and row[2] == "1000-4000"


def test_small_sweeps_get_their_own_frame_unit_and_a_far_target_squashes_nothing(tmp_path, monkeypatch):
    from matplotlib.figure import Figure

    from torchrl_sc.lab.report import figures
    from torchrl_sc.lab.report.analysis import band

    drawn: list[Figure] = []
    monkeypatch.setattr(figures, "_save", lambda fig, path: drawn.append(fig) or path)
    small = band([(np.array([0.0, 1500.0, 3000.0]), np.array([5.0, 20.0, 30.0]))] * 2, points=10, reps=100)
    colour = figures.colours(["erl"])
    figures.learning_curves(tmp_path / "c.png", "Hopper-v5", {"erl": small}, {"erl": small}, colour, target=2500.0)
    for ax in drawn[0].axes:
        assert ax.get_xlabel() == "frames" and ax.get_xlim()[1] < 3500
        assert ax.get_ylim()[1] < 100  # the 2,500 target did not stretch the range
        assert not [line for line in ax.get_lines() if line.get_label().startswith("paper's Table 5 target")]
    assert any("far above these curves" in t.get_text() for t in drawn[0].axes[0].texts)
    near = band([(np.array([0.0, 5e5, 1e6]), np.array([0.0, 2000.0, 2400.0]))] * 2, points=10, reps=100)
    figures.learning_curves(tmp_path / "d.png", "Hopper-v5", {"erl": near}, {"erl": near}, colour, target=2500.0)
    for ax in drawn[1].axes:
        assert ax.get_xlabel() == "frames (millions)"
        assert [line for line in ax.get_lines() if line.get_label() == "paper's Table 5 target (2500)"]


def test_report_help_is_help(capsys):
    from torchrl_sc.cli import main
    from torchrl_sc.lab.report.document import REPORT_OPTIONS

    for flag in ("--help", "-h"):
        assert main(["report", flag]) == 0
        out = capsys.readouterr().out
        assert out.startswith("usage: torchrl-sc report SWEEP_DIR") and "is not a folder" not in out
        assert all(f"{key}=" in out for key in REPORT_OPTIONS)
