"""How long the whole `make` has left: each step's time in the last make (`make_times.*` beside the figures,
written as each step ends), and a plan for the step in progress that the status lines read.

    python -m hmg progress start 03_models --scale default   # before a step: the plan, and one line
    python -m hmg progress done 03_models --scale default    # after it: its time into make_times

The steps are the data and the notebooks in their order. A step that a killed make left and a later make
resumes keeps the time it had spent up to its last status line. While a step runs, the time left is what the last
make's step took minus what this one has taken so far (not below zero; while it trains, no less than the time its
runs take to their earliest stops, for a step that trains where the last make reused), plus the last make's times of
the steps after it that have not run since it started: an estimate for `make figures` on the machine that made the
table.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pandas as pd

from hmg.config.checks import cores
from hmg.io import save_table, write_json
from hmg.paths import MAKE_STATE, ROOT

TABLE = "make_times"
PLAN = "HMG_MAKE_PLAN"  # the environment variable that names the plan of the step in progress


def steps() -> list[str]:
    """The data, then the notebooks in their order."""
    return ["data", *sorted(p.stem for p in (ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))]


def last_times(figures: Path) -> dict[str, float]:
    """Each step's seconds in the last make (none: an empty table)."""
    path = figures / f"{TABLE}.csv"
    if not path.exists():
        return {}
    table = pd.read_csv(path)
    return dict(zip(table.step, table.seconds))


def plan_path(notebooks: Path) -> Path:
    return notebooks / f"{MAKE_STATE}plan.json"


def alive_path(notebooks: Path) -> Path:
    """Touched by each status line of the step in progress: when a killed make last showed signs of life."""
    return notebooks / f"{MAKE_STATE}alive"


def _spent_before(step: str, notebooks: Path) -> float:
    """The seconds a killed make had spent in `step`, from its plan's start to its last status line (0: none)."""
    plan, alive = plan_path(notebooks), alive_path(notebooks)
    if not (plan.exists() and alive.exists()):
        return 0.0
    old = json.loads(plan.read_text())
    return max(alive.stat().st_mtime - old["started"], 0.0) if old.get("step") == step else 0.0


def start(step: str, figures: Path, notebooks: Path, order: list[str] | None = None) -> str:
    """Write the plan of `step`, starting now, among the make's steps `order` (default: steps()); one line
    with the estimate for the whole make."""
    order, times, now = order or steps(), last_times(figures), time.time()
    if step not in order:
        raise ValueError(f"step {step!r}: expected one of {', '.join(order)}")
    spent = _spent_before(step, notebooks)
    alive_path(notebooks).unlink(missing_ok=True)
    later = order[order.index(step) + 1 :]
    pending = [s for s in later if not _ran_since(notebooks / f"{s}.ipynb", now)]
    plan = {
        "step": step,
        "started": now - spent,
        "expected_s": times.get(step),
        "after_s": sum(times.get(s, 0.0) for s in pending),
        "unknown": [s for s in (step, *pending) if s not in times],
    }
    write_json(plan_path(notebooks), plan)
    return f"make: {step} starts; {remaining(plan, now)}"


def _ran_since(executed: Path, when: float) -> bool:
    return executed.exists() and executed.stat().st_mtime >= when


def remaining(plan: dict, now: float, at_least_s: float = 0.0) -> str:
    """The whole make's time left, in words; the step in progress has at least `at_least_s` left (its
    training's earliest stops), whatever the last make's step took."""
    if plan["expected_s"] is None and not plan["after_s"] and not at_least_s:
        return "no estimate for the whole make yet: no step has a time from an earlier make"
    own = max((plan["expected_s"] or 0.0) - (now - plan["started"]), 0.0)
    floored = at_least_s > own
    word = "at least" if plan["unknown"] or floored else "about"
    source = ("its training to the earliest stops, then " if floored else "") + "the last make's step times"
    line = f"the whole make {word} {(max(own, at_least_s) + plan['after_s']) / 60:.0f} min left ({source})"
    return line + (f"; no time yet for {', '.join(plan['unknown'])}" if plan["unknown"] else "")


def status(at_least_s: float = 0.0) -> str:
    """The make's time left for a status line, where a make runs this process's step (which has at least
    `at_least_s` left); else nothing."""
    path = os.environ.get(PLAN)
    if not path or not Path(path).exists():
        return ""
    alive_path(Path(path).parent).touch()
    return remaining(json.loads(Path(path).read_text()), time.time(), at_least_s)


def done(step: str, figures: Path, notebooks: Path) -> float:
    """Record the seconds of `step` (since its plan was written) in `make_times.*`."""
    plan = json.loads(plan_path(notebooks).read_text()) if plan_path(notebooks).exists() else {}
    if plan.get("step") != step:
        raise ValueError(f"{plan_path(notebooks)}: no plan for {step!r} (run `python -m hmg progress start {step}`)")
    seconds = time.time() - plan["started"]
    times = last_times(figures) | {step: seconds}
    table = pd.DataFrame(
        [{"step": s, "seconds": times[s], "minutes": times[s] / 60, "cores": cores()} for s in steps() if s in times]
    )
    save_table(
        table,
        figures,
        TABLE,
        "How long each step of the last `make` took (wall clock, on the machine of `cores`); the status lines "
        "estimate a make's time left from it.",
    )
    plan_path(notebooks).unlink()
    alive_path(notebooks).unlink(missing_ok=True)
    return seconds
