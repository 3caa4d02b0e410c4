"""MoCapAct's released clip experts, loaded with torch and numpy alone (docs/mocapact-experts.md).

An expert is a PPO policy saved by stable-baselines3 (SB3): `<snippet>/clip_info.json` and
`<snippet>/eval_rsi/model/{best_model.zip, vecnormalize.pkl}`. We read three things and run none of
the code the files name: the MLP's weights (`policy.pth`, `torch.load(weights_only=True)`), its
architecture (the JSON-native fields of the zip's `data`), and the observation statistics (the
VecNormalize pickle, through an unpickler that maps SB3's and gym's classes to plain records and
refuses every other global). The deterministic action is MoCapAct's: the observables of
TIME_INDEX_OBSERVABLES in that order, `(x - mean) / sqrt(var + 1e-8)` without clipping, the policy
MLP and `action_net`, clipped to the action space [-1, 1].

Every missing file, member or key, wrong shape or foreign global raises `DataError` naming the file,
the key and what was expected.
"""

from __future__ import annotations

import collections
import io
import json
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from hmg.mocapact.h5 import DataError, bad, check_finite, parse_snippet
from hmg.mocapact.layout import ACT_DIM, GPT_OBSERVABLES, OBS_DIM, PREFIX

# MoCapAct's TIME_INDEX_OBSERVABLES, the order the experts read: its BASE_OBSERVABLES, then the time
# index. The GPT's vector is BASE_OBSERVABLES, then body_height.
TIME_INDEX_OBSERVABLES = tuple(PREFIX + name for name, _ in GPT_OBSERVABLES[:-1]) + (PREFIX + "time_in_clip",)
NORM_EPS = 1e-8  # MoCapAct's features extractor adds this to the variance (SB3's default epsilon too)
MODEL_DIR = "eval_rsi/model"
KEYS_FIELD = "data/policy_kwargs/features_extractor_kwargs/observable_keys"
ACTIVATIONS = {"Tanh": nn.Tanh, "ReLU": nn.ReLU, "ELU": nn.ELU}
# A numpy scalar (e.g. a learning rate) in a .pth needs these beyond torch's own allow-list; numpy 1.x
# files name the scalar "numpy.core…", numpy 2 (environment.lock) "numpy._core…".
_SCALAR = np._core.multiarray.scalar
TORCH_ALLOWED = [_SCALAR, (_SCALAR, "numpy.core.multiarray.scalar"), np.dtype, np.dtypes.Float64DType]


def find_expert(expert_root: str | Path, clip_id: str, start: int, end: int) -> Path:
    """The expert directory of `clip_id` whose snippet covers frames [start, end] (MoCapAct's rule),
    the earliest-starting one where snippets overlap; `<root>/<snippet>` or `<root>/<clip>/<snippet>`."""
    root = Path(expert_root)
    if not root.is_dir():
        raise DataError(f"{root}: expert root is not a directory")
    found = []
    for parent in (root, root / clip_id):
        for d in sorted(parent.iterdir()) if parent.is_dir() else ():
            span = parse_snippet(d.name, clip_id) if d.is_dir() else None
            if span is not None:
                found.append((span, d))
    for (s0, e0), d in sorted(found, key=lambda f: (f[0], str(f[1]))):
        if s0 <= start and end <= e0:
            return d
    have = ", ".join(d.name for _, d in sorted(found, key=lambda f: f[0])) or "none"
    raise DataError(f"{root}: no expert of {clip_id} covers frames [{start}, {end}] (experts of that clip: {have})")


def time_in_clip(snippet_start: int, snippet_end: int, start_step, steps_since_start) -> np.ndarray:
    """dm_control's `walker/time_in_clip` in the expert's own snippet environment, as float32:
    (episode start offset + physics time) / snippet duration = (start − s0 + k) / (e0 − s0), where the
    episode began at clip frame `start_step` and has taken `steps_since_start` = k control steps."""
    k = np.asarray(steps_since_start, dtype=np.float64)
    return ((np.asarray(start_step) - snippet_start + k) / (snippet_end - snippet_start)).astype(np.float32)


