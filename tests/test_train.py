"""Tiny real runs of the training entry point: three regimes, resume after SIGKILL, DDP, bad input."""

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from hmg.__main__ import main
from hmg.io import read_jsonl, save_figure
from hmg.study.plots import learning_curves

TINY = (
    "--preset nano --batch-size 8 --val-interval 10 --val-windows 64 --log-interval 5 --checkpoint-interval 10 "
    "--warmup 5 --obs-var-floor 1e-4 --quiet"
).split()


FINETUNE = "--steps 20 --data small --lr 3e-4 --freeze all-but-last-1".split()


def run(paths, regime, *args):
    return main(["train", regime, "--scale", "smoke", "--runs", str(paths.root.parent), *TINY, *args])


def weights(path):
    return torch.load(path, map_location="cpu", weights_only=False)["model"]


def assert_same_weights(a, b, **tol):
    for k in a:
        if tol:
            torch.testing.assert_close(a[k], b[k], **tol, msg=k)
        else:
            assert torch.equal(a[k], b[k]), k


def kill_at_first_checkpoint(cmd: list[str], out: Path, env: dict) -> None:
    """Start a training run into `out` and SIGKILL it once its first last.pt is written."""
    proc = subprocess.Popen([*cmd, "--out", str(out)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (out / "last.pt").exists() and time.time() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()


def test_three_regimes(tiny_runs, tmp_path):
    paths, _ = tiny_runs
    out = tmp_path / "models"
    assert run(paths, "pretrain", "--steps", "20", "--data", "large", "--out", str(out / "pre")) == 0
    assert run(paths, "finetune", *FINETUNE, "--init", str(out / "pre"), "--out", str(out / "hmg")) == 0
    assert run(paths, "scratch", "--steps", "20", "--data", "small", "--fraction", "0.5", "--out", str(out / "s")) == 0
    pre, hmg = (
        torch.load(out / "pre" / "best.pt", weights_only=False),
        torch.load(out / "hmg" / "last.pt", weights_only=False),
    )
    assert pre["head"] == "observation" and pre["model"]["head.weight"].shape == (206, 32)
    assert hmg["head"] == "action" and hmg["model"]["head.weight"].shape == (56, 32)
    # Frozen blocks are the pretrained ones; the normalisation is the pretraining set's.
    torch.testing.assert_close(hmg["model"]["blocks.0.ln1.weight"], pre["model"]["blocks.0.ln1.weight"])
    torch.testing.assert_close(hmg["model"]["obs_mean"], pre["model"]["obs_mean"])
    assert not torch.equal(hmg["model"]["blocks.1.ln1.weight"], pre["model"]["blocks.1.ln1.weight"])
    config = json.loads((out / "hmg" / "config.json").read_text())
    assert config["train"]["regime"] == "finetune" and config["parameters"] == 34912
    log = read_jsonl(out / "hmg" / "log.jsonl")
    assert [line["step"] for line in log] == [5, 10, 15, 20]
    assert all({"train_loss", "samples_per_s", "wall_s"} <= line.keys() for line in log)
    assert "val_mse" in log[1] and log[-1]["val_mse"] > 0
    fig = learning_curves({"pretrain": out / "pre", "HMG": out / "hmg", "scratch": out / "s"})
    png, pdf = save_figure(fig, tmp_path / "fig", "learning_curves")
    assert png.stat().st_size > 10_000 and pdf.exists()
    assert [ax.get_title().split(":")[0] for ax in fig.axes] == [
        "pretraining",
        "action MSE (train faint, validation dots)",
    ]
    # A plot of pretraining alone has no empty panel for the action models.
    assert [ax.get_title().split(":")[0] for ax in learning_curves({"pretrain": out / "pre"}).axes] == ["pretraining"]
    # Rerunning a finished run does nothing and returns its record.
    mtime = (out / "s" / "last.pt").stat().st_mtime_ns
    assert run(paths, "scratch", "--steps", "20", "--data", "small", "--fraction", "0.5", "--out", str(out / "s")) == 0
    assert (out / "s" / "last.pt").stat().st_mtime_ns == mtime
    # A fine-tuned run names its pretraining run relative to itself: a moved runs tree keeps its runs.
    assert config["train"]["init"] == os.path.join("..", "pre")
    moved = tmp_path / "moved"
    shutil.move(out, moved)
    mtime = (moved / "hmg" / "last.pt").stat().st_mtime_ns
    assert run(paths, "finetune", *FINETUNE, "--init", str(moved / "pre"), "--out", str(moved / "hmg")) == 0
    assert (moved / "hmg" / "last.pt").stat().st_mtime_ns == mtime


def test_killed_run_resumes_to_the_same_weights(tiny_runs, tmp_path):
    paths, _ = tiny_runs
    cmd = [sys.executable, *"-m hmg train scratch --scale smoke --runs".split(), str(paths.root.parent), *TINY]
    cmd += "--steps 400 --dropout 0.1 --data large --patience 0".split()  # every step, no early stop
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run([*cmd, "--out", str(tmp_path / "whole")], check=True, env=env, capture_output=True)
    killed = tmp_path / "killed"
    kill_at_first_checkpoint(cmd, killed, env)
    interrupted = torch.load(killed / "last.pt", weights_only=False)
    assert not interrupted["done"] and interrupted["step"] < 400  # it really was killed mid-run
    subprocess.run([*cmd, "--out", str(killed)], check=True, env=env, capture_output=True)
    final = torch.load(killed / "last.pt", weights_only=False)
    assert final["done"] and final["step"] == 400
    assert_same_weights(weights(tmp_path / "whole" / "last.pt"), final["model"])
    steps = [line["step"] for line in read_jsonl(killed / "log.jsonl")]
    assert steps == list(range(5, 401, 5))  # the log reads as one run
    assert not list(killed.glob("*.tmp-*"))  # and the killed process's temporaries are gone


@pytest.mark.skipif(
    shutil.which("torchrun") is None and not (Path(sys.executable).parent / "torchrun").exists(),
    reason="torchrun is not installed",
)
def test_two_processes_match_one_with_the_same_global_batch(tiny_runs, tmp_path):
    paths, _ = tiny_runs
    args = [*"-m hmg train scratch --scale smoke --runs".split(), str(paths.root.parent), *TINY]
    args += "--steps 15 --data large".split()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run([sys.executable, *args, "--out", str(tmp_path / "one")], check=True, env=env, capture_output=True)
    torchrun = str(Path(sys.executable).parent / "torchrun")
    out = subprocess.run(
        [torchrun, "--standalone", "--nproc_per_node=2", *args, "--out", str(tmp_path / "two")],
        env=env,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads((tmp_path / "two" / "config.json").read_text())["world_size"] == 2
    assert_same_weights(
        weights(tmp_path / "one" / "last.pt"), weights(tmp_path / "two" / "last.pt"), atol=1e-5, rtol=1e-4
    )
    # Early stopping: rank 0's validation decides, and every process stops at its step.
    early = [*args[:-4], *"--steps 200 --data small --fraction 0.5 --patience 1 --val-interval 5".split()]
    out = subprocess.run(
        [torchrun, "--standalone", "--nproc_per_node=2", *early, "--out", str(tmp_path / "two-early")],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-3000:]  # no process waits for one that stopped
    two = json.loads((tmp_path / "two-early" / "record.json").read_text())
    assert two["stopped"] == "patience" and two["steps"] < 200 and two["steps"] - two["best_step"] >= 5


@pytest.mark.skipif(
    shutil.which("torchrun") is None and not (Path(sys.executable).parent / "torchrun").exists(),
    reason="torchrun is not installed",
)
def test_the_paper_preset_trains_over_two_processes(tiny_runs, tmp_path):
    """The 57 M-parameter GPT with the paper scale's loss, optimiser and schedule, DDP over 2 CPU processes
    (a small batch: the steps, not their size, are what this checks)."""
    paths, _ = tiny_runs
    args = [*"-m hmg train scratch --scale paper --runs".split(), str(paths.root.parent)]
    args += "--data large --preset paper --batch-size 4 --steps 2 --val-interval 2 --val-windows 8 --quiet".split()
    args += ["--out", str(tmp_path / "paper")]
    link = tmp_path / "runs" / "paper" / "data"
    link.mkdir(parents=True)
    for s in ("small", "large"):  # the paper scale's data directories, pointed at the tiny sets
        (link / s).symlink_to(paths.dataset(s), target_is_directory=True)
    args[args.index("--runs") + 1] = str(tmp_path / "runs")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    torchrun = str(Path(sys.executable).parent / "torchrun")
    out = subprocess.run(
        [torchrun, "--standalone", "--nproc_per_node=2", *args], env=env, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr[-3000:]
    config = json.loads((tmp_path / "paper" / "config.json").read_text())
    assert config["world_size"] == 2 and config["parameters"] == 56_931_072
    assert config["train"]["preset"] == "paper" and config["train"]["loss"] == "gaussian_nll"
    record = json.loads((tmp_path / "paper" / "record.json").read_text())
    assert record["steps"] == 2 and math.isfinite(record["best_val_mse"])


def test_bad_input(tiny_runs, tmp_path, capsys):
    paths, _ = tiny_runs

    def finetune(init, out):
        return run(paths, "finetune", "--steps", "5", "--data", "small", "--init", init, "--out", out)

    assert run(paths, "finetune", "--steps", "5", "--data", "small", "--init", str(tmp_path / "none")) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    assert run(paths, "scratch", "--steps", "5", "--preset", "huge", "--out", str(tmp_path / "x")) == 2
    assert "preset: 'huge'" in capsys.readouterr().err
    assert run(paths, "scratch", "--steps", "5", "--loss", "l1", "--out", str(tmp_path / "x")) == 2
    assert "loss" in capsys.readouterr().err
    # Fine-tuning needs a pretraining checkpoint whose normalisation fits the data.
    assert run(paths, "scratch", "--steps", "5", "--out", str(tmp_path / "act")) == 0
    assert finetune(str(tmp_path / "act"), str(tmp_path / "y")) == 2
    assert "observation head" in capsys.readouterr().err
    assert run(paths, "pretrain", "--steps", "5", "--out", str(tmp_path / "pre")) == 0
    ckpt = torch.load(tmp_path / "pre" / "best.pt", weights_only=False)
    ckpt["model"]["obs_mean"] += 100.0
    torch.save(ckpt, tmp_path / "shifted.pt")
    assert finetune(str(tmp_path / "shifted.pt"), str(tmp_path / "z")) == 2
    assert "normalisation does not match" in capsys.readouterr().err
    # A diverging run stops on the non-finite loss and names the last good checkpoint.
    assert (
        run(paths, "scratch", "--steps", "60", "--lr", "1e30", "--schedule", "constant", "--out", str(tmp_path / "nan"))
        == 2
    )
    err = capsys.readouterr().err
    assert "loss is" in err and "last good checkpoint" in err
    # The same run named with a relative path to its pretraining run is the same run.
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        assert (
            run(paths, "finetune", "--steps", "5", "--data", "small", "--init", "pre", "--out", str(tmp_path / "ft"))
            == 0
        )
        assert (
            run(
                paths,
                "finetune",
                "--steps",
                "5",
                "--data",
                "small",
                "--init",
                str(tmp_path / "pre"),
                "--out",
                str(tmp_path / "ft"),
            )
            == 0
        )
    finally:
        os.chdir(cwd)
    # Same directory, other settings: refused rather than mixed; so is a new cap under a schedule that it shapes.
    assert run(paths, "scratch", "--steps", "5", "--lr", "1e-2", "--out", str(tmp_path / "act")) == 2
    assert "another configuration" in capsys.readouterr().err
    cosine = ["--schedule", "cosine", "--out", str(tmp_path / "cosine")]
    assert run(paths, "scratch", "--steps", "5", *cosine) == 0
    assert run(paths, "scratch", "--steps", "7", *cosine) == 2
    assert "only a run with a constant rate can change its cap" in capsys.readouterr().err


def test_a_run_at_its_cap_goes_on_under_a_raised_cap_as_one_run(tiny_runs, tmp_path, capsys):
    """The calibration's watch lengthened: a run that ended at its cap, asked again with a higher one, trains on
    to the same weights and log as a run that had the higher cap from the start; a lower cap is refused."""
    paths, _ = tiny_runs
    args = "--data large --schedule constant --patience 0".split()
    assert run(paths, "scratch", *args, "--steps", "40", "--out", str(tmp_path / "whole")) == 0
    assert run(paths, "scratch", *args, "--steps", "20", "--out", str(tmp_path / "raised")) == 0
    assert json.loads((tmp_path / "raised" / "record.json").read_text())["steps"] == 20
    assert run(paths, "scratch", *args, "--steps", "40", "--out", str(tmp_path / "raised")) == 0
    record = json.loads((tmp_path / "raised" / "record.json").read_text())
    assert record["steps"] == 40 and record["stopped"] == "cap"
    assert json.loads((tmp_path / "raised" / "config.json").read_text())["train"]["steps"] == 40
    assert_same_weights(weights(tmp_path / "whole" / "last.pt"), weights(tmp_path / "raised" / "last.pt"))
    assert_same_weights(weights(tmp_path / "whole" / "best.pt"), weights(tmp_path / "raised" / "best.pt"))
    drop_wall = [
        {k: v for k, v in e.items() if k not in ("wall_s", "samples_per_s")}
        for e in read_jsonl(tmp_path / "whole" / "log.jsonl")
    ]
    assert [
        {k: v for k, v in e.items() if k not in ("wall_s", "samples_per_s")}
        for e in read_jsonl(tmp_path / "raised" / "log.jsonl")
    ] == drop_wall
    assert run(paths, "scratch", *args, "--steps", "30", "--out", str(tmp_path / "raised")) == 2
    assert "not below the steps it has done" in capsys.readouterr().err


def test_early_stopping_ends_at_patience_keeps_snapshots_and_resumes_the_same(tiny_runs, tmp_path):
    """A run on a tiny set overfits: it stops `patience` validations after its best, says so, and keeps its
    weights at log-spaced steps; killed and rerun, it stops at the same step with the same weights."""
    paths, _ = tiny_runs
    args = "--steps 400 --data small --fraction 0.5 --schedule constant --patience 2 --snapshot-from 5".split()
    cmd = [sys.executable, *"-m hmg train scratch --scale smoke --runs".split(), str(paths.root.parent), *TINY, *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run([*cmd, "--out", str(tmp_path / "whole")], check=True, env=env, capture_output=True)
    record = json.loads((tmp_path / "whole" / "record.json").read_text())
    val = [(e["step"], e["val_mse"]) for e in read_jsonl(tmp_path / "whole" / "log.jsonl") if "val_mse" in e]
    assert record["stopped"] == "patience" and record["steps"] < 400
    assert record["steps"] == -(-(record["best_step"] + 2 * 10) // 10) * 10  # the first validation 2 after the best
    assert min(v for _, v in val) == record["best_val_mse"]
    snaps = sorted(int(p.stem.split("-")[1]) for p in (tmp_path / "whole" / "snapshots").glob("step-*.pt"))
    assert snaps == [s for s in (5, 10, 20, 40, 80, 160, 320) if s <= record["steps"]]
    assert {5, 10, 20} <= {s for s, _ in val}  # each snapshot is validated
    snapshot = torch.load(tmp_path / "whole" / "snapshots" / "step-10.pt", weights_only=False)
    assert snapshot["step"] == 10 and "optimizer" not in snapshot
    killed = tmp_path / "killed"
    kill_at_first_checkpoint(cmd, killed, env)
    subprocess.run([*cmd, "--out", str(killed)], check=True, env=env, capture_output=True)
    assert json.loads((killed / "record.json").read_text()) | {"wall_s": 0} == record | {"wall_s": 0}
    assert_same_weights(weights(tmp_path / "whole" / "best.pt"), weights(killed / "best.pt"))


def test_constant_schedule_warms_up_then_holds():
    from hmg.config import TrainConfig
    from hmg.learn.checkpoint import is_snapshot
    from hmg.learn.step import learning_rate

    cfg = TrainConfig(schedule="constant", lr=1e-3, warmup=10, steps=100, snapshot_from=25)
    assert learning_rate(cfg, 0) == pytest.approx(1e-4) and learning_rate(cfg, 9) == pytest.approx(1e-3)
    assert learning_rate(cfg, 10) == learning_rate(cfg, 99) == 1e-3
    assert [s for s in range(1, 500) if is_snapshot(cfg, s)] == [25, 50, 100, 200, 400]


def test_lp_ft_trains_the_head_alone_first_then_everything(tiny_runs, tmp_path):
    paths, _ = tiny_runs
    out = tmp_path / "models"
    assert run(paths, "pretrain", "--steps", "20", "--data", "large", "--out", str(out / "pre")) == 0
    args = "--steps 20 --data small --head-first 10 --snapshot-from 10".split()
    assert run(paths, "finetune", *args, "--init", str(out / "pre"), "--out", str(out / "lpft")) == 0
    pre = weights(out / "pre" / "best.pt")
    probed, tuned = (weights(out / "lpft" / "snapshots" / f"step-{s}.pt") for s in (10, 20))
    trunk = [k for k in pre if not k.startswith("head.")]
    assert_same_weights({k: pre[k] for k in trunk}, {k: probed[k] for k in trunk})  # 10 steps: the head alone
    assert not torch.equal(probed["head.weight"], tuned["head.weight"])
    assert not torch.equal(probed["blocks.0.attn.key.weight"], tuned["blocks.0.attn.key.weight"])


@pytest.mark.parametrize(
    "rule", [(2, 1.0, 0.0, 0.0), (2, 0.0, 0.05, 0.0), (2, 0.0, 0.0, 0.03)], ids=["share", "progress", "trend"]
)
def test_a_long_run_rule_stops_where_the_calibration_replays_it(tiny_runs, tmp_path, rule):
    """The training loop and `replay` (which the calibration runs on saved curves) are one rule."""
    from hmg.learn.stopping import StoppingRule, replay

    paths, _ = tiny_runs
    patience, share, progress, trend = rule
    args = f"--steps 400 --data small --fraction 0.5 --patience {patience} --patience-share {share}"
    args = f"{args} --patience-progress {progress} --patience-trend {trend}".split()
    assert run(paths, "scratch", *args, "--out", str(tmp_path / "run")) == 0
    record = json.loads((tmp_path / "run" / "record.json").read_text())
    val = [(e["step"], e["val_mse"]) for e in read_jsonl(tmp_path / "run" / "log.jsonl") if "val_mse" in e]
    replayed = replay(StoppingRule(patience, share, 10, progress, trend), val)
    assert record["stopped"] == "patience" and record["steps"] >= (1 + share) * record["best_step"]
    assert (replayed["stop"], replayed["best step"], replayed["best"]) == (
        record["steps"],
        record["best_step"],
        record["best_val_mse"],
    )
