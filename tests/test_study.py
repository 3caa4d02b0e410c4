"""The study's own entry points: the calibration sweep and the study parameters, as tiny real runs."""

import json
import os
import re
import subprocess
import time
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from hmg.__main__ import main
from hmg.config import EXTRA_ANALYSES, REGIMES, DataConfig, Params, StudyConfig, load_params
from hmg.config.study import HISTORY_ARMS
from hmg.mocapact.dataset import read_split
from hmg.paths import ROOT, RunPaths
from hmg.study import MAIN, ModelSpec, Study, open_study
from hmg.study.calibrate import pretraining_seed
from hmg.study.claims import Claims
from hmg.study.history import history_names
from hmg.study.progress import steps as progress_steps
from hmg.study.scaling import crossing, protocols, scaling_names


def test_calibration_sweep_trains_measures_and_tabulates(tiny_runs, capsys):
    paths, _ = tiny_runs
    assert main(["calibrate", "--scale", "smoke", "--runs", str(paths.root.parent), "--quiet"]) == 0
    figures, runs = paths.root / "figures", paths.root / "calibration"
    table = pd.read_csv(figures / "calibration.csv")
    assert list(table.columns[:7]) == ["candidate", "seed", "regime", "data", "lr", "freeze", "head first"]
    assert (
        list(table.seed) == [100, 100, 101] + [100, 101] * 2
        and list(table.regime) == ["scratch"] * 3 + ["finetune"] * 4
    )
    behaviours = len(read_split(paths.dataset("large"), "train"))
    assert (table["training episodes"] == behaviours).all()  # 1 prompt per training behaviour, no validation one
    # Pretraining and the runs from scratch train on past their best under the watch rule; the fine-tuning
    # candidates as the study's runs do, seed 101 from the one pretraining run, 100 (calibration.pretrain_seeds).
    scratch = json.loads((runs / "datasmall-lr0.001-regimescratch-s100" / "config.json").read_text())["train"]
    assert (scratch["patience_share"], scratch["steps"]) == (1.0, 40)
    pretraining = json.loads((runs / "pretrain-s100" / "config.json").read_text())["train"]
    assert (pretraining["patience_share"], pretraining["steps"]) == (1.0, 30)  # calibration.pretrain_watch
    tuned = json.loads((runs / "datasmall-head_first10-regimefinetune-s101" / "config.json").read_text())["train"]
    assert (tuned["seed"], tuned["head_first"], tuned["patience_share"], tuned["steps"]) == (101, 10, 0.0, 80)
    assert (runs / "datasmall-head_first10-regimefinetune-s101" / tuned["init"]).resolve() == runs / "pretrain-s100"
    assert not (runs / "pretrain-s101").exists()
    candidates = pd.read_csv(figures / "calibration_candidates.csv")
    assert list(candidates.seeds) == [1, 1, 1, 2, 2] and candidates.chosen.sum() == 2
    tuned_rows = candidates[candidates.regime == "finetune"]
    assert candidates.chosen[tuned_rows["mean length over runs (s)"].idxmax()]  # the rule: the longest mean
    # The run from scratch at two rates: the one with the longer episodes among those within 3 % of the lowest
    # rate's best validation MSE.
    rates = candidates[candidates.rated].set_index("candidate")
    lowest = rates.loc["scratch on small (lr 0.001)"]
    fit = rates[rates["best val MSE (mean)"] <= 1.03 * lowest["best val MSE (mean)"]]
    assert list(rates.index[rates.chosen]) == [fit["mean length over runs (s)"].idxmax()]
    assert not rates.index.str.contains("steps 60").any()  # a point that sets more than its rate is no rate
    # The stopping rule is chosen on the curves the study follows: pretraining, the chosen rate's, the longer watch.
    stopping = pd.read_csv(figures / "calibration_stopping.csv")
    assert list(stopping.runs) == [3, 3, 3, 3] and stopping.chosen.sum() <= 1
    checked = stopping["checked (curve reaches 1.5 x stop)"] == stopping.runs
    assert (checked | ~stopping.chosen).all()  # a stop the curve does not cover is no check passed
    assert stopping.rule.str.contains("over the last third").sum() == 1
    assert stopping.rule.str.contains("trend predicts").sum() == 1
    per_run = pd.read_csv(figures / "calibration_stopping_runs.csv")
    assert len(per_run) == 16 and (per_run.dropna().stop <= 60).all()  # every curve, the rate passed over too
    assert (figures / "calibration.png").exists() and (figures / "calibration_stopping.png").exists()
    # A rerun reuses the finished runs and their saved episodes: nothing is trained or measured again.
    episodes = runs / "datasmall-head_first10-regimefinetune-s101" / "episodes-train-r0.npz"
    made = episodes.stat().st_mtime_ns
    assert main(["calibrate", "--scale", "smoke", "--runs", str(paths.root.parent), "--quiet"]) == 0
    assert episodes.stat().st_mtime_ns == made
    assert pd.read_csv(figures / "calibration.csv").equals(table)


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


