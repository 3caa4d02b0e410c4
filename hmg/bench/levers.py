"""What buys the study's training steps per second without changing what it measures (`make bench`).

Short real runs of the scale's recipe on its Large set (MoCapAct-Large's settings, no snapshots, no early
stopping), each at one setting: the study's own; validating half or a quarter as often; on half the
validation windows; two torch threads for a run alone; two runs at once, one thread each (what
`study.jobs` does on two cores); and the network compiled (torch.compile: the same model and data, fused
kernels whose float rounding differs in the last bits), alone and two at once. Each row gives a run's wall
seconds per step over its last three quarters (so that compilation is not counted), validation included, and
the steps per second of the whole machine.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import pandas as pd

from hmg.io import read_jsonl, save_table
from hmg.learn.train import train
from hmg.study.study import MODELS, Study
from hmg.study.training import in_parallel


def _run(study: Study, out: str, steps: int, overrides: dict) -> dict:
    spec = MODELS["MoCapAct-Large"]
    cfg = study.train_config(spec, 0, steps=steps, patience=0, snapshot_from=0, **overrides)
    return train(cfg, out, study.paths, progress=False)


def settings(study: Study, compiled: bool = True) -> list[tuple[str, dict, int]]:
    """(what, TrainConfig overrides, runs at once) of each measurement (the compiled ones where `compiled`)."""
    base = study.params.train_config("scratch", data="large")
    return [
        ("the study's: validation every {} steps on {} windows, 1 thread".format(base.val_interval, base.val_windows),
         {}, 1),
        (f"validation every {2 * base.val_interval} steps", {"val_interval": 2 * base.val_interval}, 1),
        (f"validation every {4 * base.val_interval} steps", {"val_interval": 4 * base.val_interval}, 1),
        (f"validation on {base.val_windows // 2} windows", {"val_windows": base.val_windows // 2}, 1),
        ("2 threads, the run alone", {"threads": 2}, 1),
        ("2 runs at once, 1 thread each", {}, 2),
    ] + [
        ("compiled (torch.compile), 1 thread", {"compile": True}, 1),
        ("compiled, 2 runs at once, 1 thread each", {"compile": True}, 2),
    ] * compiled  # fmt: skip


def steady_seconds_per_step(run_dir: Path) -> float:
    """A run's wall seconds per step from its first logged step past a quarter of the run to its last."""
    lines = read_jsonl(run_dir / "log.jsonl")
    last = lines[-1]
    first = next(e for e in lines if e["step"] >= last["step"] // 4)
    return (last["wall_s"] - first["wall_s"]) / (last["step"] - first["step"])


def bench_levers(study: Study, steps: int = 200, compiled: bool = True) -> pd.DataFrame:
    """One row per setting: seconds per step of a run, and the machine's steps per second."""
    study.paths.require_data()
    rows = []
    with tempfile.TemporaryDirectory(prefix="hmg-levers-") as tmp:
        for i, (what, overrides, at_once) in enumerate(settings(study, compiled)):
            outs = [str(Path(tmp) / f"{i}-{k}") for k in range(at_once)]
            in_parallel(_run, [(study, out, steps, overrides) for out in outs], at_once, what, False)
            per_step = sum(steady_seconds_per_step(Path(out)) for out in outs) / at_once
            rows.append({"setting": what, "runs at once": at_once, "s per step": per_step,
                         "machine steps/s": at_once / per_step})  # fmt: skip
    table = pd.DataFrame(rows)
    table["vs the study's"] = table["machine steps/s"] / table["machine steps/s"][0]
    save_table(
        table,
        study.figures,
        "bench_levers",
        f"Training levers, scale `{study.scale}` (`make bench`): MoCapAct-Large's recipe for {steps} steps at each "
        "setting, the data and the network unchanged; `s per step` is a run's wall time per step over its last "
        "three quarters (compilation not counted), validation included. Run alone on an idle machine.",
    )
    return table
