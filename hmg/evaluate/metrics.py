"""The paper's motion-prediction metrics and the study's uncertainty: FID, ADE, FDE, DIV, durability,
bootstrap intervals (hmg.evaluate.inference).

Conventions (stated in every table that uses them):
* FID: squared Fréchet distance (pytorch-fid's convention) between Gaussians fitted to features of
  32-step observation windows, the features being the mean over the window of the hidden state after
  block `layer` (default: the middle block) of the pretrained observation GPT.
* ADE / FDE: per control step, the L2 norm of the 56 joint-angle differences (radians) to the
  reference; ADE averages it over the steps after the prompt, FDE takes the last step. Episodes of
  models compared with each other are cut to the steps that all of them have.
* DIV: two independent seeded draws of n feature vectors; the mean Euclidean distance of the pairs.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import scipy.linalg
import torch

from hmg.evaluate.inference import bootstrap_ci
from hmg.mocapact.layout import CONTEXT, CONTROL_TIMESTEP


class MetricError(ValueError):
    pass


# -- Fréchet distance -----------------------------------------------------------------------------------
def frechet_distance(mu1, sigma1, mu2, sigma2, eps: float = 1e-6) -> float:
    """‖μ₁−μ₂‖² + Tr Σ₁ + Tr Σ₂ − 2 Tr √(Σ₁Σ₂): non-finite square root → retry with ε on the diagonals;
    an imaginary part above 1e-3 on the diagonal → error."""
    mu1, mu2 = np.atleast_1d(mu1).astype(np.float64), np.atleast_1d(mu2).astype(np.float64)
    sigma1, sigma2 = np.atleast_2d(sigma1).astype(np.float64), np.atleast_2d(sigma2).astype(np.float64)
    if mu1.shape != mu2.shape or sigma1.shape != sigma2.shape or sigma1.shape != (len(mu1), len(mu1)):
        raise MetricError(
            f"Fréchet distance: means {mu1.shape}, {mu2.shape} and covariances {sigma1.shape}, "
            f"{sigma2.shape} do not match"
        )
    diff = mu1 - mu2
    covmean = _sqrtm(sigma1 @ sigma2)
    if not np.isfinite(covmean).all():
        offset = np.eye(len(mu1)) * eps
        covmean = _sqrtm((sigma1 + offset) @ (sigma2 + offset))
    if np.iscomplexobj(covmean):
        if not np.allclose(np.diagonal(covmean).imag, 0, atol=1e-3):
            raise MetricError(f"Fréchet distance: imaginary component {np.max(np.abs(covmean.imag)):.3g} in √(Σ₁Σ₂)")
        covmean = covmean.real
    return float(diff @ diff + np.trace(sigma1) + np.trace(sigma2) - 2 * np.trace(covmean))


def _sqrtm(a: np.ndarray) -> np.ndarray:
    result = scipy.linalg.sqrtm(a)  # SciPy < 1.16 may return (sqrtm, error): take the first
    return result[0] if isinstance(result, tuple) else result


def gaussian(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    features = np.asarray(features, dtype=np.float64)
    if features.ndim != 2 or len(features) <= features.shape[1]:
        raise MetricError(f"FID needs more feature vectors than dimensions, got {features.shape}")
    return features.mean(axis=0), np.cov(features, rowvar=False)


def fid(generated: np.ndarray, real: np.ndarray) -> float:
    return frechet_distance(*gaussian(generated), *gaussian(real))


# -- features ---------------------------------------------------------------------------------------------
def observation_windows(records: list[dict], skip: int = CONTEXT, stride: int = CONTEXT // 2) -> np.ndarray:
    """32-step windows of each episode's observations after the first `skip` steps (the prompt)."""
    out = []
    for r in records:
        obs = r["observations"][skip:]
        out.extend(obs[s : s + CONTEXT] for s in range(0, len(obs) - CONTEXT + 1, stride))
    return np.array(out, dtype=np.float32).reshape(-1, CONTEXT, r["observations"].shape[1] if records else 206)


