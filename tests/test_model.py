"""MoCapAct's GPT: its parameter count, its maths, heads and freezing."""

import subprocess
import sys

import pytest
import torch

from hmg.bench.train import explicit_attention
from hmg.learn.model import GPT, PRESETS, preset


@pytest.mark.parametrize("name", sorted(PRESETS))
@pytest.mark.parametrize("head", ["action", "observation"])
def test_parameter_count_matches_mocapacts_formula(name, head):
    c = preset(name)
    d, L, T = c.n_embd, c.n_layer, c.block_size
    expected = L * (12 * d * d + 13 * d) + 207 * d + T * d + 2 * d + d * (56 if head == "action" else 206)
    assert GPT(c, head).n_params() == expected == c.n_params(head)


def test_paper_preset_prints_mocapacts_count():
    out = subprocess.run(
        [sys.executable, "-m", "hmg", "model", "--preset", "paper", "--head", "action"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == "parameters: 56931072"


def test_attention_is_causal_and_equals_the_explicit_softmax():
    torch.manual_seed(0)
    model = GPT(preset("nano"), "action").eval()
    x = torch.randn(3, 32, 206)
    attn = model.blocks[0].attn
    h = torch.randn(3, 32, 32)
    torch.testing.assert_close(attn(h), explicit_attention(attn, h), atol=1e-5, rtol=1e-5)
    y = model(x)
    x2 = x.clone()
    x2[:, 20:] += 1.0  # the future must not change the past
    torch.testing.assert_close(model(x2)[:, :20], y[:, :20])
    assert not torch.allclose(model(x2)[:, 20:], y[:, 20:])
    assert model(x[:, 0]).shape == (3, 56)  # a 2-D input gets a time axis added and removed
    torch.testing.assert_close(model.forward_last(x), y[:, -1], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(model.forward_last(x[:, :7]), model(x[:, :7])[:, -1], atol=1e-5, rtol=1e-5)


def test_initialisation_and_normalisation():
    model = GPT(preset("micro"), "action")
    assert torch.count_nonzero(model.pos_emb) == 0  # zero-initialised, as in MoCapAct
    assert model.head.bias is None
    assert abs(model.tok_emb.weight.std().item() - 0.02) < 2e-3
    mean, var = torch.full((206,), 2.0), torch.full((206,), 4.0)
    model.set_normalisation(mean, var)
    torch.testing.assert_close(model.normalise(torch.full((1, 206), 4.0)), torch.ones(1, 206), atol=1e-6, rtol=0)
    assert "obs_mean" in model.state_dict()  # the statistics travel with the weights


def test_head_swap_keeps_the_trunk_and_freezing():
    torch.manual_seed(0)
    model = GPT(preset("nano"), "observation")
    trunk = {k: v.clone() for k, v in model.state_dict().items() if not k.startswith("head")}
    model.swap_head("action")
    assert model.head.weight.shape == (56, 32)
    for k, v in model.state_dict().items():
        if not k.startswith("head"):
            torch.testing.assert_close(v, trunk[k])
    model.freeze("trunk")
    assert [n for n, p in model.named_parameters() if p.requires_grad] == ["head.weight"]
    model.freeze("all-but-last-1")
    trainable = {
        n.split(".")[0] + "." + n.split(".")[1] if n.startswith("blocks") else n.split(".")[0]
        for n, p in model.named_parameters()
        if p.requires_grad
    }
    assert trainable == {"blocks.1", "ln_f", "head"}
    with pytest.raises(ValueError, match="freeze"):
        model.freeze("some")


def test_optimizer_groups_follow_mocapact():
    model = GPT(preset("paper"), "action")
    decay, no_decay = model.optimizer(3e-6, 0.1, (0.9, 0.95)).param_groups
    assert sum(p.numel() for p in decay["params"]) == 56_824_320 and len(decay["params"]) == 50
    assert sum(p.numel() for p in no_decay["params"]) == 106_752 and len(no_decay["params"]) == 84
    assert decay["weight_decay"] == 0.1 and no_decay["weight_decay"] == 0.0


def test_unknown_preset():
    with pytest.raises(ValueError, match="unknown GPT preset"):
        preset("huge")
