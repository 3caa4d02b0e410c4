"""Status lines while `make` runs the study headless: which runs train or evaluate, how far they are and
how long is left, at least once a minute (papermill's --log-output passes a notebook's prints through)."""

from __future__ import annotations

import time
from concurrent.futures import Future, wait
from pathlib import Path

from hmg.config.train import TrainConfig
from hmg.io import read_jsonl
from hmg.learn.train import stopping_rule
from hmg.study import progress

EVERY_S = 30.0


def say(line: str, at_least_s: float = 0.0) -> None:
    """A status line, with the whole make's time left where a make runs this step (hmg.study.progress); the
    step in progress has at least `at_least_s` left (its training's earliest stops)."""
    make = progress.status(at_least_s)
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


def earliest_stop(cfg: TrainConfig, status: dict) -> int:
    """The first step at which an unfinished run can stop: its cap, or, under early stopping, the first
    validation that lies its rule's wait beyond its best (or beyond a first validation, for a run without one)."""
    rule = stopping_rule(cfg)
    best_step = status["best"][1] if status.get("best") else rule.interval
    return int(min(cfg.steps, rule.earliest_stop(best_step, status["step"])))


def _span(steps: list[float], jobs: int) -> float:
    """The steps that `jobs` processes take for runs of `steps`: shared out, but no less than the longest run."""
    return max(sum(steps) / max(jobs, 1), max(steps, default=0.0))


def training_line(configs: dict[Path, TrainConfig], jobs: int) -> tuple[str, float]:
    """One line: runs finished, running and queued, the time left at the running runs' pace (at least: every
    run to its earliest stop; at most: to its step cap), and each running run's step; with the least, in seconds."""
    status = {run: run_status(run) for run in configs}
    running = {run: s for run, s in status.items() if s["state"] == "running"}
    left = {run: s for run, s in status.items() if s["state"] != "finished"}
    queued = len(left) - len(running)
    line = f"training: {len(configs) - len(left)} of {len(configs)} runs done, {len(running)} running, {queued} queued"
    if not running:
        return line, 0.0
    pace = sum(s["s_per_step"] for s in running.values()) / len(running)
    least = pace * _span([earliest_stop(configs[r], s) - s["step"] for r, s in left.items()], jobs)
    most = pace * _span([configs[r].steps - s["step"] for r, s in left.items()], jobs)
    line += f", at least {_minutes(least)}, at most {_minutes(most)} left"
    for run, s in running.items():
        best = f", best val {s['best'][0]:.3g} at {s['best'][1]}" if s["best"] else ""
        line += f" | {run.name} step {s['step']}/{configs[run].steps}{best}"
    return line, least


def watch_training(futures: list[Future], configs: dict[Path, TrainConfig], jobs: int, every: float = EVERY_S) -> None:
    """Print `training_line` every `every` seconds until the futures are done."""
    pending = set(futures)
    while pending:
        _, pending = wait(pending, timeout=every)
        if pending:
            say(*training_line(configs, jobs))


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
