"""One training loop for the paper's three regimes: pretrain (observations -> next observation),
finetune (the pretrained trunk with a new action head) and scratch (the baselines).

    python -m hmg train pretrain --scale default              # Large, observations only
    python -m hmg train finetune --scale default --init DIR   # new action head, trained on Small
    python -m hmg train scratch  --scale default --data small # the baselines (also --data large)
    torchrun --nproc_per_node=N -m hmg train ...              # the same, data-parallel (DDP)

Pretraining regresses the next step's normalised observation with MSE: the paper calls its loss a
cross-entropy, which has no meaning for continuous targets. A run writes `config.json`, a JSONL log and
checkpoints (`last.pt` at an interval and at the end, `best.pt` by validation MSE, and with
`snapshot_from` the weights at log-spaced steps) into its directory. With `patience` a run stops when
its validation MSE has not improved for that many validations (early stopping; `steps` is the cap),
and its record says which ended it. Rerunning the same command resumes from `last.pt` and ends with
the same weights as an uninterrupted run. Batches are a pure function of (seed, step), so the data
position is the step.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm.auto import tqdm

from hmg.config import TrainConfig
from hmg.config.train import STOPPING_FIELDS
from hmg.io import read_jsonl, reclaim_temporaries, write_json, write_text
from hmg.learn.checkpoint import (
    TrainingError,
    is_snapshot,
    load_checkpoint,
    model_from_checkpoint,
    resolve_checkpoint,
    save_checkpoint,
    snapshot_path,
)
from hmg.learn.model import GPT, preset
from hmg.learn.step import (
    NonFiniteLoss,
    World,
    batch_indices,
    init_world,
    learning_rate,
    mixed_precision,
    train_step,
    validate,
)
from hmg.learn.stopping import StoppingRule
from hmg.mocapact.cache import WindowDataset, build_cache, normalisation_stats, remove_made
from hmg.mocapact.dataset import read_split
from hmg.mocapact.h5 import DataError
from hmg.mocapact.observations import ObservationSetMismatch, check_same_set
from hmg.paths import RunPaths


def check_normalisation(ckpt_path: Path, mean: np.ndarray, var: np.ndarray, model: GPT, data: str) -> None:
    """A pretrained trunk only fits data of the same kind: the statistics must broadly agree."""
    cm, cv = model.obs_mean.numpy(), model.obs_var.numpy()
    if cm.shape != mean.shape:
        raise TrainingError(f"{ckpt_path}: observation size {cm.shape[0]} does not match the data's {mean.shape[0]}")
    std = np.sqrt(np.maximum(np.maximum(cv, var), 1e-6))
    off = np.abs(cm - mean) / std > 1.0
    if off.mean() > 0.05:
        raise TrainingError(
            f"{ckpt_path}: its observation normalisation does not match {data} "
            f"({off.sum()} of {len(off)} dims differ by more than one std)"
        )


# -- the run ------------------------------------------------------------------------------------------
def train(cfg: TrainConfig, out: str | os.PathLike, paths: RunPaths, progress: bool = True) -> dict:
    """Train (or resume) one run into `out`; returns the final record."""
    world = init_world()
    torch.set_num_threads(cfg.threads)
    if world.device.type == "cpu":
        torch.use_deterministic_algorithms(True)
    out = Path(out)
    if world.main:  # the run owns its directory: what a killed run of it left goes first
        reclaim_temporaries(out)
    data_dir = Path(cfg.data) if Path(cfg.data).is_dir() else paths.dataset(cfg.data)
    if not data_dir.is_dir():
        raise DataError(
            f"data: {cfg.data!r}: {data_dir} is not a directory, expected small or large (the scale's "
            "collected sets, make data) or a MoCapAct-layout directory"
        )
    torch.manual_seed(cfg.seed)  # initial weights (and a fine-tuned run's new head) follow the seed
    model = initial_model(cfg, data_dir).to(world.device)  # first: a bad --init fails before the cache is built
    train_set, val_set = datasets(cfg, data_dir, paths.cache, world, progress)
    for windows in (train_set, val_set):
        check_same_set(model.config.observations, windows.observations, cfg.name, str(windows.cache))
    optimizer = model.optimizer(cfg.lr, cfg.weight_decay, cfg.betas)
    run = Run(cfg, out, world, model, optimizer, _stored(cfg, out))
    if run.last.exists():
        finished = run.resume()
        if finished is not None:
            return finished
    elif world.main:
        write_json(
            out / "config.json",
            {
                "train": run.stored,
                "model": model.architecture(),
                "parameters": model.n_params(),
                "world_size": world.size,
                "train_windows": len(train_set),
                "val_windows": len(val_set),
            },
            indent=2,
        )
    final = run.loop(train_set, val_set, progress)
    if world.size > 1:
        dist.barrier()
        dist.destroy_process_group()
    return final


def cache_workers(n_files: int) -> int:
    """Processes that build a window cache: the release's hundreds of clip files in parallel (the same
    bytes for any number), a few files in this process, where starting workers costs more than it saves."""
    return min(os.cpu_count() or 1, 8) if n_files >= 64 else 1


def datasets(
    cfg: TrainConfig, data_dir: Path, cache_dir: Path, world: World, progress: bool
) -> tuple[WindowDataset, WindowDataset]:
    """The training and validation windows of a run, through the window cache (built by one process)."""
    train_clips = read_split(data_dir, "train")
    val_clips = read_split(data_dir, "val")
    target = "next_obs" if cfg.regime == "pretrain" else "actions"
    if world.main:  # one process builds the cache, the others then find it
        made = []
        try:
            for clips, fraction in ((train_clips, cfg.fraction), (val_clips, 1.0)):
                build_cache(
                    data_dir, cache_dir, clips, fraction, progress, made, cache_workers(len(clips)), cfg.observations
                )
        except DataError:  # a run refused for its data leaves no cache behind
            remove_made(made)
            raise
    if world.size > 1:
        dist.barrier()
    train_set = WindowDataset(
        build_cache(data_dir, cache_dir, train_clips, cfg.fraction, progress=False, observations=cfg.observations),
        target,
        upsample=cfg.upsample,
    )
    val_set = WindowDataset(
        build_cache(data_dir, cache_dir, val_clips, 1.0, progress=False, observations=cfg.observations), target
    )
    return train_set, val_set


def initial_model(cfg: TrainConfig, data_dir: Path) -> GPT:
    """A new GPT with the data's normalisation, or, to fine-tune, the pretrained one with a new action head."""
    overrides = {} if cfg.dropout is None else {"dropout": cfg.dropout}
    if cfg.context is not None:
        overrides["block_size"] = cfg.context
    mean, var = normalisation_stats(data_dir, observations=cfg.observations)
    if cfg.regime != "finetune":
        model = GPT(preset(cfg.preset, observations=cfg.observations, **overrides), cfg.head)
        model.set_normalisation(mean, np.maximum(var, cfg.obs_var_floor))
        return model
    init = resolve_checkpoint(cfg.init)
    model = model_from_checkpoint(init)
    if model.head_kind != "observation":
        raise TrainingError(f"{init}: expected a pretraining checkpoint (observation head), got {model.head_kind}")
    try:
        check_same_set(
            model.config.observations, cfg.observations, str(init), f"this run (observations: {cfg.observations})"
        )
    except ObservationSetMismatch as e:
        raise TrainingError(str(e)) from None
    if overrides:
        model = _with_config(model, dataclasses.replace(model.config, **overrides))
    check_normalisation(init, mean, var, model, str(data_dir))
    model.swap_head("action")
    model.freeze(cfg.freeze)
    return model