@torch.no_grad()
def gpt_features(model, windows: np.ndarray, layer: int | None = None, batch: int = 512) -> np.ndarray:
    """Mean over the window of the hidden state after block `layer` (1-based; default the middle one)."""
    if model.head_kind != "observation":
        raise MetricError(
            f"FID features come from the pretrained observation model; this one has an {model.head_kind} head"
        )
    n_layer = model.config.n_layer
    layer = max(n_layer // 2, 1) if layer is None else layer
    if not 1 <= layer <= n_layer:
        raise MetricError(f"feature layer {layer} is out of range: the model has blocks 1..{n_layer}")
    model.eval()
    out = [
        model.trunk(torch.from_numpy(windows[i : i + batch]), upto=layer).mean(dim=1).numpy()
        for i in range(0, len(windows), batch)
    ]
    return np.concatenate(out) if out else np.zeros((0, model.config.n_embd), np.float32)


# -- diversity ---------------------------------------------------------------------------------------------
def diversity(features: np.ndarray, n: int = 200, seed: int = 0) -> float:
    features = np.asarray(features, dtype=np.float64)
    if features.ndim != 2 or len(features) < n:
        raise MetricError(f"DIV needs at least n = {n} feature vectors, got {len(features)}")
    rng = np.random.default_rng(seed)
    first, second = rng.choice(len(features), n, replace=False), rng.choice(len(features), n, replace=False)
    return float(np.linalg.norm(features[first] - features[second], axis=1).mean())


# -- displacement errors ------------------------------------------------------------------------------------
def displacement(joints: np.ndarray, reference: np.ndarray, prompt: int, horizon: int | None = None):
    """(ADE, FDE) over steps prompt+1 .. horizon (default: the episode's last step)."""
    err = np.linalg.norm(np.asarray(joints, np.float64) - np.asarray(reference, np.float64), axis=1)
    end = len(err) - 1 if horizon is None else min(horizon, len(err) - 1)
    if end <= prompt:
        return np.nan, np.nan
    return float(err[prompt + 1 : end + 1].mean()), float(err[end])


def aligned_displacement(records_by_model: dict[str, list[dict]], prompt: int = CONTEXT) -> dict[str, np.ndarray]:
    """Per model, (episodes, 2) ADE/FDE with every episode cut to the steps that all models have on the
    same prompt (the same behaviour and start; a model trained with several seeds has one episode per seed)."""
    keyed = {m: {} for m in records_by_model}
    for m, recs in records_by_model.items():
        for r in recs:
            keyed[m].setdefault((r["clip"], r["episode"]), []).append(r)
    common = sorted(set.intersection(*(set(k) for k in keyed.values())))
    out = {m: [] for m in keyed}
    for key in common:
        horizon = min(len(r["joints"]) - 1 for m in keyed for r in keyed[m][key])
        for m in keyed:
            out[m] += [displacement(r["joints"], r["reference_joints"], prompt, horizon) for r in keyed[m][key]]
    return {m: np.array(v, dtype=np.float64).reshape(-1, 2) for m, v in out.items()}


# -- continuation: does the policy go on with the prompted behaviour? ---------------------------------------
JOINT_GROUPS = {
    "legs": ("femur", "tibia", "foot", "toes"),
    "spine": ("lowerback", "upperback", "thorax"),
    "neck and head": ("neck", "head"),
    "arms": ("clavicle", "humerus", "radius", "wrist", "hand", "fingers", "thumb"),
}


def joint_groups(joint_names) -> dict[str, np.ndarray]:
    """Indices of the 56 joints per body part, from the walker's joint names."""
    groups = {
        g: np.array([i for i, n in enumerate(joint_names) if any(k in n for k in keys)])
        for g, keys in JOINT_GROUPS.items()
    }
    if sum(len(v) for v in groups.values()) != len(joint_names):
        raise MetricError(f"joint groups cover {sum(len(v) for v in groups.values())} of {len(joint_names)} joints")
    return groups


def continuation_error(
    records: list[dict], steps: int, groups: dict[str, np.ndarray], prompt: int = CONTEXT
) -> np.ndarray:
    """(episodes, 1 + groups): mean |q - q_ref| (rad) over the `steps` control steps after the prompt,
    over all joints and per group. An episode that ends earlier counts the steps it has (nan if none)."""
    out = []
    for r in records:
        err = np.abs(np.asarray(r["joints"], np.float64) - np.asarray(r["reference_joints"], np.float64))
        window = err[prompt + 1 : prompt + 1 + steps]
        if not len(window):
            out.append([np.nan] * (1 + len(groups)))
            continue
        out.append([window.mean()] + [window[:, idx].mean() for idx in groups.values()])
    return np.array(out, dtype=np.float64).reshape(-1, 1 + len(groups))


# -- durability ---------------------------------------------------------------------------------------------
def mean_length_per_clip(records: list[dict]) -> dict[str, float]:
    by_clip: dict[str, list[float]] = {}
    for r in records:
        by_clip.setdefault(r["clip"], []).append(r["length"] * CONTROL_TIMESTEP)
    return {c: float(np.mean(v)) for c, v in by_clip.items()}


def durability(a: list[dict], b: list[dict], margin_s: float = 6.0) -> dict:
    """The paper's durability comparison: over behaviours, how often A's mean episode length exceeds
    B's by at least `margin_s` seconds and the mean of those differences; and the reverse."""
    la, lb = mean_length_per_clip(a), mean_length_per_clip(b)
    clips = sorted(set(la) & set(lb))
    diff = np.array([la[c] - lb[c] for c in clips])
    a_wins, b_wins = diff[diff >= margin_s], -diff[diff <= -margin_s]
    return {
        "behaviours": len(clips),
        "a_longer": int(len(a_wins)),
        "a_longer_mean_s": float(a_wins.mean()) if len(a_wins) else float("nan"),
        "b_longer": int(len(b_wins)),
        "b_longer_mean_s": float(b_wins.mean()) if len(b_wins) else float("nan"),
    }


def seconds(records: list[dict]) -> np.ndarray:
    """Episode lengths in seconds, prompt included."""
    return np.array([r["length"] for r in records]) * CONTROL_TIMESTEP


# -- tables ---------------------------------------------------------------------------------------------------
def length_summary(records_by_model: dict[str, list[dict]], seed: int = 0):
    """Per model: episodes, mean episode length (s) with its bootstrap 95 % interval, share capped."""
    rows = []
    for model, records in records_by_model.items():
        lengths = seconds(records)
        lo, hi = bootstrap_ci(lengths, seed=seed)
        rows.append(
            {
                "model": model,
                "episodes": len(records),
                "mean length (s)": lengths.mean(),
                "95% CI": f"[{lo:.2f}, {hi:.2f}]",
                "median (s)": float(np.median(lengths)),
                "reached the cap": float(np.mean([r["capped"] for r in records])),
            }
        )
    return pd.DataFrame(rows)


def durability_table(records_by_model: dict[str, list[dict]], pairs: list[tuple[str, str]], margin_s: float = 6.0):
    """The paper's "Motion Generation Durability" table for (A, B) pairs."""
    rows = []
    for a, b in pairs:
        d = durability(records_by_model[a], records_by_model[b], margin_s)
        rows.append(
            {
                "A": a,
                "B": b,
                "behaviours": d["behaviours"],
                f"A longer by ≥ {margin_s:g} s": d["a_longer"],
                "mean difference (s)": d["a_longer_mean_s"],
                f"B longer by ≥ {margin_s:g} s": d["b_longer"],
                "mean difference B (s)": d["b_longer_mean_s"],
            }
        )
    return pd.DataFrame(rows)


def prediction_scores(
    records_by_model: dict[str, list[dict]],
    real: list[dict],
    feature_model,
    layer: int | None = None,
    div_n: int = 200,
    replications: int = 20,
    bootstrap: int = 200,
    seed: int = 0,
):
    """The "Motion Prediction Scores" table: FID, ADE, FDE and DIV per model, and the Real row (the
    expert continuing after the same prompts). FID: bootstrap over episodes; ADE/FDE: bootstrap over
    episodes after cutting every model's episode to the common steps; DIV: mean ± 1.96 std/√20 over
    20 seeded replications."""
    real_windows = observation_windows(real)
    real_features = gpt_features(feature_model, real_windows, layer)
    displacement_by_model = aligned_displacement({**records_by_model, "Real": real})
    rows = []
    for model, records in [*records_by_model.items(), ("Real", real)]:
        per_episode = [gpt_features(feature_model, observation_windows([r]), layer) for r in records]
        features = np.concatenate(per_episode) if per_episode else np.zeros((0, 1))
        row = {"model": model, "windows": len(features)}
        if model != "Real":
            row["FID"] = fid(features, real_features) if len(features) > features.shape[1] else np.nan
            rng = np.random.default_rng(seed)
            boots = []
            for _ in range(bootstrap if np.isfinite(row["FID"]) else 0):
                pick = rng.integers(0, len(per_episode), len(per_episode))
                sample = np.concatenate([per_episode[i] for i in pick])
                if len(sample) > sample.shape[1]:
                    boots.append(fid(sample, real_features))
            row["FID 95% CI"] = f"[{np.quantile(boots, 0.025):.3g}, {np.quantile(boots, 0.975):.3g}]" if boots else ""
        ade_fde = displacement_by_model[model]
        for j, name in enumerate(("ADE", "FDE")):
            row[name] = float(np.nanmean(ade_fde[:, j])) if len(ade_fde) else np.nan
            lo, hi = bootstrap_ci(ade_fde[:, j], seed=seed) if len(ade_fde) else (np.nan, np.nan)
            row[f"{name} 95% CI"] = f"[{lo:.3g}, {hi:.3g}]"
        if len(features) >= div_n:
            divs = [diversity(features, div_n, seed + k) for k in range(replications)]
            row["DIV"] = float(np.mean(divs))
            row["DIV ± (95%)"] = float(1.96 * np.std(divs) / np.sqrt(replications))
        else:
            row["DIV"], row["DIV ± (95%)"] = np.nan, np.nan
        rows.append(row)
    return pd.DataFrame(rows)


PAPER_PAIRS = (("HMG", "MoCapAct-Large"), ("HMG", "MoCapAct-Small"), ("MoCapAct-Large", "MoCapAct-Small"))
CONVENTIONS = (
    "FID: squared Fréchet distance between Gaussians of GPT features (mean over each 32-step "
    "observation window of the hidden state after the middle block of the pretrained observation "
    "model), generated windows after the prompt vs the expert's (Real). ADE/FDE: L2 norm of the 56 "
    "joint-angle errors (rad) to the reference per step, averaged over the steps after the prompt / "
    "at the last step, every model's episode cut to the steps that all models have. DIV: mean "
    "Euclidean distance of 200 random feature pairs, mean ± 95 % over 20 replications."
)


# -- the stress protocol ----------------------------------------------------------------------------------------
def survival_curve(records: list[dict], max_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(seconds, share of episodes not yet fallen) at every control step up to `max_steps`."""
    steps = np.arange(max_steps + 1)
    fell_at = np.array([r["length"] if r["fell"] else np.inf for r in records], dtype=np.float64)
    alive = (fell_at[None, :] > steps[:, None]).mean(axis=1) if len(records) else np.full(len(steps), np.nan)
    return steps * CONTROL_TIMESTEP, alive


def survived(records: list[dict]) -> np.ndarray:
    """1 for an episode that did not fall before its cap, else 0."""
    return np.array([0.0 if r["fell"] else 1.0 for r in records])
