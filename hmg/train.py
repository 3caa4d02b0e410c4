"""One training loop for the paper's three regimes.

    python -m hmg.train pretrain --scale default              # Large, observations only -> next observation
    python -m hmg.train finetune --scale default --init DIR   # new action head, trained on Small
    python -m hmg.train scratch  --scale default --data small # the baselines (also --data large)
    torchrun --nproc_per_node=N -m hmg.train ...              # the same, data-parallel (DDP)

Pretraining regresses the next step's normalised observation with MSE: the paper calls its loss a
cross-entropy, which has no meaning for continuous targets. Every field of `TrainConfig` is a flag
(`--lr 3e-4`); `params/<scale>.yaml` gives the defaults per regime. A run writes `config.json`, a JSONL
log and checkpoints (`last.pt` at an interval and at the end, `best.pt` by validation MSE) into its
directory; rerunning the same command resumes from `last.pt` and ends with the same weights as an
uninterrupted run. Batches are a pure function of (seed, step), so the data position is the step.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from tqdm.auto import tqdm

from hmg.data import WindowDataset, build_cache, normalisation_stats, read_split
from hmg.layout import CONTEXT
from hmg.model import GPT, GPTConfig, preset
from hmg.paths import RunPaths

REGIMES = ("pretrain", "finetune", "scratch")
GAUSSIAN_STD = 0.1  # MoCapAct's fixed policy std


class TrainingError(RuntimeError):
    pass


@dataclass(frozen=True)
class TrainConfig:
    regime: str = "scratch"
    """pretrain (observations -> next observation), finetune (from --init, new action head) or scratch."""
    data: str = "large"
    """A dataset of the scale (`small`, `large`) or a path to a MoCapAct-layout directory."""
    fraction: float = 1.0
    """Share of the rollouts per snippet (the dataset-size ablation: 0.25, 0.5, 1)."""
    init: str | None = None
    """finetune: the pretraining run directory or checkpoint file."""
    preset: str = "micro"
    dropout: float | None = None
    """Overrides the preset's dropout (MoCapAct: 0.1)."""
    context: int | None = None
    """Overrides the preset's block size; 1 is the memoryless baseline (each window is cut into
    single observations, so the same data and network see no history)."""
    freeze: str = "none"
    """finetune: none, trunk, or all-but-last-K."""
    loss: str = "mse"
    """mse (mean) or gaussian_nll (MoCapAct: fixed σ = 0.1, summed over batch, time and action dims)."""
    steps: int = 2000
    batch_size: int = 64
    """Global batch (split over DDP processes)."""
    lr: float = 1e-3
    schedule: str = "cosine"
    """cosine (linear warm-up, then cosine to min_lr_ratio · lr) or constant (MoCapAct)."""
    warmup: int = 100
    min_lr_ratio: float = 0.1
    weight_decay: float = 0.1
    betas: tuple[float, float] = (0.9, 0.95)
    grad_clip: float = 1.0
    upsample: bool = False
    """MoCapAct's clip-length up-sampling of training windows."""
    obs_var_floor: float = 0.0
    """Lower bound on the normalisation variance (0: MoCapAct's (x - μ)/sqrt(var + 1e-8))."""
    val_interval: int = 200
    val_windows: int = 2048
    checkpoint_interval: int = 500
    log_interval: int = 20
    seed: int = 0
    threads: int = 1
    """torch threads per process."""
    compile: bool = False
    """torch.compile the model (off on CPU by default)."""

    def __post_init__(self):
        checks = [(self.regime in REGIMES, f"regime {self.regime!r}: expected one of {REGIMES}"),
                  (self.loss in ("mse", "gaussian_nll"), f"loss {self.loss!r}: expected mse or gaussian_nll"),
                  (self.schedule in ("cosine", "constant"), f"schedule {self.schedule!r}: expected cosine or constant"),
                  (0 < self.fraction <= 1, f"fraction {self.fraction}: expected 0 < fraction <= 1"),
                  (self.steps > 0 and self.batch_size > 0, "steps and batch_size must be positive"),
                  (self.regime != "finetune" or self.init, "finetune needs --init (a pretraining run)"),
                  (self.regime == "finetune" or self.freeze == "none", "freeze applies to finetune only"),
                  (self.regime != "pretrain" or self.loss == "mse", "pretraining uses the mse loss"),
                  (self.context is None or (self.context > 0 and CONTEXT % self.context == 0),
                   f"context {self.context}: expected a divisor of the {CONTEXT}-step windows"),
                  (self.regime != "finetune" or self.context is None, "finetune keeps the pretrained context")]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    @property
    def head(self) -> str:
        return "observation" if self.regime == "pretrain" else "action"

    def run_name(self) -> str:
        return run_name(self.regime, self.data, self.fraction, self.context, self.seed)


