"""MoCapAct's released clip experts without stable-baselines3: an expert directory written from scratch in
the released format (docs/mocapact-experts.md) loads, acts as an independent numpy forward pass says, and
every bad or foreign piece is refused with a DataError naming the file and the key."""

import base64
import collections
import io
import json
import pickle
import re
import sys
import types
import zipfile

import numpy as np
import pytest
import torch

from hmg.evaluate.experts import find_expert, load_expert
from hmg.mocapact.h5 import DataError

torch.set_num_threads(1)

CLIP, START, END = "CMU_009_12", 165, 363
# MoCapAct's observables.TIME_INDEX_OBSERVABLES with dims, written out independently of the module.
TIME_INDEX = (
    ("walker/joints_pos", 56),
    ("walker/joints_vel", 56),
    ("walker/sensors_velocimeter", 3),
    ("walker/sensors_gyro", 3),
    ("walker/end_effectors_pos", 12),
    ("walker/world_zaxis", 3),
    ("walker/actuator_activation", 56),
    ("walker/sensors_touch", 10),
    ("walker/sensors_torque", 6),
    ("walker/time_in_clip", 1),
)
# The GPT's 206 columns, as docs/mocapact-layout.md tabulates them: the experts' first nine, then body height.
GPT_ORDER = TIME_INDEX[:9] + (("walker/body_height", 1),)
# What VecNormalize normalised during training: MULTI_CLIP_OBSERVABLES_SANS_ID (a few of them here).
NORM_KEYS = TIME_INDEX[:9] + (("walker/body_height", 1), ("walker/reference_rel_joints", 280), TIME_INDEX[9])


# --- stand-ins for SB3's and gym's classes, pickled under their real module paths -----------------------


class RunningMeanStd:
    def __init__(self, shape=()):
        self.mean, self.var, self.count = np.zeros(shape), np.ones(shape), 1e-4

    def update(self, x):  # SB3's parallel-moments update
        mean, var, n = x.mean(0), x.var(0), x.shape[0]
        delta, total = mean - self.mean, self.count + n
        m2 = self.var * self.count + var * n + delta**2 * self.count * n / total
        self.mean, self.var, self.count = self.mean + delta * n / total, m2 / total, total


class Box:
    def __init__(self, low, high, shape, seed=None):
        self.dtype, self._shape = np.dtype(np.float32), shape
        self.low, self.high = np.full(shape, low, np.float32), np.full(shape, high, np.float32)
        self.bounded_below, self.bounded_above = np.isfinite(self.low), np.isfinite(self.high)
        self._np_random = None if seed is None else np.random.RandomState(seed)


class Dict:
    def __init__(self, spaces):
        self.spaces, self._shape, self.dtype, self._np_random = collections.OrderedDict(spaces), None, None, None


class VecNormalize:
    def __getstate__(self):  # SB3 drops these before pickling
        state = self.__dict__.copy()
        for k in ("venv", "class_attributes", "returns"):
            del state[k]
        return state


SB3_PATHS = {
    RunningMeanStd: "stable_baselines3.common.running_mean_std",
    VecNormalize: "stable_baselines3.common.vec_env.vec_normalize",
    Box: "gym.spaces.box",
    Dict: "gym.spaces.dict",
}


def pickle_as_sb3(obj, monkeypatch, protocol=4) -> bytes:
    """Pickle `obj` with the stand-ins registered under SB3's and gym's module paths, only for this call."""
    with monkeypatch.context() as m:
        for cls, path in SB3_PATHS.items():
            parts = path.split(".")
            for i in range(1, len(parts) + 1):
                name = ".".join(parts[:i])
                m.setitem(sys.modules, name, sys.modules.get(name) or types.ModuleType(name))
            m.setattr(sys.modules[path], cls.__name__, cls, raising=False)
            m.setattr(cls, "__module__", path)
        return pickle.dumps(obj, protocol=protocol)  # VecNormalize.save: the default, 4 (Python ≥ 3.8) or 3


