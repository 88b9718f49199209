"""``sweep.json``: a sweep's grid and the history of its invocations (a sweep run over days
may span commits), written as the sweep goes."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from torchrl_sc.lab.provenance import TIME_FORMAT, is_dirty
from torchrl_sc.lab.sweep.grid import SweepPlan

__all__ = ["record_ended", "record_started", "write_sweep_json"]


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def write_sweep_json(plan: SweepPlan) -> dict[str, Any]:
    """``sweep.json``: this invocation's grid, plus every invocation in ``history`` (a sweep
    run over days may span commits): its start ``time``, ``commit``, ``dirty`` flag and
    ``command``, the ``runs`` it started or resumed (:func:`record_started`) and when it
    ``ended`` (:func:`record_ended`; missing where the invocation was killed). The frames
    each run advanced over are in the run's ``sessions.json``
    (:func:`torchrl_sc.lab.provenance.session_ranges`), which the report matches to the
    invocation by run name and time. Returns this invocation's entry."""
    path = plan.sweep_dir / "sweep.json"
    meta = plan.to_json()
    try:
        history = list(json.loads(path.read_text()).get("history", []))
    except (OSError, ValueError, AttributeError, TypeError):
        history = []
    entry = {
        "time": time.strftime(TIME_FORMAT),
        "commit": meta["commit"],
        "dirty": is_dirty(meta["commit"]),
        "command": meta["command"],
        "runs": [],
    }
    _write_json(path, meta | {"history": [*history, entry]})
    return entry


def _update_invocation(plan: SweepPlan, entry: dict[str, Any]) -> None:
    """Write ``entry`` (this invocation's, changed) over its copy in ``sweep.json``'s history
    (the last one with its start time and commit); the rest of the file is kept."""
    path = plan.sweep_dir / "sweep.json"
    try:
        data = json.loads(path.read_text())
        history = list(data.get("history", []))
    except (OSError, ValueError, AttributeError, TypeError):
        return
    for i in range(len(history) - 1, -1, -1):
        h = history[i]
        if isinstance(h, dict) and (h.get("time"), h.get("commit")) == (entry["time"], entry["commit"]):
            history[i] = entry
            _write_json(path, data | {"history": history})
            return


def record_started(plan: SweepPlan, entry: dict[str, Any], name: str) -> None:
    if name not in entry["runs"]:
        entry["runs"].append(name)
        _update_invocation(plan, entry)


def record_ended(plan: SweepPlan, entry: dict[str, Any]) -> None:
    entry["ended"] = time.strftime(TIME_FORMAT)
    _update_invocation(plan, entry)
