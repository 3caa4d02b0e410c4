"""The whole make's time left: each step's time in the last make, and the plan of the step in progress."""

import json
import os
import time

import pandas as pd
import pytest

from hmg.study import progress
from hmg.study.watch import say


def test_a_step_records_its_time_and_the_next_make_counts_down_from_it(tmp_path, monkeypatch, capsys):
    figures, notebooks = tmp_path / "figures", tmp_path / "notebooks"
    notebooks.mkdir()
    line = progress.start("03_models", figures, notebooks)
    assert line == "make: 03_models starts; no estimate for the whole make yet: no step has a time from an earlier make"
    assert progress.done("03_models", figures, notebooks) >= 0
    assert list(pd.read_csv(figures / "make_times.csv").step) == ["03_models"]
    line = progress.start("02_pretrain", figures, notebooks)  # 03's time known, the others' not: a lower bound
    assert "the whole make at least 0 min left" in line and "no time yet for 02_pretrain, 04_dataset_size" in line
    # The last make's times: data 10 min, 03 60 min, 04 30 min, the others 5 min each.
    times = {"data": 600, "03_models": 3600, "04_dataset_size": 1800} | {
        s: 300 for s in progress.steps() if s.startswith(("01", "02", "05", "06", "07", "08"))
    }
    pd.DataFrame({"step": list(times), "seconds": list(times.values())}).to_csv(figures / "make_times.csv")
    (notebooks / "08_qualitative.ipynb").write_text("{}")  # executed before this make: it will run again
    progress.start("03_models", figures, notebooks)
    plan = json.loads(progress.plan_path(notebooks).read_text())
    assert (plan["expected_s"], plan["after_s"], plan["unknown"]) == (3600, 1800 + 4 * 300, [])
    monkeypatch.setenv(progress.PLAN, str(progress.plan_path(notebooks)))
    say("training: 1 of 5 runs done")
    assert "training: 1 of 5 runs done | the whole make about 110 min left" in capsys.readouterr().out
    say("training: 2 runs on Large", at_least_s=7200)  # training where the last make reused: its runs decide
    assert (
        "| the whole make at least 170 min left (its training to the earliest stops, then the last make's step times)"
        in capsys.readouterr().out
    )
    later = progress.remaining({**plan, "started": time.time() - 3000}, time.time())  # 50 min into its 60
    assert later.startswith("the whole make about 60 min left")
    overdue = progress.remaining({**plan, "started": time.time() - 5000}, time.time())  # longer than last time
    assert overdue.startswith("the whole make about 50 min left")
    monkeypatch.delenv(progress.PLAN)
    say("evaluation")
    assert "whole make" not in capsys.readouterr().out  # outside a make: the line alone
    without_history = [s for s in progress.steps() if s != "06_history"]  # a make without the extras
    progress.start("03_models", figures, notebooks, without_history)
    assert json.loads(progress.plan_path(notebooks).read_text())["after_s"] == 1800 + 3 * 300


def test_a_step_that_ran_since_the_plan_is_not_counted_and_unknown_steps_are_named(tmp_path):
    figures, notebooks = tmp_path / "figures", tmp_path / "notebooks"
    notebooks.mkdir()
    figures.mkdir()
    pd.DataFrame({"step": ["04_dataset_size", "05_durability"], "seconds": [600, 1200]}).to_csv(
        figures / "make_times.csv"
    )
    progress.start("04_dataset_size", figures, notebooks)
    plan = json.loads(progress.plan_path(notebooks).read_text())
    assert plan["expected_s"] == 600 and plan["after_s"] == 1200
    assert plan["unknown"] == ["06_history", "07_metrics", "08_qualitative"]
    with pytest.raises(ValueError, match="no plan for '05_durability'"):
        progress.done("05_durability", figures, notebooks)
    with pytest.raises(ValueError, match="step 'models': expected one of data, 01_data"):
        progress.start("models", figures, notebooks)


def test_a_step_resumed_after_a_kill_keeps_the_time_it_had_spent(tmp_path, monkeypatch):
    figures, notebooks = tmp_path / "figures", tmp_path / "notebooks"
    notebooks.mkdir()
    progress.start("03_models", figures, notebooks)
    plan = progress.plan_path(notebooks)
    # Killed 20 min in: its plan started 25 min ago, its last status line 5 min ago.
    started = time.time() - 1500
    plan.write_text(json.dumps({**json.loads(plan.read_text()), "started": started}))
    monkeypatch.setenv(progress.PLAN, str(plan))
    progress.status()
    alive = progress.alive_path(notebooks)
    os.utime(alive, (started + 1200, started + 1200))
    progress.start("03_models", figures, notebooks)  # the next make resumes it
    assert 1199 <= progress.done("03_models", figures, notebooks) < 1260
    assert not alive.exists() and not plan.exists()
    progress.start("04_dataset_size", figures, notebooks)  # a step started afresh counts from now
    assert progress.done("04_dataset_size", figures, notebooks) < 60