def vecnormalize(rng, keys=NORM_KEYS):
    """A VecNormalize in the state SB3 pickles, its statistics from a few normalised batches."""
    v = VecNormalize()
    v.obs_spaces = collections.OrderedDict((k, Box(-np.inf, np.inf, (d,))) for k, d in keys)
    v.num_envs, v.observation_space = 4, Dict(v.obs_spaces)
    v.action_space = Box(-1.0, 1.0, (56,), seed=0)
    v.venv, v.class_attributes, v.returns = object(), {}, np.zeros(4)
    v.norm_obs, v.norm_reward, v.norm_obs_keys, v.training = True, True, tuple(k for k, _ in keys), True
    v.obs_rms = {k: RunningMeanStd((d,)) for k, d in keys}
    v.ret_rms, v.clip_obs, v.clip_reward, v.gamma, v.epsilon = RunningMeanStd(()), 10.0, 10.0, 0.95, 1e-8
    for _ in range(3):
        for k, d in keys:
            v.obs_rms[k].update(rng.normal(rng.normal(size=d), rng.uniform(0.1, 3, size=d), size=(4, d)))
        v.ret_rms.update(rng.normal(size=4))  # leaves numpy float64 scalars, as in a released file
    v.old_obs = collections.OrderedDict((k, rng.normal(size=(4, d)).astype(np.float32)) for k, d in keys)
    v.old_reward = np.zeros(4, np.float32)
    return v


def serialized(obj_type, **fields):
    """An entry of SB3's `data` that cloudpickle stored; the payload is never decoded by the loader."""
    return {":type:": obj_type, ":serialized:": base64.b64encode(b"not decoded").decode(), **fields}


def model_data(hidden, activation="Tanh", keys=TIME_INDEX):
    policy_kwargs = serialized(
        "<class 'dict'>",
        net_arch=[{"pi": list(hidden), "vf": list(hidden)}],
        activation_fn=f"<class 'torch.nn.modules.activation.{activation}'>",
        log_std_init=float(np.log(0.1)),
        features_extractor_class="<class 'mocapact.sb3.features_extractor.CmuHumanoidFeaturesExtractor'>",
        features_extractor_kwargs={"observable_keys": [k for k, _ in keys]},
    )
    return {
        "policy_class": serialized("<class 'abc.ABCMeta'>", __module__="stable_baselines3.common.policies"),
        "policy_kwargs": policy_kwargs,
        "observation_space": serialized("<class 'gym.spaces.dict.Dict'>", _shape=None, dtype=None),
        "action_space": serialized("<class 'gym.spaces.box.Box'>", dtype="float32", _shape=[56]),
        "n_envs": 16,
        "num_timesteps": 12_800_000,
        "seed": 0,
        "learning_rate": serialized("<class 'function'>"),
        "gamma": 0.95,
        "n_steps": 256,
        "batch_size": 256,
        "use_sde": False,
    }


def policy_state(rng, hidden, in_dim=206):
    """SB3's ActorCriticPolicy state dict for net_arch [dict(pi=hidden, vf=hidden)]."""
    sd = collections.OrderedDict(log_std=torch.full((56,), float(np.log(0.1))))
    for net in ("policy_net", "value_net"):
        for i, (n_in, n_out) in enumerate(zip((in_dim, *hidden), hidden)):
            sd[f"mlp_extractor.{net}.{2 * i}.weight"] = torch.tensor(rng.normal(0, n_in**-0.5, (n_out, n_in)))
            sd[f"mlp_extractor.{net}.{2 * i}.bias"] = torch.tensor(rng.normal(0, 0.1, n_out))
    sd["action_net.weight"] = torch.tensor(rng.normal(0, 3 * hidden[-1] ** -0.5, (56, hidden[-1])))  # some |a| > 1
    sd["action_net.bias"] = torch.tensor(rng.normal(0, 0.1, 56))
    sd["value_net.weight"], sd["value_net.bias"] = torch.zeros(1, hidden[-1]), torch.zeros(1)
    return collections.OrderedDict((k, v.float()) for k, v in sd.items())