def run_name(regime: str, data: str, fraction: float = 1.0, context: int | None = None, seed: int = 0) -> str:
    """A run directory's name, e.g. finetune-small-f0.25-s0 or scratch-large-c1-s0."""
    frac = "" if fraction == 1 else f"-f{fraction:g}"
    ctx = "" if context is None else f"-c{context}"
    return f"{regime}-{Path(data).name}{frac}{ctx}-s{seed}"


# -- distributed ---------------------------------------------------------------------------------
@dataclass
class World:
    rank: int = 0
    size: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_world() -> World:
    if "WORLD_SIZE" not in os.environ or int(os.environ["WORLD_SIZE"]) == 1:
        return World(device=torch.device("cuda" if torch.cuda.is_available() else "cpu"))
    cuda = torch.cuda.is_available()
    dist.init_process_group("nccl" if cuda else "gloo")
    rank, size = dist.get_rank(), dist.get_world_size()
    device = torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}") if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    return World(rank, size, device)


# -- pieces of the loop ----------------------------------------------------------------------------
def learning_rate(cfg: TrainConfig, step: int) -> float:
    if cfg.schedule == "constant":
        return cfg.lr
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    progress = min((step - cfg.warmup) / max(cfg.steps - cfg.warmup, 1), 1.0)
    return cfg.lr * (cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def batch_indices(cfg: TrainConfig, step: int, n: int, world: World) -> np.ndarray:
    """This process's share of the global batch of `step` (the same global batch for any world size)."""
    if cfg.batch_size % world.size:
        raise ValueError(f"batch_size {cfg.batch_size} is not divisible by {world.size} processes")
    global_batch = np.random.default_rng([cfg.seed, step]).integers(0, n, cfg.batch_size)
    return global_batch[world.rank::world.size]


def loss_fn(forward, normalise, cfg: TrainConfig, obs: torch.Tensor,
            target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(training loss, mean squared error). `forward` is the model or its DDP wrapper (which
    synchronises gradients only through its own call); pretraining targets are normalised."""
    if cfg.context is not None:  # shorter blocks: the windows' consecutive pieces
        obs, target = (a.reshape(-1, cfg.context, a.shape[-1]) for a in (obs, target))
    pred = forward(obs).float()
    if cfg.regime == "pretrain":
        target = normalise(target)
    mse = F.mse_loss(pred, target)
    if cfg.loss == "gaussian_nll":
        nll = 0.5 * ((target - pred) / GAUSSIAN_STD) ** 2 + math.log(GAUSSIAN_STD) + 0.5 * math.log(2 * math.pi)
        return nll.sum(), mse
    return mse, mse


def resolve_checkpoint(path: str | os.PathLike, name: str = "best.pt") -> Path:
    p = Path(path)
    p = p / name if p.is_dir() else p
    if not p.is_file():
        raise TrainingError(f"{p}: no such checkpoint (expected a run directory with {name}, or a .pt file)")
    return p


def load_checkpoint(path: str | os.PathLike) -> dict:
    return torch.load(resolve_checkpoint(path), map_location="cpu", weights_only=False)


def model_from_checkpoint(path: str | os.PathLike) -> GPT:
    ckpt = load_checkpoint(path)
    model = GPT(GPTConfig(**ckpt["model_config"]), ckpt["head"])
    model.load_state_dict(ckpt["model"])
    return model


def check_normalisation(ckpt_path: Path, mean: np.ndarray, var: np.ndarray, model: GPT, data: str) -> None:
    """A pretrained trunk only fits data of the same kind: the statistics must broadly agree."""
    cm, cv = model.obs_mean.numpy(), model.obs_var.numpy()
    if cm.shape != mean.shape:
        raise TrainingError(f"{ckpt_path}: observation size {cm.shape[0]} does not match the data's {mean.shape[0]}")
    std = np.sqrt(np.maximum(np.maximum(cv, var), 1e-6))
    off = np.abs(cm - mean) / std > 1.0
    if off.mean() > 0.05:
        raise TrainingError(f"{ckpt_path}: its observation normalisation does not match {data} "
                            f"({off.sum()} of {len(off)} dims differ by more than one std)")


def save(path: Path, state: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


@torch.no_grad()
def validate(model: GPT, cfg: TrainConfig, val: WindowDataset, world: World) -> float:
    model.eval()
    n = min(cfg.val_windows, len(val))
    idx = np.random.default_rng([cfg.seed, 2**31]).choice(len(val), n, replace=False)
    total = 0.0
    for start in range(0, n, 256):
        obs, target = (torch.from_numpy(a).to(world.device) for a in val.batch(idx[start:start + 256]))
        total += loss_fn(model, model.normalise, cfg, obs, target)[1].item() * len(obs)
    model.train()
    return total / n


# -- the run ------------------------------------------------------------------------------------------
def train(cfg: TrainConfig, out: str | os.PathLike, paths: RunPaths, progress: bool = True) -> dict:
    """Train (or resume) one run into `out`; returns the final record."""
    world = init_world()
    torch.set_num_threads(cfg.threads)
    if world.device.type == "cpu":
        torch.use_deterministic_algorithms(True)
    out = Path(out)
    data_dir = Path(cfg.data) if Path(cfg.data).is_dir() else paths.dataset(cfg.data)
    cache_dir = paths.cache
    train_clips = read_split(data_dir, "train")
    val_clips = read_split(data_dir, "val")
    target = "next_obs" if cfg.regime == "pretrain" else "actions"
    if world.main:  # one process builds the cache, the others then find it
        build_cache(data_dir, cache_dir, train_clips, cfg.fraction, progress=progress)
        build_cache(data_dir, cache_dir, val_clips, 1.0, progress=progress)
    if world.size > 1:
        dist.barrier()
    train_set = WindowDataset(build_cache(data_dir, cache_dir, train_clips, cfg.fraction, progress=False),
                              target, upsample=cfg.upsample)
    val_set = WindowDataset(build_cache(data_dir, cache_dir, val_clips, 1.0, progress=False), target)

    overrides = {} if cfg.dropout is None else {"dropout": cfg.dropout}
    if cfg.context is not None:
        overrides["block_size"] = cfg.context
    torch.manual_seed(cfg.seed)  # initial weights (and a fine-tuned run's new head) follow the seed
    mean, var = normalisation_stats(data_dir)
    if cfg.regime == "finetune":
        init = resolve_checkpoint(cfg.init)
        model = model_from_checkpoint(init)
        if model.head_kind != "observation":
            raise TrainingError(f"{init}: expected a pretraining checkpoint (observation head), got {model.head_kind}")
        if overrides:
            model = _with_config(model, dataclasses.replace(model.config, **overrides))
        check_normalisation(init, mean, var, model, str(data_dir))
        model.swap_head("action")
        model.freeze(cfg.freeze)
    else:
        model = GPT(preset(cfg.preset, **overrides), cfg.head)
        model.set_normalisation(mean, np.maximum(var, cfg.obs_var_floor))
    model.to(world.device)
    optimizer = model.optimizer(cfg.lr, cfg.weight_decay, cfg.betas)

    step, best = 0, (math.inf, -1)
    stored = _stored(cfg, out)
    last = out / "last.pt"
    if last.exists():
        ckpt = torch.load(last, map_location="cpu", weights_only=False)
        if not _same_run(ckpt["train_config"], asdict(cfg), out):
            raise TrainingError(f"{last}: this directory holds a run with another configuration; "
                                "choose another output directory or delete it")
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        step, best = ckpt["step"], tuple(ckpt["best"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        if ckpt.get("done"):  # finished: nothing to train (delete the directory to train again)
            if world.main and not (out / "record.json").exists():
                _write_record(out, ckpt["record"])
            return ckpt["record"]
    elif world.main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps({"train": stored, "model": model.describe(),
                                                     "parameters": model.n_params(), "world_size": world.size,
                                                     "train_windows": len(train_set), "val_windows": len(val_set)},
                                                    indent=2))
    log_path = out / "log.jsonl"
    if world.main:
        _truncate_log(log_path, step)
    net = model if world.size == 1 else torch.nn.parallel.DistributedDataParallel(model)
    if cfg.compile:
        net = torch.compile(net)
    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=world.device.type == "cuda")

    def checkpoint(path: Path, done: bool = False, record: dict | None = None):
        if world.main:
            save(path, {"train_config": stored, "model_config": asdict(model.config), "head": model.head_kind,
                        "model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step,
                        "best": list(best), "rng": {"torch": torch.get_rng_state()},
                        "data_position": {"step": step, "batches": "numpy default_rng([seed, step])"},
                        "done": done, "record": record})

    bar = tqdm(total=cfg.steps, initial=step, desc=cfg.run_name(), disable=not (progress and world.main))
    t0, samples = time.perf_counter(), 0
    wall0 = time.perf_counter() - _wall(log_path)  # a resumed run's clock goes on
    model.train()
    while step < cfg.steps:
        torch.manual_seed(cfg.seed * 1_000_003 + step * 1009 + world.rank)  # dropout: a function of the step
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(cfg, step)
        obs, tgt = (torch.from_numpy(a).to(world.device, non_blocking=True)
                    for a in train_set.batch(batch_indices(cfg, step, len(train_set), world)))
        with autocast:
            loss, mse = loss_fn(net, model.normalise, cfg, obs, tgt)
        if not torch.isfinite(loss):
            raise TrainingError(f"{cfg.run_name()}: loss is {loss.item()} at step {step}; the last good "
                                f"checkpoint is {last if last.exists() else '(none yet)'}")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        step += 1
        samples += cfg.batch_size
        bar.update(1)
        record = None
        if step % cfg.val_interval == 0 or step == cfg.steps:
            val = validate(model, cfg, val_set, world) if world.main else math.nan
            record = {"val_mse": val}
            if world.main and val < best[0]:
                best = (val, step)
                checkpoint(out / "best.pt")
        if step % cfg.log_interval == 0 or record is not None:
            elapsed = time.perf_counter() - t0
            line = {"step": step, "train_loss": loss.item(), "train_mse": mse.item(), "lr": learning_rate(cfg, step - 1),
                    "samples_per_s": samples / max(elapsed, 1e-9), "wall_s": time.perf_counter() - wall0,
                    **(record or {})}
            if world.main:
                with open(log_path, "a") as f:
                    f.write(json.dumps(line) + "\n")
                bar.set_postfix(loss=f"{line['train_loss']:.4g}", **({"val": f"{record['val_mse']:.4g}"} if record else {}))
            t0, samples = time.perf_counter(), 0
        if step % cfg.checkpoint_interval == 0 and step < cfg.steps:
            checkpoint(last)
    bar.close()
    final = {"run": cfg.run_name(), "steps": step, "best_val_mse": best[0], "best_step": best[1],
             "parameters": model.n_params(), "wall_s": _wall(log_path)}
    checkpoint(last, done=True, record=final)
    if world.main:
        _write_record(out, final)
    if world.size > 1:
        dist.barrier()
        dist.destroy_process_group()
    return final


def _stored(cfg: TrainConfig, out: Path) -> dict:
    """The configuration as a run stores it: `init` relative to the run's directory, so that a runs
    tree that moves (a copied checkout, another machine) still recognises its runs."""
    config = asdict(cfg)
    if cfg.init:
        config["init"] = os.path.relpath(Path(cfg.init).resolve(), out.resolve())
    return config


def _same_run(stored: dict, current: dict, out: Path) -> bool:
    """The same configuration, `init` compared as the file it names: a stored one relative to the
    run's directory `out` (absolute in runs stored before that), the current one as given."""
    defaults = asdict(TrainConfig(regime="pretrain"))  # fields added since a run was stored: their defaults

    def normal(config: dict, base: Path) -> dict:
        init = config.get("init")
        return {**defaults, **config, "init": str((base / init).resolve()) if init else None}
    return normal(stored, out) == normal(current, Path.cwd())


def _write_record(out: Path, record: dict) -> None:
    """The run's completion marker (a Make target)."""
    tmp = out / "record.json.tmp"
    tmp.write_text(json.dumps(record, indent=2))
    os.replace(tmp, out / "record.json")


def _with_config(model: GPT, config) -> GPT:
    new = GPT(config, model.head_kind)
    new.load_state_dict(model.state_dict())
    return new


def _truncate_log(path: Path, step: int) -> None:
    """Drop log lines past the step we resume from, so the log reads as one uninterrupted run."""
    if not path.exists():
        return
    lines = [l for l in path.read_text().splitlines() if l and json.loads(l)["step"] <= step]
    path.write_text("".join(l + "\n" for l in lines))


def _wall(log_path: Path) -> float:
    if not log_path.exists():
        return 0.0
    lines = log_path.read_text().splitlines()
    return json.loads(lines[-1])["wall_s"] if lines else 0.0


# -- command line ---------------------------------------------------------------------------------------
def config_from_params(regime: str, scale: str, overrides: dict) -> TrainConfig:
    """`params/<scale>.yaml`: train.common, then train.<regime>, then the command line."""
    from hmg.config import build_config, load_params  # noqa: PLC0415

    params = load_params(scale)
    section = params.train
    values = {**section.get("common", {}), **section.get(regime, {}), **overrides, "regime": regime}
    return build_config(TrainConfig, values, f"{params.path} train")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m hmg.train", description=__doc__.splitlines()[0])
    p.add_argument("regime", choices=REGIMES)
    p.add_argument("--scale", default="smoke", help="params/<scale>.yaml gives the defaults")
    p.add_argument("--runs", default=None, help="root of the run directories (default: runs/)")
    p.add_argument("--out", default=None, help="run directory (default: runs/<scale>/models/<run name>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    for f in dataclasses.fields(TrainConfig):
        if f.name == "regime":
            continue
        kind = {"bool": _bool, "int": int, "float": float}.get(str(f.type).split(" ")[0], None)
        if f.name == "betas":
            p.add_argument("--betas", type=float, nargs=2, default=None)
        else:
            p.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, type=kind or str, default=None)
    return p


def _bool(text: str) -> bool:
    if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return text.lower() in ("true", "1", "yes")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    overrides = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)
                 if f.name != "regime" and getattr(args, f.name) is not None}
    try:
        cfg = config_from_params(args.regime, args.scale, overrides)
        paths = RunPaths.for_scale(args.scale, args.runs)
        out = Path(args.out) if args.out else paths.models / cfg.run_name()
        record = train(cfg, out, paths, progress=not args.quiet)
    except (TrainingError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", 0)) == 0:
        print(json.dumps({"out": str(out), **record}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