@dataclass
class Run:
    """A run's state between steps: what a checkpoint saves and a resumed run restores."""

    cfg: TrainConfig
    out: Path
    world: World
    model: GPT
    optimizer: torch.optim.Optimizer
    stored: dict
    """The configuration as the run's files store it."""
    step: int = 0
    best: tuple[float, int] = (math.inf, -1)
    """(best validation MSE, its step)."""
    validations: list[tuple[int, float]] = dataclasses.field(default_factory=list)
    """(step, validation MSE) so far: what the stopping rule decides on (a resumed run reads them from its log)."""

    @property
    def last(self) -> Path:
        return self.out / "last.pt"

    @property
    def log(self) -> Path:
        return self.out / "log.jsonl"

    def resume(self) -> dict | None:
        """Restore `last.pt`; the final record if the run had finished."""
        ckpt = load_checkpoint(self.last)
        stored = ckpt["train_config"]
        if not _same_run({**stored, "steps": self.cfg.steps}, asdict(self.cfg), self.out):
            raise TrainingError(
                f"{self.last}: this directory holds a run with another configuration; "
                "choose another output directory or delete it"
            )
        reopened = stored["steps"] != self.cfg.steps and self._take_new_cap(ckpt)
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.step, self.best = ckpt["step"], tuple(ckpt["best"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        if not ckpt.get("done") or reopened:
            return None
        # finished: nothing to train (delete the directory to train again)
        if self.world.main and not (self.out / "record.json").exists():
            _write_record(self.out, ckpt["record"])
        return ckpt["record"]

    def _take_new_cap(self, ckpt: dict) -> bool:
        """A run whose cap changed since `ckpt`: the same run under its new cap (with a constant rate the cap
        changes none of the steps before it), or refused. True: a run that ended at its old cap goes on (the
        calibration's watch, lengthened)."""
        stopped = (ckpt.get("record") or {}).get("stopped")
        if stopped == "patience":
            return False  # it stopped before either cap
        if self.cfg.schedule != "constant" or ckpt["step"] > self.cfg.steps:
            raise TrainingError(
                f"{self.last}: this run is at step {ckpt['step']} of a {ckpt['train_config']['steps']}-step cap, "
                f"asked for {self.cfg.steps}; only a run with a constant rate can change its cap, and not below "
                "the steps it has done (choose another output directory or delete it)"
            )
        if self.world.main:  # the run is not finished any more: its completion marker goes
            (self.out / "record.json").unlink(missing_ok=True)
            _update_config(self.out, self.stored)
        return stopped == "cap"

    def patience_ran_out(self) -> bool:
        """Early stopping: the run has waited long enough since its best validation (hmg.learn.stopping). Decided
        at a validation only: the rule reads every validation so far, and the loop asks at every step."""
        just_validated = bool(self.validations) and self.validations[-1][0] == self.step
        return just_validated and stopping_rule(self.cfg).stops(self.validations)

    def checkpoint(self, path: Path, done: bool = False, record: dict | None = None, weights_only: bool = False):
        """Save the run's state to `path` (`weights_only`: what a policy needs, without the optimiser)."""
        if not self.world.main:
            return
        model = {
            "train_config": self.stored,
            "model_config": asdict(self.model.config),
            "head": self.model.head_kind,
            "model": self.model.state_dict(),
            "step": self.step,
        }
        if weights_only:
            save_checkpoint(path, model)
            return
        save_checkpoint(
            path,
            {
                **model,
                "optimizer": self.optimizer.state_dict(),
                "best": list(self.best),
                "rng": {"torch": torch.get_rng_state()},
                "data_position": {"step": self.step, "batches": "numpy default_rng([seed, step])"},
                "done": done,
                "record": record,
            },
        )

    def loop(self, train_set: WindowDataset, val_set: WindowDataset, progress: bool) -> dict:
        """Train from the current step to the last; validate, log and checkpoint on the way."""
        cfg, world, model, optimizer = self.cfg, self.world, self.model, self.optimizer
        if world.main:
            _truncate_log(self.log, self.step)
            self.validations = [(e["step"], e["val_mse"]) for e in _log_lines(self.log) if "val_mse" in e]
        if world.size > 1:
            shared = [self.validations]
            dist.broadcast_object_list(shared, src=0)
            self.validations = shared[0]
        net = model if world.size == 1 else torch.nn.parallel.DistributedDataParallel(model)
        if cfg.compile:
            net = torch.compile(net)
        autocast = mixed_precision(world.device)
        bar = tqdm(total=cfg.steps, initial=self.step, desc=cfg.name, disable=not (progress and world.main))
        t0, samples = time.perf_counter(), 0
        wall0 = time.perf_counter() - _wall(self.log)  # a resumed run's clock goes on
        model.train()
        while self.step < cfg.steps and not self.patience_ran_out():
            step = self.step
            if cfg.head_first:  # LP-FT: the trunk's gradients stay None, so AdamW leaves it as it is
                model.freeze("trunk" if step < cfg.head_first else cfg.freeze)
            torch.manual_seed(cfg.seed * 1_000_003 + step * 1009 + world.rank)  # dropout: a function of the step
            for group in optimizer.param_groups:
                group["lr"] = learning_rate(cfg, step)
            obs, tgt = (
                torch.from_numpy(a).to(world.device, non_blocking=True)
                for a in train_set.batch(batch_indices(cfg, step, len(train_set), world))
            )
            try:
                loss, mse = train_step(net, model, optimizer, cfg, obs, tgt, autocast)
            except NonFiniteLoss as e:
                raise TrainingError(
                    f"{cfg.name}: loss is {e.loss} at step {step}; the last good "
                    f"checkpoint is {self.last if self.last.exists() else '(none yet)'}"
                ) from None
            self.step += 1
            step = self.step
            samples += cfg.batch_size
            bar.update(1)
            record = None
            if step % cfg.val_interval == 0 or step == cfg.steps or is_snapshot(cfg, step):
                val = validate(model, cfg, val_set, world) if world.main else math.nan
                record = {"val_mse": val}
                self.validations.append((step, val))
                if world.main and val < self.best[0]:
                    self.best = (val, step)
                    self.checkpoint(self.out / "best.pt")
                if world.size > 1:  # every process stops early at the same step: rank 0's validations decide
                    shared = [self.best, self.validations]
                    dist.broadcast_object_list(shared, src=0)
                    self.best, self.validations = tuple(shared[0]), shared[1]
                if is_snapshot(cfg, step):
                    self.checkpoint(snapshot_path(self.out, step), weights_only=True)
            if step % cfg.log_interval == 0 or record is not None:
                elapsed = time.perf_counter() - t0
                line = {
                    "step": step,
                    "train_loss": loss.item(),
                    "train_mse": mse.item(),
                    "lr": learning_rate(cfg, step - 1),
                    "samples_per_s": samples / max(elapsed, 1e-9),
                    "wall_s": time.perf_counter() - wall0,
                    **(record or {}),
                }
                if world.main:
                    with open(self.log, "a") as f:
                        f.write(json.dumps(line) + "\n")
                    bar.set_postfix(
                        loss=f"{line['train_loss']:.4g}", **({"val": f"{record['val_mse']:.4g}"} if record else {})
                    )
                t0, samples = time.perf_counter(), 0
            if step % cfg.checkpoint_interval == 0 and step < cfg.steps:
                self.checkpoint(self.last)
        bar.close()
        final = {
            "run": cfg.name,
            "steps": self.step,
            "best_val_mse": self.best[0],
            "best_step": self.best[1],
            "stopped": "patience" if self.patience_ran_out() else "cap",
            "parameters": model.n_params(),
            "wall_s": _wall(self.log),
        }
        self.checkpoint(self.last, done=True, record=final)
        if world.main:
            _write_record(self.out, final)
        return final


def stopping_rule(cfg: TrainConfig) -> StoppingRule:
    return StoppingRule.of({f: getattr(cfg, f) for f in STOPPING_FIELDS}, cfg.val_interval)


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


def _update_config(out: Path, stored: dict) -> None:
    config = json.loads((out / "config.json").read_text())
    write_json(out / "config.json", config | {"train": stored}, indent=2)


def _write_record(out: Path, record: dict) -> None:
    """The run's completion marker (a Make target)."""
    write_json(out / "record.json", record, indent=2)


def _with_config(model: GPT, config) -> GPT:
    new = GPT(config, model.head_kind)
    new.load_state_dict(model.state_dict())
    return new


def _truncate_log(path: Path, step: int) -> None:
    """Drop log lines past the step we resume from (and a last line that a kill cut short), so the log
    reads as one uninterrupted run."""
    if path.exists():
        write_text(path, "".join(json.dumps(line) + "\n" for line in read_jsonl(path) if line["step"] <= step))


def _log_lines(log_path: Path) -> list[dict]:
    return read_jsonl(log_path) if log_path.exists() else []


def _wall(log_path: Path) -> float:
    lines = _log_lines(log_path)
    return lines[-1]["wall_s"] if lines else 0.0