def write_expert(
    root,
    monkeypatch,
    hidden=(1024, 1024, 1024),
    state=None,
    data=None,
    seed=0,
    numpy1=False,
    snippet=(CLIP, START, END),
):
    """`<root>/<clip>-<start>-<end>/` in the released layout; returns it with the statistics and weights.
    `numpy1`: the pickles as Python 3.7 and numpy 1.x wrote them (protocol 3, "numpy.core" names)."""
    rng = np.random.default_rng(seed)
    clip, start, end = snippet
    d = root / f"{clip}-{start}-{end}"
    (d / "eval_rsi" / "model").mkdir(parents=True)
    (d / "clip_info.json").write_text(json.dumps({"clip_id": clip, "start_step": start, "end_step": end}))
    norm = vecnormalize(rng)
    blob = pickle_as_sb3(norm, monkeypatch, protocol=3 if numpy1 else 4)
    (d / "eval_rsi/model/vecnormalize.pkl").write_bytes(
        blob.replace(b"numpy._core.", b"numpy.core.") if numpy1 else blob
    )
    state = policy_state(rng, hidden) if state is None else state
    policy = io.BytesIO()
    if numpy1:  # torch's legacy format, with a numpy scalar among the tensors
        torch.save({**state, "lr": np.float64(1e-4)}, policy, _use_new_zipfile_serialization=False)
        policy = io.BytesIO(policy.getvalue().replace(b"numpy._core.", b"numpy.core."))
    else:
        torch.save(state, policy)
    optimizer = torch.optim.Adam(state.values(), lr=1e-4, eps=1e-5).state_dict()
    optimizer["param_groups"][0]["lr"] = np.float64(1e-4)  # a numpy scalar that weights_only refuses
    with zipfile.ZipFile(d / "eval_rsi/model/best_model.zip", "w") as archive:  # SB3's save_to_zip_file
        archive.writestr("data", json.dumps(model_data(hidden) if data is None else data, indent=4))
        with archive.open("pytorch_variables.pth", mode="w", force_zip64=True) as f:
            torch.save({}, f)
        with archive.open("policy.pth", mode="w", force_zip64=True) as f:
            f.write(policy.getvalue())
        with archive.open("policy.optimizer.pth", mode="w", force_zip64=True) as f:
            torch.save(optimizer, f)
        archive.writestr("_stable_baselines3_version", "1.5.0")
        archive.writestr("system_info.txt", "OS: Linux\nPython: 3.8.13\nStable-Baselines3: 1.5.0\nPyTorch: 1.11.0\n")
    return d, norm, state


def numpy_actions(norm, state, gpt_obs, t, n_layers=3):
    """MoCapAct's deterministic action, in float64 numpy: features by name, (x − μ)/√(σ² + 1e-8), tanh MLP."""
    first, cols = 0, {}
    for key, dim in GPT_ORDER:
        cols[key], first = gpt_obs[:, first : first + dim], first + dim
    cols["walker/time_in_clip"] = t[:, None]
    x = np.concatenate([cols[k] for k, _ in TIME_INDEX], axis=1).astype(np.float64)
    mu = np.concatenate([norm.obs_rms[k].mean for k, _ in TIME_INDEX])
    sd = np.sqrt(np.concatenate([norm.obs_rms[k].var for k, _ in TIME_INDEX]) + 1e-8)
    h = (x - mu) / sd
    for i in range(n_layers):
        w, b = (state[f"mlp_extractor.policy_net.{2 * i}.{p}"].double().numpy() for p in ("weight", "bias"))
        h = np.tanh(h @ w.T + b)
    a = h @ state["action_net.weight"].double().numpy().T + state["action_net.bias"].double().numpy()
    return np.clip(a, -1.0, 1.0), a


