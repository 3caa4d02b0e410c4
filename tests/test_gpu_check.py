"""`python -m hmg gpu-check`: a tiny real run of the entry point on the CPU, its refusal where there is
no CUDA, and the goal's verdict."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from hmg.__main__ import main
from hmg.bench import gpu
from hmg.learn.model import GPT, preset

ROOT = Path(__file__).resolve().parent.parent
VARIANTS = ["fp32", "bf16", "fp32+compile", "bf16+compile"]


def test_a_tiny_cpu_run_measures_training_and_control(tmp_path):
    env = {**os.environ, "OUT": str(tmp_path), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    argv = ["gpu-check", "--device", "cpu", "--preset", "nano", "--batch", "4", "--seconds", "0.5"]
    argv += ["--rollout-batch", "2", "--no-compile"]
    done = subprocess.run(
        [sys.executable, "-m", "hmg", *argv], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    result = json.loads((tmp_path / "gpu-check.json").read_text())
    assert result["complete"] and result["batch"] == 4 and result["seconds"] == 0.5
    assert "data loading is not included" in result["inputs"] and "(4, 32, 206)" in result["inputs"]
    device = result["device"]
    assert device["type"] == "cpu" and device["torch_threads"] == 1
    assert isinstance(device["tf32_matmul"], bool) and device["float32_matmul_precision"]
    parameters = GPT(preset("nano"), "action").n_params()
    assert result["model"]["preset"] == "nano" and result["model"]["parameters"] == parameters
    # The paper scale's loss, optimiser and clipping (params/paper.yaml), at the batch asked for.
    train = result["train_config"]
    assert train["loss"] == "gaussian_nll" and train["batch_size"] == 4 and train["grad_clip"] == 1.0
    assert train["betas"] == [0.9, 0.95] and train["weight_decay"] == 0.1

    rows = {t["variant"]: t for t in result["training"]}
    assert list(rows) == VARIANTS
    for name in VARIANTS[:2]:
        t = rows[name]
        assert t["steps_per_s"] > 0 and t["samples_per_s"] > 0 and t["model_tflops"] > 0 and t["steps"] > 0
        assert t["seconds"] >= 0.5 and t["warmup_s"] > 0 and t["peak_memory_gib"] is None  # no GPU memory on a CPU
        assert t["samples_per_s"] == pytest.approx(4 * t["steps_per_s"], rel=1e-3)
    assert rows["bf16"]["bf16"] and not rows["fp32"]["bf16"]
    assert all(rows[n]["skipped"] == "skipped: --no-compile" for n in VARIANTS[2:])

    control = result["control"]
    assert control["batch"] == 2 and control["parameters"] == parameters and control["steps"] > 0
    assert control["control_steps_per_s"] > 0 and control["gpt_ms_per_forward"] > 0 and 0 < control["gpt_share"] < 1
    assert control["control_steps_per_s"] == pytest.approx(2 * control["lockstep_steps_per_s"], rel=1e-2)

    goal = result["goal"]
    best = max(rows[n]["steps_per_s"] for n in VARIANTS[:2])
    assert goal["best_steps_per_s"] == best and goal["met"] is None  # neither the paper preset nor a GPU
    assert goal["paper_steps_hours"] == pytest.approx(2e6 / best / 3600, rel=1e-2)
    table = (tmp_path / "gpu-check.md").read_text()
    assert table in done.stdout and "| train fp32 |" in table and "| control, 2 episodes |" in table


def test_without_cuda_it_refuses_with_one_error_line(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setenv("OUT", str(tmp_path))
    assert main(["gpu-check", "--seconds", "0.1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: gpu-check: no CUDA GPU here") and "--device cpu" in err and "\n" not in err
    assert not list(tmp_path.iterdir())  # nothing was measured or written


@pytest.mark.parametrize(
    "rate, name, batch, met",
    [(120.0, "NVIDIA H100 80GB HBM3", 256, True), (90.0, "NVIDIA H100 80GB HBM3", 256, False), (120.0, "x", 64, None)],
)
def test_the_goal_is_107_steps_per_s_of_the_paper_preset_at_batch_256(rate, name, batch, met):
    training = [{"variant": "bf16", "steps_per_s": rate}, {"variant": "fp32", "skipped": "failed: OOM"}]
    verdict = gpu.goal(training, gpu.training_config("paper", batch), {"type": "cuda", "name": name})
    assert verdict["met"] is met and verdict["best_variant"] == "bf16"
    assert verdict["paper_steps_hours"] == pytest.approx(2e6 / rate / 3600, rel=1e-3)