def test_without_extras_the_study_is_the_papers_analyses():
    study = StudyConfig(scaling_rollouts=(2, 4, 10, 40), finetune_rollouts=(1, 2, 4), context_lengths=(1, 8, 32))
    data = DataConfig(small_rollouts=2, large_rollouts=20)
    full = Study(Params("default", study=study, data=data), RunPaths.for_scale("x"))
    paper = Study(Params("default", study=replace(study, extras=False), data=data), RunPaths.for_scale("x"))
    assert full.compared_models() == [*MAIN, "Memoryless-Large", "IDM-Large"]
    assert paper.compared_models() == list(MAIN)
    assert paper.scaling_names("scratch") == ["MoCapAct-Small", "MoCapAct-Large"]
    assert paper.scaling_names("finetune") == full.scaling_names("finetune") == ["HMG-quarter", "HMG-half", "HMG"]
    assert scaling_names(paper) == ["MoCapAct-Small", "MoCapAct-Large", "HMG-quarter", "HMG-half", "HMG"]
    assert history_names(paper) == [] and "Context-8" in history_names(full)
    full.require_extra("history", "06_history")
    with pytest.raises(ValueError, match=r"06_history: the history study.*beyond the paper's.*`make extras-history`"):
        paper.require_extra("history", "06_history")


def test_each_analysis_beyond_the_papers_is_an_opt_in_of_its_own(tmp_path):
    study = StudyConfig(
        scaling_rollouts=(2, 4, 10, 40), finetune_rollouts=(1, 2, 4), context_lengths=(1, 8, 32), context_cuts=(4,),
        reduced_observations="no_activation", history_dropout=0.5,
    )  # fmt: skip
    data = DataConfig(small_rollouts=2, large_rollouts=20)
    with_extras = lambda *names: Study(  # noqa: E731
        Params("default", study=replace(study, extras=names), data=data), RunPaths.for_scale("x")
    )
    rival = with_extras("rival")
    assert rival.compared_models() == [*MAIN, "IDM-Large"] and history_names(rival) == []
    assert scaling_names(rival)[-1] == "IDM-Large" and "Scratch-10" not in scaling_names(rival)
    assert "Scratch-10" in scaling_names(with_extras("scaling")) and "IDM-Large" not in scaling_names(with_extras())
    # The history study alone: the memoryless GPT and the cuts, not the arms; an arm brings the study with it.
    history = with_extras("history")
    assert history.compared_models() == [*MAIN, "Memoryless-Large"]
    assert history_names(history) == ["MoCapAct-Large", "Memoryless-Large"] and history.config.context_cuts == (4,)
    dropout = with_extras("history_dropout")
    assert dropout.config.extras == ("history", "history_dropout")
    assert history_names(dropout) == ["MoCapAct-Large", "Memoryless-Large", "History-dropout-Large"]
    assert "Context-8" in history_names(with_extras("contexts")) and "Context-8" not in history.models
    assert history_names(with_extras("reduced_observations"))[2:] == [
        f"{n}-no_activation" for n in ("MoCapAct-Large", "Memoryless-Large", "HMG")
    ]
    assert replace(study, extras=True).extras == replace(study, extras=tuple(EXTRA_ANALYSES)).extras
    with pytest.raises(ValueError, match="extras: .'rivel',., expected true, false or distinct names of history"):
        replace(study, extras=("rivel",))
    with pytest.raises(ValueError, match="analysis 'rivel': expected one of history"):
        study.includes("rivel")
    # The notebooks' parameter: True, False, None or names.
    assert open_study("smoke", tmp_path / "runs", ["scaling", "rival"]).config.extras == ("rival", "scaling")
    with pytest.raises(ValueError, match=r"extras: 'rival', expected True \(every analysis beyond the paper's\)"):
        open_study("smoke", tmp_path / "runs", "rival")
    with pytest.raises(ValueError, match="extras: .'rivel',., expected"):
        open_study("smoke", tmp_path / "runs", ["rivel"])
    # The Makefile's names (EXTRAS, make extras-NAME) are these.
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^EXTRA_NAMES\s*:= (.*)$", makefile, re.M).group(1).split() == list(EXTRA_ANALYSES)
    # ... and the names that bring notebook 06 with them are the history study and its arms.
    assert re.search(r"^HISTORY\s*:= (.*)$", makefile, re.M).group(1).split() == ["history", *HISTORY_ARMS]