def test_an_expert_in_the_released_format_acts_as_moCapAct_does(tmp_path, monkeypatch):
    d, norm, state = write_expert(tmp_path, monkeypatch)
    blob = (d / "eval_rsi/model/vecnormalize.pkl").read_bytes()
    for name in (b"stable_baselines3.common.vec_env.vec_normalize", b"stable_baselines3.common.running_mean_std",
                 b"gym.spaces.box", b"gym.spaces.dict", b"numpy.random._pickle"):  # fmt: skip
        assert name in blob  # named as in a released file
    assert "stable_baselines3" not in sys.modules and "gym" not in sys.modules  # the loader needs neither
    with zipfile.ZipFile(d / "eval_rsi/model/best_model.zip") as z:  # the optimizer is what weights_only refuses
        with pytest.raises(pickle.UnpicklingError):
            torch.load(io.BytesIO(z.read("policy.optimizer.pth")), weights_only=True)

    expert = load_expert(d)
    assert (expert.clip_id, expert.start_step, expert.end_step) == (CLIP, START, END)
    rng = np.random.default_rng(1)
    gpt_obs = rng.normal(0, 2, (64, 206)).astype(np.float32)
    t = expert.time_in_clip(np.full(64, 170), np.arange(64) % 32)
    np.testing.assert_allclose(t, (170 - START + np.arange(64) % 32) / (END - START), rtol=1e-6)

    actions = expert.act(gpt_obs, t)
    want, unclipped = numpy_actions(norm, state, gpt_obs, t)
    assert actions.shape == (64, 56) and actions.dtype == np.float32
    assert (np.abs(unclipped) > 1).mean() > 0.05  # the clip to the action space is exercised
    np.testing.assert_allclose(actions, want, atol=2e-5)
    # Each GPT observable and the time index steer the action: a wrong column map would show here.
    assert not np.allclose(expert.act(gpt_obs, t + 0.5), actions, atol=1e-3)
    assert np.allclose(expert.act(np.where(np.arange(206) == 205, 9.0, gpt_obs), t), actions)  # body_height unused
    one = expert.act(gpt_obs[:3], expert.time_in_clip(170, 5))  # one time index for every row
    np.testing.assert_array_equal(one, expert.act(gpt_obs[:3], np.full(3, expert.time_in_clip(170, 5))))
    for bad_obs, bad_t in ((gpt_obs[:, :205], t), (gpt_obs, t[:-1]), (gpt_obs, t[:, None])):
        with pytest.raises(ValueError):
            expert.act(bad_obs, bad_t)


def test_pickles_of_python_3_7_and_numpy_1_load_too(tmp_path, monkeypatch):
    d, norm, state = write_expert(tmp_path, monkeypatch, hidden=(16, 16, 16), numpy1=True)
    assert b"cnumpy.core.multiarray\n_reconstruct" in (d / "eval_rsi/model/vecnormalize.pkl").read_bytes()
    expert = load_expert(d)
    gpt_obs = np.random.default_rng(3).normal(size=(8, 206)).astype(np.float32)
    t = expert.time_in_clip(START, np.arange(8))
    np.testing.assert_allclose(expert.act(gpt_obs, t), numpy_actions(norm, state, gpt_obs, t)[0], atol=2e-5)


def test_find_expert_takes_the_first_snippet_that_covers_the_range(tmp_path):
    for name in (f"{CLIP}-0-198", f"{CLIP}-165-363", f"{CLIP}-330-400", f"{CLIP}0-0-500", "CMU_010_01/CMU_010_01-0-90"):
        (tmp_path / name).mkdir(parents=True)
    (tmp_path / f"{CLIP}-100-300").write_text("")  # a file, not an expert directory: never chosen
    assert find_expert(tmp_path, CLIP, 170, 202).name == f"{CLIP}-165-363"
    assert find_expert(tmp_path, CLIP, 170, 198).name == f"{CLIP}-0-198"  # both cover it: the earlier start
    assert find_expert(tmp_path, CLIP, 340, 372).name == f"{CLIP}-330-400"
    assert find_expert(tmp_path, "CMU_010_01", 5, 37) == tmp_path / "CMU_010_01" / "CMU_010_01-0-90"
    with pytest.raises(DataError, match=re.escape(f"{tmp_path}: no expert of {CLIP} covers frames [380, 412]")):
        find_expert(tmp_path, CLIP, 380, 412)
    with pytest.raises(DataError, match="expert root"):
        find_expert(tmp_path / "absent", CLIP, 0, 32)


