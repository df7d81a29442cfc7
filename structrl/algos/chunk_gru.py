"""The final hidden state of a one-layer GRU over a short chunk, with a hand-written backward.

`gru_final_hidden(chunk [B, C, D], w_ih, w_hh, b_ih, b_hh) -> h_C [B, H]` is `nn.GRU`'s
recurrence (gate order r, z, n; h_0 = 0):
  r = sigmoid(W_ir x + b_ir + W_hr h + b_hr)
  z = sigmoid(W_iz x + b_iz + W_hz h + b_hz)
  n = tanh(W_in x + b_in + r * (W_hn h + b_hn))
  h' = (h - n) * z + n
written for the AWAC critic, which reads only h_C and runs this forward and backward on every
update (on a CPU the twin-Q critic's largest cost). What it does that `nn.GRU` on a CPU does not:
  - step 0 skips W_hh h_0 (h_0 = 0: the product is zero and only b_hh remains), in the forward
    and in the weight gradient;
  - the backward is one loop over the C steps instead of an autograd node per operation: six
    element-wise operations and three small products a step; the factors that do not depend on
    the incoming gradient are formed in the forward's loop, while each step's gates are in cache;
  - the input weights' gradient is x_t^T dG_t ([D, 3H], transposed at the end): `nn.GRU`'s
    dG^T x, a [3H, D] output with D = 7, is about eight times slower in BLAS;
  - tanh(a) is computed as 2 sigmoid(2a) - 1: the same function, within 2e-7 in float32, at half
    the cost (on the 2-vCPU VM torch's CPU tanh takes ~3.5 ns an element, its sigmoid ~1);
  - without gradients (the target network) nothing is kept for a backward.
Values and gradients equal `nn.GRU`'s to float tolerance (tests/test_chunk_gru.py).
"""

from __future__ import annotations

import torch


def _recurrence(
    chunk: torch.Tensor,
    w_ih: torch.Tensor,
    w_hh: torch.Tensor,
    b_ih: torch.Tensor,
    b_hh: torch.Tensor,
    *,
    for_backward: bool,
) -> tuple[torch.Tensor, ...]:
    """The forward: h_C [B, H], and with `for_backward` what the backward reads: x time-major
    [C*B, D], hs [C+1, B, H] = h_0 .. h_C, rz [C, B, 2H], and the three factors of each step's
    incoming gradient to_n, to_z, to_r [C, B, H], formed inside the loop while the step's gates
    are still in cache (over all steps at once they are megabytes streamed from memory)."""
    b, c, d = chunk.shape
    h = w_hh.shape[1]
    x = chunk.transpose(0, 1).reshape(c * b, d)  # time-major: each step's rows are contiguous
    gi = torch.addmm(b_ih, x, w_ih.t()).view(c, b, 3 * h)
    gh = chunk.new_empty(b, 3 * h)  # W_hh h_{t-1} + b_hh of the current step
    gh_rz, gh_n = gh.split([2 * h, h], dim=1)
    rz = chunk.new_empty(c, b, 2 * h)
    n = chunk.new_empty(c, b, h)
    hs = chunk.new_empty(c + 1, b, h)
    hs[0].zero_()
    # every per-step view made once, outside the loop (a view costs about as much as a small
    # element-wise operation at these sizes)
    gi_rz, gi_n = (part.unbind(0) for part in gi.split([2 * h, h], dim=2))
    r, z = (part.unbind(0) for part in rz.split(h, dim=2))
    rz_t, n_t, h_t = rz.unbind(0), n.unbind(0), hs.unbind(0)
    if for_backward:
        to_n, to_z, to_r = (chunk.new_empty(c, b, h) for _ in range(3))
        to_n_t, to_z_t, to_r_t = to_n.unbind(0), to_z.unbind(0), to_r.unbind(0)
    w_hh_t = w_hh.t()
    for t in range(c):
        if t > 0:
            torch.addmm(b_hh, h_t[t], w_hh_t, out=gh)
        else:
            gh.copy_(b_hh.expand(b, 3 * h))  # h_0 = 0
        torch.add(gi_rz[t], gh_rz, out=rz_t[t]).sigmoid_()
        torch.addcmul(gi_n[t], r[t], gh_n, out=n_t[t]).mul_(2).sigmoid_().mul_(2).sub_(1)  # tanh, see above
        h_minus_n = h_t[t] - n_t[t]
        torch.addcmul(n_t[t], h_minus_n, z[t], out=h_t[t + 1])
        if for_backward:
            one_minus_rz = 1 - rz_t[t]
            torch.mul(n_t[t], n_t[t], out=to_n_t[t]).neg_().add_(1).mul_(one_minus_rz[:, h:])  # (1 - z) tanh'
            drz = one_minus_rz.mul_(rz_t[t])  # sigmoid' of r and z
            torch.mul(h_minus_n, drz[:, h:], out=to_z_t[t])  # dh -> d(z pre-activation)
            torch.mul(gh_n, drz[:, :h], out=to_r_t[t])  # d(n pre-activation) -> d(r pre-activation)
    if not for_backward:
        return (hs[-1],)
    return hs[-1], x, hs, rz, to_n, to_z, to_r


