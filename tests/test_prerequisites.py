"""A verb or a notebook step run before the step that makes what it reads answers in one line with the
command to run first (a missing directory is not reported as corrupt data)."""

import shutil

import pytest

from hmg import study
from hmg.__main__ import main
from hmg.paths import MissingStep, RunPaths


def answer(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "pretrain"],
        ["train", "scratch", "--data", "small"],
        ["evaluate"],
        ["evaluate", "--model", "nowhere"],
        ["divergence"],
        ["calibrate"],
    ],
)
def test_verbs_before_the_data_name_the_command_that_builds_it(capsys, tmp_path, argv):
    err = answer(capsys, [*argv, "--scale", "smoke", "--runs", str(tmp_path)])
    build = f"`python -m hmg data --scale smoke --runs {tmp_path}`"
    assert err == f"error: {tmp_path}/smoke/data does not exist: build it with {build}"


def test_the_projects_runs_are_told_the_make_target(capsys, monkeypatch, tmp_path):
    monkeypatch.setattr("hmg.paths.ROOT", tmp_path)  # the project's runs/ is tmp_path/runs
    err = answer(capsys, ["evaluate", "--scale", "smoke", "--runs", str(tmp_path / "runs")])
    assert err == "error: runs/smoke/data does not exist: build it with `make data SCALE=smoke`"
    paths = RunPaths.for_scale("smoke", tmp_path / "runs")
    for name in ("small", "large"):
        (paths.data / name).mkdir(parents=True)
    err = answer(
        capsys,
        [
            "evaluate",
            "--model",
            str(tmp_path / "runs/smoke/models/x"),
            "--scale",
            "smoke",
            "--runs",
            str(tmp_path / "runs"),
        ],
    )
    train = "train one with `make models SCALE=smoke`"
    assert err == f"error: runs/smoke/models/x: no such checkpoint, no trained model there: {train}"
    err = answer(
        capsys,
        ["train", "finetune", "--init", str(tmp_path / "runs/p"), "--scale", "smoke", "--runs", str(tmp_path / "runs")],
    )
    assert (
        err == "error: runs/p: no such checkpoint, no pretraining run there: train one with `make pretrain SCALE=smoke`"
    )


def test_notebook_steps_name_the_step_that_makes_their_input(tiny_runs, tmp_path):
    paths, _ = tiny_runs
    s = study.open_study("smoke", tmp_path / "runs")
    with pytest.raises(MissingStep, match=r"data does not exist: build it with `python -m hmg data --scale smoke"):
        study.train_models(s, ["MoCapAct-Small"], [0], progress=False)
    shutil.copytree(paths.data, s.paths.data, symlinks=True)
    with pytest.raises(MissingStep, match=r"no trained run of MoCapAct-Small \(seed 0\) at .*notebooks/03_models"):
        study.evaluate_models(s, ["MoCapAct-Small"], [0], ("val",), progress=False)
    with pytest.raises(MissingStep, match=r"no trained run of HMG-half \(seed 0\) .*notebooks/04_dataset_size"):
        study.evaluate_models(s, ["HMG-half"], [0], ("val",), progress=False)