def test_a_pickle_naming_another_global_is_refused(tmp_path, monkeypatch):
    d, _, _ = write_expert(tmp_path, monkeypatch, hidden=(8, 8, 8))
    pkl = d / "eval_rsi/model/vecnormalize.pkl"
    pkl.write_bytes(b"cos\nsystem\n(S'true'\ntR.")  # os.system("true"), if it were ever called
    with pytest.raises(DataError, match=r"vecnormalize\.pkl: key 'os\.system' is a global .* not allow"):
        load_expert(d)
    pkl.write_bytes(pickle.dumps(collections.Counter()))  # harmless, but not in the allow-list either
    with pytest.raises(DataError, match="collections.Counter"):
        load_expert(d)


def test_missing_files_keys_and_wrong_shapes_name_file_and_key(tmp_path, monkeypatch):
    hidden = (8, 8, 8)
    rng = np.random.default_rng(2)
    d, _, _ = write_expert(tmp_path / "a", monkeypatch, hidden)
    (d / "eval_rsi/model/best_model.zip").unlink()
    with pytest.raises(DataError, match=r"best_model\.zip: file is missing"):
        load_expert(d)

    state = policy_state(rng, hidden)
    del state["mlp_extractor.policy_net.2.bias"]
    d, _, _ = write_expert(tmp_path / "b", monkeypatch, hidden, state=state)
    with pytest.raises(
        DataError, match=r"best_model\.zip: key 'policy\.pth/mlp_extractor\.policy_net\.2\.bias' is miss"
    ):
        load_expert(d)

    state = policy_state(rng, hidden)
    state["action_net.weight"] = torch.zeros(56, 7)
    d, _, _ = write_expert(tmp_path / "c", monkeypatch, hidden, state=state)
    with pytest.raises(DataError, match=r"best_model\.zip: key 'policy\.pth/action_net\.weight' has shape \(56, 7\), "):
        load_expert(d)

    state = policy_state(rng, hidden)
    state["mlp_extractor.policy_net.0.weight"] = torch.zeros(8, 205)  # one input column short of the 206 features
    d, _, _ = write_expert(tmp_path / "d", monkeypatch, hidden, state=state)
    with pytest.raises(DataError, match=r"policy_net\.0\.weight' has shape \(8, 205\), expected \(8, 206\)"):
        load_expert(d)

    state = policy_state(rng, hidden)
    state["mlp_extractor.policy_net.6.weight"] = torch.zeros(8, 8)  # a layer that net_arch does not list
    d, _, _ = write_expert(tmp_path / "d2", monkeypatch, hidden, state=state)
    with pytest.raises(DataError, match=r"key 'policy\.pth/mlp_extractor\.policy_net\.6\.weight' is unexpected"):
        load_expert(d)

    keys = TIME_INDEX[:8] + (("walker/reference_rel_joints", 280),) + TIME_INDEX[9:]
    d, _, _ = write_expert(tmp_path / "e", monkeypatch, hidden, data=model_data(hidden, keys=keys))
    with pytest.raises(DataError, match=r"observable_keys' names walker/reference_rel_joints, which the GPT"):
        load_expert(d)

    d, _, _ = write_expert(tmp_path / "f", monkeypatch, hidden, data=model_data(hidden, activation="Sigmoid"))
    with pytest.raises(DataError, match=r"best_model\.zip: key 'data/policy_kwargs/activation_fn'"):
        load_expert(d)

    d, _, _ = write_expert(tmp_path / "g", monkeypatch, hidden)
    with zipfile.ZipFile(d / "eval_rsi/model/best_model.zip", "w") as archive:
        archive.writestr("data", "{}")
    with pytest.raises(DataError, match=r"best_model\.zip: key 'policy\.pth' is missing"):
        load_expert(d)
    (d / "clip_info.json").write_text(json.dumps({"clip_id": CLIP, "start_step": 0, "end_step": END}))
    with pytest.raises(DataError, match=r"clip_info\.json: key 'start_step' gives CMU_009_12-0-363, not the dir"):
        load_expert(d)
