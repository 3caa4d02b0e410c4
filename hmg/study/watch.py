"""Status lines while `make` runs the study headless: which runs train or evaluate, how far they are and
how long is left, at least once a minute (papermill's --log-output passes a notebook's prints through)."""

from __future__ import annotations

import time
from concurrent.futures import Future, wait
from pathlib import Path

from hmg.io import read_jsonl
from hmg.study import progress

EVERY_S = 30.0


def say(line: str) -> None:
    """A status line, with the whole make's time left where a make runs this step (hmg.study.progress)."""
    make = progress.status()
    print(f"[{time.strftime('%H:%M:%S')}] {line}" + (f" | {make}" if make else ""), flush=True)


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.0f} min" if seconds >= 60 else f"{seconds:.0f} s"


def run_status(run: Path) -> dict:
    """A training run's state from its files: finished, running (its step, pace and best) or queued."""
    if (run / "record.json").exists():
        return {"state": "finished"}
    lines = read_jsonl(run / "log.jsonl") if (run / "log.jsonl").exists() else []
    if not lines:
        return {"state": "queued", "step": 0}
    last, val = lines[-1], [e for e in lines if "val_mse" in e]
    best = min(val, key=lambda e: e["val_mse"]) if val else None
    return {
        "state": "running",
        "step": last["step"],
        "s_per_step": last["wall_s"] / max(last["step"], 1),
        "best": best and (best["val_mse"], best["step"]),
    }


def training_line(caps: dict[Path, int], jobs: int) -> str:
    """One line: runs finished, running and queued, the time left at most (every run to its step cap at
    the running runs' pace; early stopping ends runs sooner), and each running run's step."""
    status = {run: run_status(run) for run in caps}
    running = {run: s for run, s in status.items() if s["state"] == "running"}
    left_steps = sum(caps[run] - s["step"] for run, s in status.items() if s["state"] != "finished")
    queued = sum(s["state"] == "queued" for s in status.values())
    line = (
        f"training: {len(caps) - len(running) - queued} of {len(caps)} runs done, {len(running)} running, "
        f"{queued} queued"
    )
    if running:
        pace = sum(s["s_per_step"] for s in running.values()) / len(running)
        line += f", at most {_minutes(pace * left_steps / max(jobs, 1))} left"
    for run, s in running.items():
        best = f", best val {s['best'][0]:.3g} at {s['best'][1]}" if s["best"] else ""
        line += f" | {run.name} step {s['step']}/{caps[run]}{best}"
    return line


def watch_training(futures: list[Future], caps: dict[Path, int], jobs: int, every: float = EVERY_S) -> None:
    """Print `training_line` every `every` seconds until the futures are done."""
    pending = set(futures)
    while pending:
        _, pending = wait(pending, timeout=every)
        if pending:
            say(training_line(caps, jobs))


class EvaluationClock:
    """One line per evaluation record: which model and protocol, how many are left and the time left at
    the pace so far."""

    def __init__(self, total: int, what: str):
        self.total, self.what, self.done, self.start = total, what, 0, time.perf_counter()

    def next(self, label: str) -> None:
        elapsed = time.perf_counter() - self.start
        left = elapsed / self.done * (self.total - self.done) if self.done else None
        eta = f", about {_minutes(left)} left" if left is not None else ""
        say(f"{self.what}: {label} ({self.done + 1} of {self.total}{eta})")
        self.done += 1
