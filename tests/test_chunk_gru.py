"""`gru_final_hidden` and the critic's fast path against `nn.GRU` and separately built twins.

The references are independent of the fast path: torch's own GRU (`nn.GRU`, its autograd), finite
differences (`gradcheck`), and a critic rebuilt as two separate Q networks (each its own copy of
the trunk, `nn.GRU` and head MLP, evaluated one after the other).
"""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from structrl.algos.awac import ChunkCritic
from structrl.algos.chunk_gru import gru_final_hidden

F64 = {"rtol": 1e-10, "atol": 1e-12}
F32 = {"rtol": 1e-4, "atol": 1e-5}


def _weights(gru: nn.GRU) -> tuple[torch.Tensor, ...]:
    return gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0


@pytest.mark.parametrize("c", [1, 2, 5])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_final_hidden_state_and_its_gradients_equal_nn_gru(c, dtype):
    torch.manual_seed(c)
    gru = nn.GRU(7, 24, batch_first=True).to(dtype)
    with torch.no_grad():
        for p in gru.parameters():
            p.mul_(2.0)  # saturate some gates too
    chunk = torch.randn(9, c, 7, dtype=dtype, requires_grad=True)
    probe = torch.randn(9, 24, dtype=dtype)
    inputs = [chunk, *gru.parameters()]
    want = gru(chunk)[1][-1]
    want_grads = torch.autograd.grad((want * probe).sum(), inputs)
    got = gru_final_hidden(chunk, *_weights(gru))
    got_grads = torch.autograd.grad((got * probe).sum(), inputs)
    tol = F64 if dtype == torch.float64 else F32
    torch.testing.assert_close(got, want, **tol)
    names = ["chunk"] + [name for name, _ in gru.named_parameters()]
    for name, a, b in zip(names, got_grads, want_grads, strict=True):
        torch.testing.assert_close(a, b, **tol, msg=lambda m, name=name: f"{name}: {m}")
    with torch.no_grad():  # the path without a backward
        torch.testing.assert_close(gru_final_hidden(chunk, *_weights(gru)), want, **tol)


def test_the_gradients_pass_a_finite_difference_check():
    torch.manual_seed(0)
    gru = nn.GRU(3, 5, batch_first=True).double()
    chunk = torch.randn(4, 3, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(gru_final_hidden, (chunk, *_weights(gru)))


def test_a_chunk_of_the_wrong_shape_is_refused():
    gru = nn.GRU(7, 8, batch_first=True)
    with pytest.raises(ValueError, match="chunk"):
        gru_final_hidden(torch.randn(4, 5, 6), *_weights(gru))
    with pytest.raises(ValueError, match="chunk"):
        gru_final_hidden(torch.randn(4, 0, 7), *_weights(gru))


def _twins(critic: ChunkCritic) -> list[tuple[nn.Module, nn.GRU, nn.Module]]:
    """Two separate Q networks with the critic's weights: (trunk, GRU, head) each its own copy."""
    return [(copy.deepcopy(critic.trunk), copy.deepcopy(critic.chunk_encoder), copy.deepcopy(head))
            for head in critic.q_heads]  # fmt: skip


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_critics_fast_path_equals_two_separate_twins_in_values_and_gradients(dtype):
    torch.manual_seed(4)
    critic = ChunkCritic(feature_dim=10, state_dim=6, action_dim=7, hidden=32, gru=16).to(dtype)
    inputs = torch.randn(12, 16, dtype=dtype)
    chunk = torch.randn(12, 5, 7, dtype=dtype)
    w = torch.tensor([1.5, -1.0], dtype=dtype)

    embedding = critic.embed(inputs)
    q = critic.twin_q(embedding, chunk)
    loss = (q * w).sum() + 0.3 * critic.value_of(embedding).sum()
    got = dict(zip([n for n, _ in critic.named_parameters()],
                   torch.autograd.grad(loss, list(critic.parameters())), strict=True))  # fmt: skip

    value = copy.deepcopy(critic.value)
    v_trunk = copy.deepcopy(critic.trunk)
    want: dict[str, torch.Tensor] = {}

    def add(prefix: str, module: nn.Module, grads) -> None:
        for (name, _), g in zip(module.named_parameters(), grads, strict=True):
            want[f"{prefix}{name}"] = want.get(f"{prefix}{name}", 0) + g

    for i, (trunk, gru, head) in enumerate(_twins(critic)):  # one Q network after the other
        _, h = gru(chunk)
        qi = head(torch.cat([trunk(inputs), h[-1]], dim=-1)).squeeze(-1)
        torch.testing.assert_close(q[:, i], qi, **(F64 if dtype == torch.float64 else F32))
        params = [*trunk.parameters(), *gru.parameters(), *head.parameters()]
        grads = torch.autograd.grad((qi * w[i]).sum(), params)
        n_trunk, n_gru = len(list(trunk.parameters())), len(list(gru.parameters()))
        add("trunk.", trunk, grads[:n_trunk])
        add("chunk_encoder.", gru, grads[n_trunk : n_trunk + n_gru])
        add(f"q_heads.{i}.", head, grads[n_trunk + n_gru :])
    v = value(v_trunk(inputs)).squeeze(-1)
    v_params = [*v_trunk.parameters(), *value.parameters()]
    v_grads = torch.autograd.grad(0.3 * v.sum(), v_params)
    add("trunk.", v_trunk, v_grads[: len(list(v_trunk.parameters()))])
    add("value.", value, v_grads[len(list(v_trunk.parameters())) :])

    assert got.keys() == want.keys()
    tol = F64 if dtype == torch.float64 else F32
    for name, g in got.items():
        torch.testing.assert_close(g, want[name], **tol, msg=lambda m, name=name: f"{name}: {m}")


def _cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.nn.functional.cosine_similarity(a.flatten().double(), b.flatten().double(), dim=0))


@pytest.mark.parametrize("c", [1, 5])
def test_in_bfloat16_the_recurrence_and_its_backward_stay_near_nn_gru_in_float64(c):
    """The AWAC critic's bf16 path runs the recurrence, forward and hand-written backward, in
    bfloat16 (8-bit mantissa: ~0.4 % a rounding); against float64 `nn.GRU` the hidden state and
    every gradient stay within a few roundings, and the gradients point the same way."""
    torch.manual_seed(10 + c)
    gru = nn.GRU(7, 128, batch_first=True).double()
    chunk = torch.randn(256, c, 7, dtype=torch.float64, requires_grad=True)
    probe = torch.randn(256, 128, dtype=torch.float64)
    inputs = [chunk, *gru.parameters()]
    want = gru(chunk)[1][-1]
    want_grads = torch.autograd.grad((want * probe).sum(), inputs)
    low = [x.detach().to(torch.bfloat16).requires_grad_() for x in inputs]
    got = gru_final_hidden(*low)
    assert got.dtype == torch.bfloat16
    got_grads = torch.autograd.grad((got * probe.to(torch.bfloat16)).sum(), low)
    assert (got.double() - want).abs().max() < 0.03  # |h| < 1
    names = ["chunk"] + [name for name, _ in gru.named_parameters()]
    for name, a, b in zip(names, got_grads, want_grads, strict=True):
        assert a.dtype == torch.bfloat16, name
        if not b.any():  # C = 1: W_hh meets only h_0 = 0
            assert not a.any(), name
            continue
        rel = float((a.double() - b).norm() / b.norm())
        assert rel < 0.03 and _cosine(a, b) > 0.999, (name, rel)