def _make_plan(*args: str) -> list[str]:
    """The notebooks that `make` would run (-n: without running them; -o: the environment taken as built)."""
    plan = subprocess.run(
        ["make", "-n", "-o", ".venv/.installed", *args], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout
    return sorted(re.findall(r"papermill .*?notebooks/(\d\d_\w+)\.ipynb", plan))


@pytest.mark.parametrize(
    ("extras", "runs_06"),
    [("scaling", False), ("rival,scaling", False), ("history", True), ("contexts", True), ("all", True)],
)
def test_make_runs_notebook_06_only_with_the_history_study(extras, runs_06):
    expected = [n for n in progress_steps()[1:] if runs_06 or n != "06_history"]
    assert _make_plan("-B", "figures", "SCALE=smoke", f"EXTRAS={extras}") == expected  # -B: from scratch


def test_a_change_of_extras_reruns_the_notebooks_from_03_on(tmp_path):
    # A finished make with EXTRAS=scaling: its data, stamp and executed notebooks, each newer than what it needs.
    t = time.time() + 1000  # after every source file
    order = ["data/.done", ".extras-scaling", *(f"notebooks/{n}.ipynb" for n in progress_steps()[1:])]
    for i, name in enumerate(order):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).touch()
        os.utime(tmp_path / name, (t + i, t + i))
    make = ["figures", "SCALE=smoke", f"RUNS={tmp_path}"]
    assert _make_plan(*make, "EXTRAS=scaling") == []
    # Another EXTRAS: not the data, the pretraining or the filmstrips of HMG and MoCapAct-Large.
    assert _make_plan(*make, "EXTRAS=history") == ["03_models", "04_dataset_size", "05_durability", "06_history",
                                                   "07_metrics"]  # fmt: skip
    assert _make_plan(*make, "EXTRAS=scaling,rival") == ["03_models", "04_dataset_size", "05_durability", "07_metrics"]
    # New data: every notebook of the make.
    os.utime(tmp_path / "data/.done", (t + 100, t + 100))
    assert _make_plan(*make, "EXTRAS=scaling") == [n for n in progress_steps()[1:] if n != "06_history"]


def test_the_scaling_curve_takes_the_stress_protocol_only_where_the_scale_asks():
    def curve_protocols(**study):
        s = Study(
            Params("default", study=StudyConfig(pushes=(10.0,), long_seconds=6.0, **study)), RunPaths.for_scale("x")
        )
        return list(protocols(s))

    assert curve_protocols() == ["paper", "push", "noise"]
    assert curve_protocols(scaling_stress=False) == ["paper"]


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
    assert steps == {"pretrain": 60, "scratch": 60, "finetune": 80}  # fine-tuning is on Small: small_data's cap
    assert params.train_config("scratch", data="small").steps == 80 and params.train_config("scratch").patience == 2
    assert load_params("paper").train_config("finetune", init="x").steps == 400_000  # the paper's rule, N/5
    assert load_params("paper").train_config("scratch", data="small").steps == 2_000_000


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