class _ChunkGRU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, chunk, w_ih, w_hh, b_ih, b_hh):
        h_c, *saved = _recurrence(chunk, w_ih, w_hh, b_ih, b_hh, for_backward=True)
        x, hs, rz, to_n, to_z, to_r = saved
        ctx.save_for_backward(x, w_ih, w_hh, rz, to_n, to_z, to_r, hs)
        ctx.chunk_shape = chunk.shape
        return h_c

    @staticmethod
    def backward(ctx, grad_h):
        x, w_ih, w_hh, rz, to_n, to_z, to_r, hs = ctx.saved_tensors
        b, c, d = ctx.chunk_shape
        h = w_hh.shape[1]
        # one step's [dn_pre | dr_pre | dz_pre | d(W_hn h + b_hn)], reused from step to step: the
        # first three blocks are the input gates' gradient in the order n, r, z, the last three
        # the hidden gates' in r, z, n; the weight gradients accumulate step by step
        g = x.new_empty(b, 4 * h)
        g_n, g_r, g_z, g_hn = g.split(h, dim=1)
        g_i, g_h = g[:, : 3 * h], g[:, h:]
        g_sum = torch.zeros_like(g)
        grad_w_hh = w_hh.new_zeros(3 * h, h)
        grad_w_ih_nrz = w_ih.new_zeros(d, 3 * h)  # transposed
        need_chunk = ctx.needs_input_grad[0]
        grad_x = x.new_empty(c, b, d) if need_chunk else None
        w_ih_nrz = _nrz_first(w_ih, h) if need_chunk else None
        r, z = rz[:, :, :h].unbind(0), rz[:, :, h:].unbind(0)
        to_n, to_r, to_z, h_t = to_n.unbind(0), to_r.unbind(0), to_z.unbind(0), hs.unbind(0)
        x_t = x.view(c, b, d).unbind(0)
        dh = grad_h.contiguous()
        for t in range(c - 1, -1, -1):
            dn = torch.mul(dh, to_n[t], out=g_n)
            torch.mul(dn, to_r[t], out=g_r)
            torch.mul(dh, to_z[t], out=g_z)
            torch.mul(dn, r[t], out=g_hn)
            g_sum += g
            grad_w_ih_nrz.addmm_(x_t[t].t(), g_i)
            if need_chunk:
                torch.mm(g_i, w_ih_nrz, out=grad_x[t])
            if t > 0:  # h_0 = 0: step 0 adds nothing to dW_hh and there is no h before it
                grad_w_hh.addmm_(g_h.t(), h_t[t])
                dh = torch.addmm(dh * z[t], g_h, w_hh)
        grad_b = g_sum.sum(0)
        grad_chunk = grad_x.transpose(0, 1) if need_chunk else None
        return grad_chunk, _rz_first(grad_w_ih_nrz.t(), h), grad_w_hh, _rz_first(grad_b[: 3 * h], h), grad_b[h:]


def _rz_first(nrz: torch.Tensor, h: int) -> torch.Tensor:
    """Rows in the gate order n, r, z -> r, z, n."""
    return torch.cat([nrz[h:], nrz[:h]])


def _nrz_first(rzn: torch.Tensor, h: int) -> torch.Tensor:
    """Rows in the gate order r, z, n -> n, r, z."""
    return torch.cat([rzn[2 * h :], rzn[: 2 * h]])


def gru_final_hidden(
    chunk: torch.Tensor, w_ih: torch.Tensor, w_hh: torch.Tensor, b_ih: torch.Tensor, b_hh: torch.Tensor
) -> torch.Tensor:
    """h_C [B, H] of a one-layer GRU (h_0 = 0) over chunk [B, C, D] with `nn.GRU`'s weights
    (w_ih [3H, D], w_hh [3H, H], b_ih [3H], b_hh [3H], gate order r, z, n)."""
    if chunk.dim() != 3 or chunk.shape[1] < 1 or chunk.shape[2] != w_ih.shape[1]:
        raise ValueError(f"need a chunk [B, C >= 1, {w_ih.shape[1]}], got {tuple(chunk.shape)}")
    tensors = (chunk, w_ih, w_hh, b_ih, b_hh)
    if torch.is_grad_enabled() and any(t.requires_grad for t in tensors):
        return _ChunkGRU.apply(*tensors)
    return _recurrence(*tensors, for_backward=False)[0]


__all__ = ["gru_final_hidden"]