class ClipExpert(nn.Module):
    """One snippet's deterministic policy: normalisation, the policy MLP and `action_net`."""

    def __init__(
        self,
        clip_id: str,
        start_step: int,
        end_step: int,
        columns: np.ndarray,
        mean: np.ndarray,
        std: np.ndarray,
        layers: list[tuple[torch.Tensor, torch.Tensor]],
        activation: type[nn.Module],
    ) -> None:
        super().__init__()
        self.clip_id, self.start_step, self.end_step = clip_id, start_step, end_step
        self.columns = columns  # expert feature i = column columns[i] of [gpt_obs | time_in_clip]
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))
        modules: list[nn.Module] = []
        for i, (w, b) in enumerate(layers):
            linear = nn.Linear(w.shape[1], w.shape[0])
            linear.weight.data.copy_(w), linear.bias.data.copy_(b)
            modules += [linear] if i == len(layers) - 1 else [linear, activation()]
        self.net = nn.Sequential(*modules).requires_grad_(False)

    def time_in_clip(self, start_step, steps_since_start) -> np.ndarray:
        """`walker/time_in_clip` for an episode that began at clip frame `start_step` (see `time_in_clip`)."""
        return time_in_clip(self.start_step, self.end_step, start_step, steps_since_start)

    def forward(self, expert_obs: torch.Tensor) -> torch.Tensor:
        """Raw expert observations (B, 206) in the expert's key order -> actions in [-1, 1]."""
        return self.net((expert_obs - self.mean) / self.std).clamp(-1.0, 1.0)

    def act(self, gpt_obs: np.ndarray, time_in_clip: np.ndarray) -> np.ndarray:
        """Deterministic actions (B, 56) float32 for GPT observations (B, 206) and time indices (B,) or
        one time index for every row."""
        obs = np.asarray(gpt_obs, dtype=np.float32)
        t = np.asarray(time_in_clip, dtype=np.float32)
        if obs.ndim != 2 or obs.shape[1] != OBS_DIM or t.shape not in ((), (len(obs),)):
            raise ValueError(f"expected gpt_obs (B, {OBS_DIM}) and time_in_clip (B,) or (), got {obs.shape}, {t.shape}")
        x = np.concatenate([obs, np.broadcast_to(t, (len(obs),))[:, None]], axis=1)[:, self.columns]
        with torch.no_grad():
            return self(torch.from_numpy(np.ascontiguousarray(x))).numpy()


def load_expert(directory: str | Path) -> ClipExpert:
    """The expert in `<snippet>/` (clip_info.json, eval_rsi/model/best_model.zip, vecnormalize.pkl)."""
    d = Path(directory)
    clip_id, start, end = _clip_info(d)
    pkl = _existing(d / MODEL_DIR / "vecnormalize.pkl", "SB3's VecNormalize pickle")
    zip_path = _existing(d / MODEL_DIR / "best_model.zip", "SB3's saved PPO model")
    data, state = _read_model_zip(zip_path)
    pi, activation, keys = _policy_spec(zip_path, data)
    stats = _read_vecnormalize(pkl, keys)

    gpt, first = {PREFIX + "time_in_clip": (OBS_DIM, 1)}, 0  # observable -> (first column, dim) in [gpt | t]
    for name, dim in GPT_OBSERVABLES:
        gpt[PREFIX + name], first = (first, dim), first + dim
    columns, means, stds = [], [], []
    for key in keys:
        if key not in gpt:
            raise bad(zip_path, KEYS_FIELD, f"names {key}, which the GPT observation lacks")
        (first, dim), (mean, var) = gpt[key], stats[key]
        if mean.shape != (dim,):
            raise bad(pkl, f"obs_rms/{key}/mean", f"has shape {mean.shape}, expected ({dim},)")
        columns.append(np.arange(first, first + dim))
        means.append(mean)
        stds.append(np.sqrt(var + NORM_EPS))  # in float64, then float32, as MoCapAct's extractor

    dims = [sum(len(c) for c in columns), *pi, ACT_DIM]
    names = [f"mlp_extractor.policy_net.{2 * i}" for i in range(len(pi))] + ["action_net"]
    layers = [_linear(zip_path, state, n, n_in, n_out) for n, n_in, n_out in zip(names, dims, dims[1:])]
    extra = sorted(  # the critic's value_net layers are there too, and unused
        k
        for k in state
        if k.startswith("mlp_extractor.")
        and k.rsplit(".", 1)[0] not in names
        and not k.startswith("mlp_extractor.value_net.")
    )
    if extra:
        raise bad(zip_path, f"policy.pth/{extra[0]}", f"is unexpected: net_arch gives policy layers {pi}, no shared")
    columns, mean, std = np.concatenate(columns), np.concatenate(means), np.concatenate(stds)
    return ClipExpert(clip_id, start, end, columns, mean, std, layers, activation)


