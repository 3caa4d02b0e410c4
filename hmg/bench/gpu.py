"""The paper scale on one GPU (`python -m hmg gpu-check`, `make gpu-check`): what MoCapAct's 57 M-parameter
GPT costs to train and to run as a controller, measured in one short, time-boxed command.

Training: the project's own optimiser step (`hmg.learn.step.train_step`: the paper scale's loss,
`gaussian_nll`, AdamW with MoCapAct's parameter groups, betas and weight decay, gradient clipping, the
finite-loss check) on random inputs of the real shapes, (B, 32, 206) observations and (B, 32, 56)
actions, already on the device: data loading is not included. Four variants: fp32 and bf16 autocast,
each eager and under `torch.compile`. Control: B humanoids (`hmg.sim.humanoid.Humanoid`, MuJoCo) stepped
in lock-step from the standing equilibrium, one batched forward of `hmg.evaluate.rollout.Policy` per
control step on the device, an episode reset to standing when it falls (untrained weights fall within
a second; the figure is a throughput, not a skill). Each measurement runs warm-up steps, then a fixed
number of seconds; a variant that fails is recorded as such and the others still run, and the JSON is
rewritten after each one, so a run cut short keeps what it measured.
"""

from __future__ import annotations

import gc
import os
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from hmg.config import TrainConfig, load_params
from hmg.io import write_json, write_text
from hmg.learn.checkpoint import save_checkpoint
from hmg.learn.model import GPT, preset
from hmg.learn.step import mixed_precision, train_step
from hmg.mocapact.layout import ACT_DIM, CONTEXT, CONTROL_TIMESTEP, OBS_DIM
from hmg.paths import ROOT

PAPER_STEPS = 2_000_000
"""The paper's pretraining (and each baseline's) optimiser steps at batch 256."""
GOAL_STEPS_PER_S = 107.0
"""Ten times the paper's 2 M steps in 52 h (20 M / 187 200 s = 106.8 steps/s), at batch 256 on one H100."""
GOAL_BATCH, GOAL_PRESET = 256, "paper"
TRAIN_WARMUP = 5
CONTROL_WARMUP = 3
# (name, bf16 autocast, torch.compile): eager ones first, so that a run cut short during a compile
# still has them.
VARIANTS = (("fp32", False, False), ("bf16", True, False), ("fp32+compile", False, True), ("bf16+compile", True, True))


