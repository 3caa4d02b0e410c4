"""Training throughput: samples/s and model-FLOP utilisation, ours against MoCapAct's way of training.

Ours: windows from the cache (`hmg.mocapact.cache`), attention through `scaled_dot_product_attention`.
Reference, written the way MoCapAct trains: the same GPT with an explicit masked softmax, and windows
read one sample at a time from the HDF5 files by a torch DataLoader (one worker). Both run the same
model, batch, optimiser and number of torch threads in the same process. MFU = 6 · N · tokens per
second over the peak matmul FLOP/s measured here and now.
"""

from __future__ import annotations

import math
import tempfile
import time

import h5py
import numpy as np
import torch
import torch.nn.functional as F

from hmg.learn.model import GPT, CausalSelfAttention, preset
from hmg.mocapact import h5
from hmg.mocapact.cache import WindowDataset, build_cache
from hmg.mocapact.dataset import describe, read_split
from hmg.mocapact.layout import CONTEXT


def peak_matmul_flops(n: int = 2048, seconds: float = 3.0) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    count, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        a @ b
        count += 1
    return 2 * n**3 * count / (time.perf_counter() - t0)


def explicit_attention(self: CausalSelfAttention, x: torch.Tensor) -> torch.Tensor:
    """MoCapAct's attention as written there: an explicit causal-masked softmax."""
    B, T, C = x.shape
    h = self.n_head
    k = self.key(x).view(B, T, h, C // h).transpose(1, 2)
    q = self.query(x).view(B, T, h, C // h).transpose(1, 2)
    v = self.value(x).view(B, T, h, C // h).transpose(1, 2)
    att = (q @ k.transpose(-2, -1)) * (1.0 / math.sqrt(C // h))
    mask = torch.tril(torch.ones(T, T, device=x.device))
    att = F.dropout(att.masked_fill(mask == 0, float("-inf")).softmax(dim=-1), self.attn_pdrop, self.training)
    return self.resid_drop(self.proj((att @ v).transpose(1, 2).reshape(B, T, C)))


class HDF5Windows(torch.utils.data.Dataset):
    """MoCapAct's ExpertDataset access pattern: one window per __getitem__, sliced from the file."""

    def __init__(self, data_dir, clips):
        self.windows = []
        for info in describe(data_dir, clips, check_episodes=False):
            for s in info.snippets:
                for i, T in enumerate(s.lengths):
                    self.windows += [(str(info.path), s.name, i, start) for start in range(max(T - CONTEXT + 1, 0))]
        self.files = {}

    def __len__(self):
        return len(self.windows)

    def __getitem__(self, i):
        path, snippet, episode, s = self.windows[i]
        if path not in self.files:
            f = h5py.File(path, "r")
            self.files[path] = (f, h5.read_gpt_columns(f, path))
        f, cols = self.files[path]
        obs = f[f"{snippet}/{episode}/observations/proprioceptive"][s : s + CONTEXT][:, cols]
        act = f[f"{snippet}/{episode}/mean_actions"][s : s + CONTEXT]
        return torch.from_numpy(obs.astype(np.float32)), torch.from_numpy(act)


def _steps_per_s(model, batches, n_steps: int) -> float:
    opt = model.optimizer(1e-4, 0.1, (0.9, 0.95))
    it = iter(batches)
    for i in range(n_steps + 2):
        if i == 2:  # two warm-up steps
            t0 = time.perf_counter()
        obs, act = next(it)
        loss = F.mse_loss(model(obs), act)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    return n_steps / (time.perf_counter() - t0)


def bench_training(data_dir, preset_name: str, batch_size: int, n_steps: int, peak: float, cache_dir) -> dict:
    clips = read_split(data_dir, "train")
    windows = WindowDataset(build_cache(data_dir, cache_dir, clips, progress=False))
    rng = np.random.default_rng(0)

    def ours():
        while True:
            yield tuple(torch.from_numpy(a) for a in windows.batch(rng.integers(0, len(windows), batch_size)))

    reference_data = torch.utils.data.DataLoader(
        HDF5Windows(data_dir, clips),
        batch_size=batch_size,
        shuffle=True,
        num_workers=1,
        generator=torch.Generator().manual_seed(0),
    )
    torch.manual_seed(0)
    model = GPT(preset(preset_name), "action")
    ours_sps = _steps_per_s(model, ours(), n_steps)
    original = CausalSelfAttention.forward
    CausalSelfAttention.forward = explicit_attention
    try:
        ref_sps = _steps_per_s(model, iter(reference_data), n_steps)
    finally:
        CausalSelfAttention.forward = original
    tokens = batch_size * CONTEXT
    flops = 6 * model.n_params() * tokens
    return {
        "preset": preset_name,
        "parameters": model.n_params(),
        "batch_size": batch_size,
        "samples_per_s": round(ours_sps * batch_size, 1),
        "mfu": round(ours_sps * flops / peak, 3),
        "reference_samples_per_s": round(ref_sps * batch_size, 1),
        "reference_mfu": round(ref_sps * flops / peak, 3),
        "speedup": round(ours_sps / ref_sps, 2),
    }


def bench_all_training(data_dir, threads: int = 1) -> dict:
    """The micro and the paper preset, each ours against the reference, with `threads` torch threads."""
    torch.set_num_threads(threads)
    peak = peak_matmul_flops()
    with tempfile.TemporaryDirectory(prefix="hmg-bench-") as cache:
        results = [
            bench_training(data_dir, "micro", 64, 20, peak, cache),
            bench_training(data_dir, "paper", 16, 3, peak, cache),
        ]
    return {"threads": threads, "peak_matmul_gflops": round(peak / 1e9, 1), "training": results}