def _existing(path: Path, what: str) -> Path:
    if not path.is_file():
        raise DataError(f"{path}: file is missing, expected {what}")
    return path


def _clip_info(d: Path) -> tuple[str, int, int]:
    path = _existing(d / "clip_info.json", "clip_id, start_step and end_step")
    try:
        info = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DataError(f"{path}: not valid JSON ({e})") from None
    for key, kind in (("clip_id", str), ("start_step", int), ("end_step", int)):
        if not isinstance(info, dict) or not isinstance(info.get(key), kind):
            raise bad(path, key, f"is missing or not {kind.__name__}")
    span = (info["start_step"], info["end_step"])
    if span[0] >= span[1] or parse_snippet(d.name, info["clip_id"]) not in (None, span):
        raise bad(path, "start_step", f"gives {info['clip_id']}-{span[0]}-{span[1]}, not the directory {d.name}")
    return info["clip_id"], *span


def _read_model_zip(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """The zip's `data` JSON and the `policy.pth` state dict; the optimizer and the cloudpickled
    entries of `data` (":serialized:") are never decoded."""
    try:
        with zipfile.ZipFile(path) as archive:
            members = set(archive.namelist())
            for member in ("data", "policy.pth"):
                if member not in members:
                    raise bad(path, member, f"is missing (members: {sorted(members)})")
            data, blob = archive.read("data"), archive.read("policy.pth")
    except zipfile.BadZipFile as e:
        raise DataError(f"{path}: not a zip archive ({e})") from None
    try:
        data = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise bad(path, "data", f"is not JSON ({e})") from None
    try:
        with torch.serialization.safe_globals(TORCH_ALLOWED):
            state = torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises UnpicklingError, RuntimeError or others for a bad member
        why = re.search(r"WeightsUnpickler error: (.*?\.)(\s|$)", str(e))
        why = why[1] if why else f"{type(e).__name__}: {(str(e).splitlines() or [''])[0][:200]}"
        raise bad(path, "policy.pth", f"cannot be loaded with weights_only=True ({why})") from None
    if not isinstance(data, dict) or not isinstance(state, dict):
        raise bad(path, "policy.pth", "expected a JSON object in `data` and a state dict in `policy.pth`")
    return data, state


def _policy_spec(path: Path, data: dict[str, Any]) -> tuple[list[int], type[nn.Module], tuple[str, ...]]:
    """Hidden sizes of the policy MLP, its activation and the observable keys, from `data`'s policy_kwargs."""
    kwargs = data.get("policy_kwargs")
    if not isinstance(kwargs, dict):
        raise bad(path, "data/policy_kwargs", "is missing")
    arch = kwargs.get("net_arch")
    arch = arch[0] if isinstance(arch, list) and len(arch) == 1 else arch  # SB3 1.x: [dict(pi=…, vf=…)]
    pi = arch.get("pi") if isinstance(arch, dict) else None
    if not isinstance(pi, list) or not pi or not all(isinstance(n, int) and n > 0 for n in pi):
        raise bad(path, "data/policy_kwargs/net_arch", f"is {kwargs.get('net_arch')!r}, expected [{{'pi': [...]}}]")
    # A class is stored as its str(): "<class 'torch.nn.modules.activation.Tanh'>".
    match = re.search(r"\.(\w+)'>$", str(kwargs.get("activation_fn")))
    if match is None or match[1] not in ACTIVATIONS:
        raise bad(
            path, "data/policy_kwargs/activation_fn", f"is {kwargs.get('activation_fn')!r}, expected Tanh/ReLU/ELU"
        )
    if kwargs.get("squash_output"):
        raise bad(path, "data/policy_kwargs/squash_output", "is true, expected false (PPO's default)")
    # The training script records the keys it used; MoCapAct's loader passes the same tuple.
    keys = (kwargs.get("features_extractor_kwargs") or {}).get("observable_keys", TIME_INDEX_OBSERVABLES)
    if not isinstance(keys, list | tuple) or not keys or not all(isinstance(k, str) for k in keys):
        raise bad(path, KEYS_FIELD, f"is {keys!r}, expected a list of observable keys")
    return pi, ACTIVATIONS[match[1]], tuple(keys)


def _linear(path: Path, state: dict[str, Any], name: str, n_in: int, n_out: int) -> tuple[torch.Tensor, torch.Tensor]:
    out = []
    for param, shape in (("weight", (n_out, n_in)), ("bias", (n_out,))):
        key = f"policy.pth/{name}.{param}"
        t = state.get(f"{name}.{param}")
        if not isinstance(t, torch.Tensor):
            raise bad(path, key, f"is missing, expected a tensor of shape {shape}")
        if tuple(t.shape) != shape:
            raise bad(path, key, f"has shape {tuple(t.shape)}, expected {shape}")
        check_finite(t.numpy(), path, key)
        out.append(t.float())
    return out[0], out[1]


class _Record:
    """A pickled SB3 or gym object: its pickled fields, and none of its code."""

    def __setstate__(self, state: Any) -> None:
        if isinstance(state, tuple) and len(state) == 2:  # (__dict__, slot values)
            state = {**(state[0] or {}), **(state[1] or {})}
        if not isinstance(state, dict):
            raise pickle.UnpicklingError(f"{type(self).__name__} state is {type(state).__name__}, expected a dict")
        self.__dict__.update(state)


class VecNormalizeRecord(_Record):
    """SB3's VecNormalize: obs_rms (a dict of RunningMeanStd per key), clip_obs, epsilon, norm_obs, …"""


class RunningMeanStdRecord(_Record):
    """SB3's RunningMeanStd: mean, var (float64 arrays) and count."""


class SpaceRecord(_Record):
    """A gym space (Dict, Box, Discrete); kept only so the pickle loads."""


class _Inert:
    """A random generator's pickled pieces: accepted, never rebuilt (the statistics do not need them)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        pass

    def __setstate__(self, state: Any) -> None:
        pass


RECORDS = {
    ("stable_baselines3.common.vec_env.vec_normalize", "VecNormalize"): VecNormalizeRecord,
    ("stable_baselines3.common.running_mean_std", "RunningMeanStd"): RunningMeanStdRecord,
    ("gym.spaces.dict", "Dict"): SpaceRecord,
    ("gym.spaces.box", "Box"): SpaceRecord,
    ("gym.spaces.discrete", "Discrete"): SpaceRecord,
    ("gym.utils.seeding", "RandomNumberGenerator"): _Inert,
    ("collections", "OrderedDict"): collections.OrderedDict,
}
# numpy's array, dtype and scalar reconstruction, under numpy 1.x names ("numpy.core") and 2.x ("numpy._core").
NUMPY = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("multiarray", "_reconstruct"): np._core.multiarray._reconstruct,
    ("multiarray", "scalar"): _SCALAR,
    ("numeric", "_frombuffer"): np._core.numeric._frombuffer,  # protocol 5 arrays
}


class _Unpickler(pickle.Unpickler):
    def __init__(self, file: Any, path: Path) -> None:
        super().__init__(file)
        self.path = path

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in RECORDS:
            return RECORDS[module, name]
        if module.startswith("numpy.random."):  # RandomState/Generator pieces of a seeded gym space
            return _Inert
        short = module.removeprefix("numpy.core.").removeprefix("numpy._core.")
        if (module == "numpy" or short != module) and (short, name) in NUMPY:
            return NUMPY[short, name]
        raise bad(self.path, f"{module}.{name}", "is a global the expert loader does not allow")


def _read_vecnormalize(path: Path, keys: tuple[str, ...]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """`obs_rms` of these observable keys: key -> (mean, var), float64."""
    try:
        with open(path, "rb") as f:
            root = _Unpickler(f, path).load()
    except DataError:
        raise
    except Exception as e:  # a truncated or corrupt pickle raises any of several types
        raise DataError(f"{path}: not a readable VecNormalize pickle ({type(e).__name__}: {e})") from None
    rms = getattr(root, "obs_rms", None) if isinstance(root, VecNormalizeRecord) else None
    if not isinstance(rms, dict):
        raise bad(path, "obs_rms", f"is missing from a {type(root).__name__}, expected VecNormalize's dict")
    stats = {}
    for key in keys:
        r = rms.get(key)
        if not isinstance(r, RunningMeanStdRecord):
            raise bad(path, f"obs_rms/{key}", f"is {type(r).__name__}, expected RunningMeanStd")
        mean, var = (np.asarray(getattr(r, f, None), dtype=np.float64) for f in ("mean", "var"))
        if mean.ndim != 1 or var.shape != mean.shape:
            raise bad(path, f"obs_rms/{key}", f"has mean {mean.shape} and var {var.shape}, expected (dim,) each")
        check_finite(np.concatenate([mean, var]), path, f"obs_rms/{key}")
        if (var < 0).any():
            raise bad(path, f"obs_rms/{key}/var", "is negative, expected a variance")
        stats[key] = (mean, var)
    return stats