def test_shares_below_one_rollout_per_snippet_keep_every_kth_snippet_nested():
    from hmg.mocapact.dataset import SnippetInfo, kept_episodes

    snippets = [SnippetInfo(f"s{i}", 0, 100, 1, (90, 80)) for i in range(8)]
    whole, half, quarter, eighth = (kept_episodes(snippets, f) for f in (1.0, 0.5, 0.25, 0.125))
    assert whole == [[0, 1]] * 8 and half == [[0]] * 8
    assert quarter == [[0], [], [0], [], [0], [], [0], []]
    assert eighth == [[0], [], [], [], [0], [], [], []]
    pairs = lambda kept: {(i, e) for i, k in enumerate(kept) for e in k}  # noqa: E731
    assert pairs(eighth) < pairs(quarter) < pairs(half) < pairs(whole)


def test_seeds_of_each_side_and_the_pretraining_each_fine_tuning_seed_starts_from():
    config = StudyConfig(seeds=(0, 1, 2, 3, 4), large_seeds=(0, 1, 2), pretrain_seeds=(0, 1), ablation_seeds=(0, 1))
    s = Study(Params("smoke", study=config), RunPaths.for_scale("smoke"))
    assert s.seeds_of("HMG") == s.seeds_of("MoCapAct-Small") == (0, 1, 2, 3, 4)
    assert s.seeds_of("MoCapAct-Large") == (0, 1, 2) and s.seeds_of("HMG-half") == (0, 1)
    assert [s.pretraining_of(seed) for seed in range(5)] == [0, 1, 0, 1, 0]
    assert s.pretraining_seeds(["MoCapAct-Small"]) == () and s.pretraining_seeds(["HMG"]) == (0, 1)
    init = s.train_config(s.models["HMG"], 3).init
    assert init.endswith("pretrain-large-s1")


def test_quicker_reads_the_first_step_where_hmg_reaches_smalls_best():
    from hmg.study.curves import grid, quicker

    ones = np.ones(40)
    lengths = {
        ("MoCapAct-Small", seed, step): m * ones for seed in (0, 1) for step, m in ((25, 2.0), (50, 4.0), (100, 5.0))
    }
    lengths |= {("HMG", seed, step): m * ones for seed in (0, 1) for step, m in ((25, 3.0), (50, 6.0))}
    race = quicker(lengths, pretraining_steps=1000)
    assert (race["target_s"], race["small_steps"], race["hmg_steps"]) == (5.0, 100, 50)
    assert race["share_quicker"] == {"fine-tuning": 1.0, "with pretraining": 0.0}
    assert race["share_later"] == {"fine-tuning": 0.0, "with pretraining": 1.0}
    # a seed that stopped early keeps its last (best) model on the pooled curve
    lengths[("MoCapAct-Small", 1, 200)] = 9.0 * ones
    steps, curve = grid(lengths, "MoCapAct-Small")
    assert steps == [25, 50, 100, 200] and np.concatenate(curve[200]).mean() == 7.0
    assert quicker(lengths, 0)["hmg_steps"] is None  # HMG never reaches 7 s


def test_small_beyond_5s_is_decided_by_the_median_and_its_interval():
    from hmg.study.verdicts import small_beyond_5s

    def verdict(lengths_s):
        claims = Claims({})
        records = {("MoCapAct-Small", s, "val"): [{"length": v / 0.03} for v in lengths_s] for s in (0, 1)}
        small_beyond_5s(claims, records, 15.0)
        return claims.rows[0]["verdict"]

    assert verdict([2.0, 3.0, 4.0, 4.5] * 10) == "supported"
    assert verdict([6.0, 8.0, 9.0, 12.0] * 10) == "contradicted"
    assert verdict([4.9, 5.1] * 20) == "not supported"


