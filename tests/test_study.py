"""The study's own entry points: the calibration sweep and the study parameters, as tiny real runs."""

import numpy as np
import pandas as pd
import pytest

from hmg.__main__ import main
from hmg.config import REGIMES, DataConfig, Params, StudyConfig, load_params
from hmg.paths import RunPaths
from hmg.study import ModelSpec, Study
from hmg.study.calibrate import last_third_gain
from hmg.study.report import Claims
from hmg.study.scaling import crossing


def test_calibration_sweep_trains_measures_and_tabulates(tiny_runs, capsys):
    paths, _ = tiny_runs
    assert main(["calibrate", "--scale", "smoke", "--runs", str(paths.root.parent), "--quiet"]) == 0
    figures = paths.root / "figures"
    table = (figures / "calibration.csv").read_text().splitlines()
    assert table[0].startswith("regime,data,share of the set,lr,dropout,steps,best val MSE")
    assert [row.split(",")[0] for row in table[1:]] == ["finetune"]
    assert (figures / "calibration.png").exists() and (figures / "calibration_budget.png").exists()
    for data in ("small", "large"):
        assert (paths.root / "calibration" / f"data{data}-regimescratch-steps20-val_interval1" / "record.json").exists()
    budget = pd.read_csv(figures / "calibration_budget.csv")
    assert list(budget.N) == [20] and list(budget["fine-tuning N/5"]) == [4] and list(budget.chosen) == [True]
    assert {"small: last-third gain", "large: last-third gain", "small: epochs", "study training (min, est.)"} <= set(
        budget.columns
    )
    caption = (figures / "calibration_budget.md").read_text()
    assert "params/smoke.yaml has train.budget = 60" in caption


def test_last_third_gain_reads_the_end_of_a_run():
    flat = [{"step": s, "val_mse": v} for s, v in ((10, 2.0), (20, 1.0), (30, 1.0))]
    falling = [{"step": s, "val_mse": v} for s, v in ((10, 2.0), (20, 1.0), (30, 0.5))]
    assert last_third_gain(flat, 30) == 0.0 and last_third_gain(falling, 30) == 0.5
    assert last_third_gain([*falling[:2], {"step": 30, "val_mse": 1.5}], 30) == 0.0  # worse at the end: no gain


def test_sizes_of_the_scaling_curve_are_nested_shares_of_small_or_large():
    study = StudyConfig(scaling_rollouts=(2, 4, 10, 40), finetune_rollouts=(1, 2, 4))
    s = Study(
        Params("default", study=study, data=DataConfig(small_rollouts=2, large_rollouts=20)), RunPaths.for_scale("x")
    )
    assert s.scaling_names("scratch") == ["Scratch-2", "MoCapAct-Small", "Scratch-10", "MoCapAct-Large"]
    assert s.scaling_names("finetune") == ["HMG-quarter", "HMG-half", "HMG"]
    assert s.models["Scratch-2"] == ModelSpec("scratch", "small", 0.5)
    assert s.models["Scratch-10"] == ModelSpec("scratch", "large", 0.25)
    assert [s.rollouts_of(s.models[n]) for n in s.scaling_names("scratch")] == [2, 4, 10, 40]
    with pytest.raises(ValueError, match="41 rollouts per snippet, expected 1 to Large's 40"):
        s.sized("scratch", 41)


def test_the_crossing_on_the_scratch_curve_interpolates_in_log_transitions():
    log_n, lengths = np.log([10.0, 100.0, 1000.0]), np.array([2.0, 4.0, 8.0])
    at, relation = crossing(log_n, lengths, 3.0)
    assert relation == "=" and np.exp(at) == pytest.approx(np.sqrt(1000.0))
    assert crossing(log_n, lengths, 4.0) == (pytest.approx(np.log(100.0)), "=")
    assert crossing(log_n, lengths, 9.0) == (log_n[-1], ">") and crossing(log_n, lengths, 1.0) == (log_n[0], "<")
    # a curve that dips: the first size that reaches the length
    assert np.exp(crossing(log_n, np.array([2.0, 6.0, 5.0]), 5.5)[0]) < 100.0


def test_the_budget_rule_sets_every_regimes_steps():
    params = load_params("smoke")
    assert params.budget == 60
    steps = {r: params.train_config(r, init="x" if r == "finetune" else None).steps for r in REGIMES}
    assert steps == {"pretrain": 60, "scratch": 60, "finetune": 12}
    assert load_params("paper").train_config("finetune", init="x").steps == 400_000


def test_seeds_per_model():
    s = Study(Params("smoke", study=StudyConfig(seeds=(0, 1, 2), ablation_seeds=(5,))), RunPaths.for_scale("smoke"))
    assert s.seeds_of("HMG") == (0, 1, 2) and s.seeds_of("MoCapAct-Small", [7]) == (7,)
    assert s.seeds_of("HMG-half") == s.seeds_of("Memoryless-Large") == (5,)
    for bad in (3, [], [0, -1], ["0"], [True]):
        with pytest.raises(ValueError, match="expected a list of training seeds"):
            s.seeds_of("HMG", bad)
    with pytest.raises(ValueError, match="model 'HMGG': expected one of HMG, MoCapAct-Large"):
        s.seeds_of("HMGG")


def test_a_data_efficiency_verdict_is_untestable_where_the_premise_does_not_hold():
    claims = Claims({})
    for claim, split, supported in (
        ("premise", "val", True),
        ("premise", "train", False),
        ("data_efficiency", "val", True),
        ("data_efficiency", "train", True),
        ("as_long_as_large", "train", True),
    ):
        claims.add(claim, "paper", split, "evidence", 1.0, 0.5, 0.01, supported)
    claims.add("fractions_between", "push", "all", "evidence", 1.0, 0.5, 0.01, False)
    claims.gate()
    verdicts = {(r["claim"], r["split"]): r["verdict"] for r in claims.rows}
    assert verdicts[("data_efficiency", "val")] == "supported"
    assert verdicts[("data_efficiency", "train")] == "untestable"  # its premise is not supported on train
    assert verdicts[("as_long_as_large", "train")] == "supported"  # not a data-efficiency claim
    assert verdicts[("fractions_between", "all")] == "untestable"  # no premise measured there
    assert "untestable: the premise is not supported here (supported otherwise)" in claims.rows[3]["evidence"]
    assert list(claims.table()["claim"]) == [
        "premise",
        "premise",
        "data_efficiency",
        "data_efficiency",
        "as_long_as_large",
        "fractions_between",
    ]