def resolve_device(name: str) -> torch.device:
    """`cuda`, `cuda:N` or `cpu`; CUDA must be there (a CPU run is asked for by name only)."""
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"--device {name!r}: expected cuda, cuda:N or cpu") from None
    if device.type not in ("cuda", "cpu"):
        raise ValueError(f"--device {name!r}: expected cuda, cuda:N or cpu")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            f"gpu-check: no CUDA GPU here (torch {torch.__version__}, built for CUDA {torch.version.cuda or 'none'}); "
            "run it on a GPU machine, or give --device cpu for a trial run on the CPU"
        )
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        raise ValueError(f"--device {name!r}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return device


def training_config(preset_name: str, batch: int) -> TrainConfig:
    """The paper scale's from-scratch run (params/paper.yaml) at this preset and batch."""
    return load_params("paper").train_config("scratch", " (gpu-check)", preset=preset_name, batch_size=batch)


def device_info(device: torch.device) -> dict:
    """The machine and the float32 matmul settings that the fp32 variants ran under."""
    info = {
        "type": device.type,
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "torch_threads": torch.get_num_threads(),
        "tf32_matmul": torch.backends.cuda.matmul.allow_tf32,
        "float32_matmul_precision": torch.get_float32_matmul_precision(),
        "tf32_cudnn": torch.backends.cudnn.allow_tf32,
    }
    if device.type == "cuda":
        props = torch.cuda.get_device_properties(device)
        info |= {
            "name": props.name,
            "capability": f"{props.major}.{props.minor}",
            "memory_gib": round(props.total_memory / 2**30, 1),
            "multiprocessors": props.multi_processor_count,
        }
    else:
        info["name"] = "cpu"
    return info


def _sig(x: float, digits: int = 4) -> float:
    """`x` to `digits` significant digits: a rate keeps its precision whatever its size."""
    return float(f"{x:.{digits}g}")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _fresh_memory(device: torch.device) -> None:
    """Free what the last measurement held, so that each peak is its own."""
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def _peak_gib(device: torch.device) -> float | None:
    return round(torch.cuda.max_memory_allocated(device) / 2**30, 2) if device.type == "cuda" else None


def measure_training(cfg: TrainConfig, device: torch.device, bf16: bool, compile: bool, seconds: float) -> dict:
    """Optimiser steps per second of `train_step` at `cfg`'s preset and batch: TRAIN_WARMUP steps (the
    compile among them), then as many as fit in `seconds`."""
    _fresh_memory(device)
    torch.manual_seed(0)
    model = GPT(preset(cfg.preset), cfg.head).to(device)
    model.train()  # dropout on, as in training
    optimizer = model.optimizer(cfg.lr, cfg.weight_decay, cfg.betas)
    net = torch.compile(model) if compile else model
    autocast = mixed_precision(device, bf16)
    generator = torch.Generator(device).manual_seed(0)
    obs = torch.randn(cfg.batch_size, CONTEXT, OBS_DIM, device=device, generator=generator)
    target = torch.rand(cfg.batch_size, CONTEXT, ACT_DIM, device=device, generator=generator) * 2 - 1
    t0 = time.perf_counter()
    for _ in range(TRAIN_WARMUP):
        train_step(net, model, optimizer, cfg, obs, target, autocast)
    _sync(device)
    warmup_s = time.perf_counter() - t0
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        loss, _ = train_step(net, model, optimizer, cfg, obs, target, autocast)
        steps += 1
    _sync(device)
    elapsed = time.perf_counter() - t0
    rate = steps / elapsed
    tokens = cfg.batch_size * CONTEXT
    return {
        "steps_per_s": _sig(rate),
        "samples_per_s": _sig(rate * cfg.batch_size),
        "model_tflops": _sig(6 * model.n_params() * tokens * rate / 1e12),  # 6 N per token, forward + backward
        "steps": steps,
        "seconds": round(elapsed, 2),
        "warmup_s": round(warmup_s, 2),
        "peak_memory_gib": _peak_gib(device),
        "last_loss": _sig(loss.detach().item()),
    }


def measure_control(preset_name: str, batch: int, device: torch.device, seconds: float, dropout: bool) -> dict:
    """Control steps per second, summed over `batch` humanoids stepped in lock-step with one batched
    forward per control step, and the forward's share of the time. Every context holds CONTEXT
    observations (an episode's first one repeated until it has them): the steady state's cost."""
    # MuJoCo and dm_control are imported here: without them the training figures still come.
    from hmg.evaluate.rollout import Policy  # noqa: PLC0415
    from hmg.sim.balance import Statics  # noqa: PLC0415
    from hmg.sim.expert import standing_equilibrium  # noqa: PLC0415
    from hmg.sim.humanoid import Humanoid  # noqa: PLC0415

    _fresh_memory(device)
    torch.manual_seed(0)
    config = preset(preset_name)
    untrained = GPT(config, "action")
    with tempfile.TemporaryDirectory(prefix="hmg-gpu-check-") as tmp:
        # Through a checkpoint, so that the policy is built exactly as an evaluation builds it.
        path = Path(tmp) / "untrained.pt"
        state = {"train_config": {}, "model_config": asdict(config), "head": "action"}
        save_checkpoint(path, state | {"model": untrained.state_dict()})
        policy = Policy(path, dropout=dropout, device=device)
    del untrained
    h = Humanoid()
    standing, _, _ = standing_equilibrium(h, Statics(h))
    datas = [h.new_data() for _ in range(batch)]
    contexts = np.empty((batch, policy.context, OBS_DIM), dtype=np.float32)

    def reset(i: int) -> None:
        h.set_state(datas[i], standing)
        contexts[i] = h.gpt_observation(datas[i])

    for i in range(batch):
        reset(i)

    def control_step() -> tuple[float, int]:
        """One lock-step control step; (seconds in the forward, episodes reset)."""
        t = time.perf_counter()
        actions = policy.act(contexts)  # its copy to the host waits for the GPU
        forward_s = time.perf_counter() - t
        contexts[:, :-1] = contexts[:, 1:]  # the FIFO moves on (numpy copies overlapping slices safely)
        resets = 0
        for i, d in enumerate(datas):
            h.step(d, actions[i])
            if h.non_foot_ground_contact(d):  # fell: MoCapAct's contact test, no reference to track
                reset(i)
                resets += 1
            else:
                contexts[i, -1] = h.gpt_observation(d)
        return forward_s, resets

    for _ in range(CONTROL_WARMUP):
        control_step()
    steps = resets = 0
    forward_s, t0 = 0.0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        f, r = control_step()
        forward_s, resets, steps = forward_s + f, resets + r, steps + 1
    elapsed = time.perf_counter() - t0
    return {
        "batch": batch,
        "preset": preset_name,
        "parameters": policy.model.n_params(),
        "dropout": dropout,
        "control_steps_per_s": _sig(batch * steps / elapsed),
        "lockstep_steps_per_s": _sig(steps / elapsed),
        "real_time_factor": _sig(batch * steps * CONTROL_TIMESTEP / elapsed),
        "gpt_share": round(forward_s / elapsed, 3),
        "gpt_ms_per_forward": _sig(1e3 * forward_s / steps),
        "steps": steps,
        "resets": resets,
        "seconds": round(elapsed, 2),
        "peak_memory_gib": _peak_gib(device),
    }


def goal(training: list[dict], cfg: TrainConfig, device: dict) -> dict:
    """The best measured training rate, the paper's 2 M steps at it, and whether the goal is met.

    `met` is None where the goal does not apply: another preset or batch, or no GPU."""
    measured = [t for t in training if "steps_per_s" in t]
    out = {"needed_steps_per_s": GOAL_STEPS_PER_S, "paper_steps": PAPER_STEPS}
    if not measured:
        return out | {"met": None, "why": "no training variant was measured"}
    best = max(measured, key=lambda t: t["steps_per_s"])
    out |= {
        "best_variant": best["variant"],
        "best_steps_per_s": best["steps_per_s"],
        "paper_steps_hours": round(PAPER_STEPS / best["steps_per_s"] / 3600, 2),
        "ten_times_paper_hours": round(10 * PAPER_STEPS / best["steps_per_s"] / 3600, 1),
        "device": device["name"],
    }
    if device["type"] != "cuda" or cfg.preset != GOAL_PRESET or cfg.batch_size != GOAL_BATCH:
        why = f"the goal is for the {GOAL_PRESET} preset at batch {GOAL_BATCH} on a GPU"
        return out | {"met": None, "why": why}
    verdict = best["steps_per_s"] >= GOAL_STEPS_PER_S
    why = "" if "H100" in device["name"] else f"measured on {device['name']}, not an H100"
    return out | {"met": verdict, "why": why}


def _cell(value, fmt: str = "{:g}") -> str:
    return "–" if value is None else fmt.format(value)


def markdown(result: dict) -> str:
    """The README's table: one row per measurement, then the device and the verdict."""
    d, m = result["device"], result["model"]
    lines = [
        f"GPT `{m['preset']}` ({m['parameters']:,} parameters), training batch {result['batch']}, "
        f"{result['seconds']:g} s per measurement; {result['inputs']}.",
        "",
        "| measurement | steps/s | samples/s | model TFLOP/s | peak GPU memory (GiB) | warm-up (s) | notes |",
        "|---|---|---|---|---|---|---|",
    ]
    for t in result["training"]:
        if "steps_per_s" not in t:
            lines.append(f"| train {t['variant']} | – | – | – | – | – | {t['skipped']} |")
            continue
        lines.append(
            f"| train {t['variant']} | {t['steps_per_s']:g} | {t['samples_per_s']:g} | {t['model_tflops']:g} | "
            f"{_cell(t['peak_memory_gib'])} | {t['warmup_s']:g} | {t['steps']} steps |"
        )
    c = result["control"]
    if "control_steps_per_s" in c:
        lines.append(
            f"| control, {c['batch']} episodes | {c['control_steps_per_s']:g} (summed) | – | – | "
            f"{_cell(c['peak_memory_gib'])} | – | GPT {100 * c['gpt_share']:.0f} % of the time, "
            f"{c['gpt_ms_per_forward']:g} ms a forward; {c['real_time_factor']:g}× real time; {c['resets']} resets |"
        )
    else:
        lines.append(f"| control | – | – | – | – | – | {c['skipped']} |")
    g = result["goal"]
    lines += [
        "",
        f"Device: {d['name']} (torch {d['torch']}, CUDA {d['cuda']}); TF32 matmul "
        f"{'on' if d['tf32_matmul'] else 'off'} (float32 matmul precision {d['float32_matmul_precision']}), "
        f"TF32 cuDNN {'on' if d['tf32_cudnn'] else 'off'}.",
    ]
    if "best_steps_per_s" in g:
        verdict = {True: "met", False: "not met", None: "not applicable"}[g["met"]]
        why = f" ({g['why']})" if g["why"] else ""
        lines.append(
            f"The paper's {PAPER_STEPS / 1e6:g} M steps at the best rate ({g['best_variant']}, "
            f"{g['best_steps_per_s']:g} steps/s): {g['paper_steps_hours']:g} h; ten times them "
            f"{g['ten_times_paper_hours']:g} h. Goal (>= {GOAL_STEPS_PER_S:g} steps/s at batch {GOAL_BATCH} on one "
            f"H100): {verdict}{why}."
        )
    return "\n".join(lines) + "\n"


def output_path() -> Path:
    """$OUT/gpu-check.json where OUT is set (the GPU machine's returned folder), else runs/gpu-check.json."""
    out = os.environ.get("OUT")
    if out:
        return Path(out) / "gpu-check.json"
    return Path(os.environ.get("HMG_RUNS", ROOT / "runs")) / "gpu-check.json"


def _log(message: str) -> None:
    print(f"gpu-check: {message}", file=sys.stderr, flush=True)


def run_check(
    device: torch.device,
    seconds: float = 20.0,
    batch: int = GOAL_BATCH,
    preset_name: str = GOAL_PRESET,
    rollout_batch: int = 64,
    compile: bool = True,
    out: Path | None = None,
) -> dict:
    """Every measurement, the JSON at `out` (default: `output_path()`) rewritten after each; the result."""
    if seconds <= 0 or batch < 1 or rollout_batch < 0:
        raise ValueError(
            f"--seconds {seconds}, --batch {batch}, --rollout-batch {rollout_batch}: expected > 0, >= 1 and >= 0"
        )
    cfg = training_config(preset_name, batch)
    out = output_path() if out is None else Path(out)
    config = preset(cfg.preset)
    result = {
        "complete": False,
        "device": device_info(device),
        "model": {"preset": cfg.preset, "parameters": config.n_params(cfg.head), **asdict(config)},
        "train_config": {
            "params": "params/paper.yaml, train.scratch",
            **{k: getattr(cfg, k) for k in ("loss", "batch_size", "lr", "weight_decay", "betas", "grad_clip")},
        },
        "batch": batch,
        "seconds": seconds,
        "warmup_steps": {"training": TRAIN_WARMUP, "control": CONTROL_WARMUP},
        "inputs": f"random inputs of the real shapes ({batch}, {CONTEXT}, {OBS_DIM}) -> ({batch}, {CONTEXT}, "
        f"{ACT_DIM}) already on the device: data loading is not included",
        "training": [],
        "control": {"skipped": "not run yet"},
        "goal": {},
    }
    started = time.perf_counter()

    def save() -> None:
        result["goal"] = goal(result["training"], cfg, result["device"])
        result["total_s"] = round(time.perf_counter() - started, 1)
        write_json(out, result, indent=2)

    def train_variant(name: str, bf16: bool, compiled: bool) -> None:
        row = {"variant": name, "bf16": bf16, "compile": compiled}
        if compiled and not compile:
            row["skipped"] = "skipped: --no-compile"
        else:
            try:
                row |= measure_training(cfg, device, bf16, compiled, seconds)
                _log(f"train {name}: {row['steps_per_s']:g} steps/s, peak memory {_cell(row['peak_memory_gib'])} GiB")
            except Exception as e:  # one failed variant (a compile error, out of memory) must not lose the rest
                row["skipped"] = f"failed: {type(e).__name__}: {' '.join(str(e).split())[:300]}"
                _log(f"train {name}: {row['skipped']}")
        if compiled:
            torch._dynamo.reset()  # each compiled variant compiles its own graphs
        result["training"].append(row)
        save()

    for name, bf16, compiled in VARIANTS[:2]:
        train_variant(name, bf16, compiled)
    # Control between the eager and the compiled variants: it needs no compile, so a run cut short
    # during one still has it.
    if rollout_batch == 0:
        result["control"] = {"skipped": "skipped: --rollout-batch 0"}
    else:
        dropout = load_params("paper").rollout.dropout  # MoCapAct evaluates with dropout on
        try:
            result["control"] = measure_control(cfg.preset, rollout_batch, device, seconds, dropout)
            _log(f"control: {result['control']['control_steps_per_s']:g} control steps/s")
        except ImportError as e:
            result["control"] = {"skipped": f"skipped: MuJoCo or dm_control is not installed ({e})"}
            _log(result["control"]["skipped"])
        except Exception as e:  # the training figures are worth keeping whatever the simulator does
            result["control"] = {"skipped": f"failed: {type(e).__name__}: {' '.join(str(e).split())[:300]}"}
            _log(result["control"]["skipped"])
    save()
    for name, bf16, compiled in VARIANTS[2:]:
        train_variant(name, bf16, compiled)
    result["complete"] = True
    save()
    write_text(out.with_suffix(".md"), markdown(result))
    return result