def test_the_status_line_names_each_running_run_its_step_and_the_time_left(tmp_path, capsys):
    from concurrent.futures import ThreadPoolExecutor

    from hmg.config import TrainConfig
    from hmg.io import write_json
    from hmg.study.watch import training_line, watch_training

    done, running, queued, waiting = (tmp_path / n for n in ("done", "running", "queued", "waiting"))
    for d in (done, running, queued, waiting):
        d.mkdir()
    write_json(done / "record.json", {"steps": 100})

    def log(run, *entries):
        (run / "log.jsonl").write_text("".join(json.dumps(e) + "\n" for e in entries))

    log(running, {"step": 100, "wall_s": 10.0, "val_mse": 0.5}, {"step": 200, "wall_s": 20.0})
    rule = TrainConfig(steps=1000, val_interval=100, patience=4)  # a best at 100 waits 400 steps: a stop at 500
    configs = {done: rule, running: rule, queued: rule}
    line, least = training_line(configs, jobs=2)
    # At 0.1 s a step: at least 300 + 500 steps on 2 jobs, but no less than the queued run's 500; at most 800 + 1000.
    assert line.startswith("training: 1 of 3 runs done, 1 running, 1 queued, at least 50 s, at most 2 min left")
    assert least == pytest.approx(50.0)
    assert "running step 200/1000, best val 0.5 at 100" in line
    # A run past its best's wait (its rule also waits for the trend to flatten) can stop at its next validation;
    # a run without early stopping trains to its cap.
    log(waiting, {"step": 100, "wall_s": 10.0, "val_mse": 0.5}, {"step": 650, "wall_s": 65.0})
    _, least = training_line({waiting: rule}, jobs=2)
    assert least == pytest.approx(5.0)  # 50 steps, to the validation at 700
    _, least = training_line({waiting: TrainConfig(steps=1000, val_interval=100)}, jobs=2)
    assert least == pytest.approx(35.0)  # 350 steps, to the cap
    with ThreadPoolExecutor(1) as pool:  # while the runs train, a line every `every` seconds
        watch_training([pool.submit(time.sleep, 0.25)], {running: rule}, jobs=1, every=0.1)
    assert "] training: 0 of 1 runs done, 1 running, 0 queued, at least 30 s" in capsys.readouterr().out


def test_training_runs_give_the_same_files_one_or_two_at_a_time(tiny_runs, tmp_path):
    """`study.jobs` (auto: the cores) changes how many runs train at once, never what they write."""
    import dataclasses

    import torch

    from hmg.io import read_jsonl
    from hmg.study.training import train_models

    paths, _ = tiny_runs
    params = load_params("smoke")
    runs = {}
    for jobs in (1, 2):
        root = tmp_path / f"jobs{jobs}" / "smoke"
        root.mkdir(parents=True)
        for name in ("data", "clips"):
            (root / name).symlink_to(paths.root / name)
        study = Study(
            dataclasses.replace(params, study=dataclasses.replace(params.study, jobs=jobs)), RunPaths("smoke", root)
        )
        records = train_models(study, ["MoCapAct-Small"], progress=False)
        assert [r["seed"] for r in records] == [0, 1]
        runs[jobs] = [study.run_dir(study.models["MoCapAct-Small"], s) for s in (0, 1)]
    timing = ("wall_s", "samples_per_s")
    for one, two in zip(runs[1], runs[2]):
        assert [{k: v for k, v in e.items() if k not in timing} for e in read_jsonl(one / "log.jsonl")] == [
            {k: v for k, v in e.items() if k not in timing} for e in read_jsonl(two / "log.jsonl")
        ]
        a, b = (torch.load(r / "best.pt", weights_only=False)["model"] for r in (one, two))
        assert all(torch.equal(a[k], b[k]) for k in a)
        assert (one / "config.json").read_bytes() == (two / "config.json").read_bytes()


def test_the_training_levers_are_measured_on_real_runs(tiny_runs, capsys):
    paths, _ = tiny_runs
    argv = ["bench-levers", "--scale", "smoke", "--runs", str(paths.root.parent), "--steps", "20", "--no-compile"]
    assert main(argv) == 0  # (the compiled rows compile for a minute: make bench-levers measures them)
    table = pd.read_csv(paths.root / "figures" / "bench_levers.csv")
    assert list(table["runs at once"]) == [1, 1, 1, 1, 1, 2] and table["vs the study's"][0] == 1
    assert (table["s per step"] > 0).all() and table.setting[1] == "validation every 20 steps"
    assert "| setting" in capsys.readouterr().out
    assert main(["bench-levers", "--scale", "smoke", "--steps", "0"]) == 2


def test_a_fine_tuning_seed_outside_the_calibration_seeds_is_named():
    params = load_params("smoke")  # calibration.seeds 100, 101, both from pretraining run 100
    s = Study(params, RunPaths.for_scale("smoke"))
    assert pretraining_seed(s, 101) == 100
    with pytest.raises(ValueError, match=r"smoke.yaml: a fine-tuning point's seed 7 is not in calibration.seeds"):
        pretraining_seed(s, 7)
