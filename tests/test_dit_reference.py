"""The head against a naive reference: its previous implementation, written out here, which repeats C for every
draw of (eps, t) and projects it in every block call. dit.py projects each condition's keys and values once per
sample and repeats them (Attention), and reaches the network only through `velocity`.

Tolerances: the two compute the same sums in another grouping (a projection weight's gradient sums the B * R rows
per sample first, then over samples; matmuls may block differently at other row counts), so they agree to
rounding, not to the bit. TOL64 = 1e-12 is 4 orders above float64's rounding (measured <= 7e-16 relative to the
largest entry); TOL32 = 2e-6 is 5x the largest float32 difference measured here (4e-7 of the largest entry) and 30x
its unit roundoff. A row paired with the wrong condition moves the numbers by O(0.1-1) (checked below).
"""
import pytest
import torch
import torch.nn.functional as F

from backbones import randomise_zero_init
from dit import DiTConfig, FlowMatchingHead, modulate, sample_time, timestep_embedding

torch.set_num_threads(1)
TOL = {torch.float64: 1e-12, torch.float32: 2e-6}


def close(got, want, tol):
    """|got - want| <= tol * max |want| everywhere: an error relative to the tensor's scale."""
    return (got - want).abs().max().item() <= tol * max(want.abs().max().item(), 1e-30)


def naive_attention(attn, x, kv, kv_mask):
    B, N, W = x.shape
    M, H = kv.shape[1], attn.n_heads
    q = F.linear(x, attn.q.weight, attn.q.bias).view(B, N, H, W // H).transpose(1, 2)
    k, v = F.linear(kv, attn.kv.weight, attn.kv.bias).view(B, M, 2, H, W // H).permute(2, 0, 3, 1, 4)
    mask = None if kv_mask is None else kv_mask[:, None, None, :]
    y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    return F.linear(y.transpose(1, 2).reshape(B, N, W), attn.proj.weight, attn.proj.bias)


def naive_velocity(head, x_t, t, cond, cond_mask=None, state=None):
    """The previous FlowMatchingHead.velocity: one condition row per row of x_t, every block projects C itself."""
    T = x_t.shape[1]
    h = head.action_in(x_t) + head.pos
    if head.state_in is not None:
        h = torch.cat([head.state_in(state)[:, None], h], dim=1)
    c = head.time_mlp(timestep_embedding(t, head.cfg.width, head.cfg.time_scale))
    for b in head.blocks:
        shift1, scale1, gate1, shift2, scale2, gate2 = b.ada(c)[:, None].chunk(6, dim=-1)
        y = modulate(b.norm1(h), shift1, scale1)
        y = naive_attention(b.attn, y, cond, cond_mask) if b.cross else naive_attention(b.attn, y, y, None)
        h = h + gate1 * y
        h = h + gate2 * b.mlp(modulate(b.norm2(h), shift2, scale2))
    shift, scale = head.final_ada(c)[:, None].chunk(2, dim=-1)
    return head.decoder(modulate(head.final_norm(h[:, -T:]), shift, scale))


def naive_loss(head, actions, cond, cond_mask=None, state=None, generator=None):
    """The previous FlowMatchingHead.loss: C, its mask and the state repeated R times, then the field."""
    B = actions.shape[0]
    R = head.cfg.repeats
    rep = lambda z: None if z is None else z.repeat_interleave(R, dim=0)  # noqa: E731
    a, cond, cond_mask, state = rep(actions), rep(cond), rep(cond_mask), rep(state)
    eps = torch.randn(a.shape, generator=generator, device=a.device, dtype=a.dtype)
    t = sample_time(B * R, generator, a.device, a.dtype)
    x_t = (1 - t)[:, None, None] * eps + t[:, None, None] * a
    return F.mse_loss(naive_velocity(head, x_t, t, cond, cond_mask, state), a - eps)


def naive_sample(head, cond, cond_mask=None, state=None, steps=4, generator=None, cond_neg=None,
                 guidance=1.0):
    B = cond.shape[0]
    x = torch.randn(B, head.cfg.horizon, head.cfg.action_dim, generator=generator, dtype=cond.dtype)
    for i in range(steps):
        t = torch.full((B,), i / steps, dtype=x.dtype)
        v = naive_velocity(head, x, t, cond, cond_mask, state)
        if cond_neg is not None:
            v_neg = naive_velocity(head, x, t, cond_neg, None, state)
            v = v_neg + guidance * (v - v_neg)
        x = x + v / steps
    return x


def random_head(dtype, **kw):
    """A head at the project's proportions whose zero-initialised layers are randomised (a non-trivial field)."""
    torch.manual_seed(0)
    cfg = DiTConfig(**{**dict(action_dim=2, horizon=8, cond_dim=16, width=32, depth=4, n_heads=4, state_dim=2,
                              repeats=4), **kw})
    return randomise_zero_init(FlowMatchingHead(cfg).to(dtype))


def batch(head, dtype, B=6, K=5, masked=True):
    g = torch.Generator().manual_seed(1)
    cfg = head.cfg
    cond = torch.randn(B, K, cfg.cond_dim, generator=g, dtype=dtype).requires_grad_(True)
    mask = (torch.arange(K)[None] < torch.randint(1, K + 1, (B, 1), generator=g)) if masked else None
    state = torch.randn(B, cfg.state_dim, generator=g, dtype=dtype) if cfg.state_dim else None
    actions = torch.randn(B, cfg.horizon, cfg.action_dim, generator=g, dtype=dtype)
    return actions, cond, mask, state


def loss_and_grads(head, fn, actions, cond, mask, state):
    head.zero_grad(set_to_none=True)
    cond = cond.detach().requires_grad_(True)
    loss = fn(head, actions, cond, mask, state, torch.Generator().manual_seed(7))
    loss.backward()
    return loss.detach(), {n: p.grad.clone() for n, p in head.named_parameters()}, cond.grad.clone()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("kw,masked", [(dict(), True), (dict(), False), (dict(repeats=1), True),
                                       (dict(state_dim=0, depth=2), True), (dict(depth=6), True)])
def test_loss_and_gradients_match_the_naive_reference(dtype, kw, masked):
    head = random_head(dtype, **kw)
    actions, cond, mask, state = batch(head, dtype, masked=masked)
    l1, g1, c1 = loss_and_grads(head, lambda h, *a: h.loss(*a[:4], generator=a[4]), actions, cond, mask, state)
    l0, g0, c0 = loss_and_grads(head, lambda h, *a: naive_loss(h, *a[:4], generator=a[4]), actions, cond, mask, state)
    assert l0.item() > 0.1  # a non-trivial loss
    assert close(l1, l0, TOL[dtype])
    assert g1.keys() == g0.keys()
    for n in g0:
        assert g0[n].abs().max() > 0 and close(g1[n], g0[n], TOL[dtype]), n
    assert c0.abs().max() > 0 and close(c1, c0, TOL[dtype])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("guided", [False, True])
def test_sample_matches_the_naive_reference(dtype, guided):
    head = random_head(dtype)
    _, cond, mask, state = batch(head, dtype)
    cond = cond.detach()
    kw = dict(cond_neg=cond.flip(0), guidance=2.0) if guided else {}
    mask = None if guided else mask
    got = head.sample(cond, mask, state, generator=torch.Generator().manual_seed(3), **kw)
    want = naive_sample(head, cond, mask, state, generator=torch.Generator().manual_seed(3), **kw)
    assert close(got, want, TOL[dtype])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_a_condition_serves_its_consecutive_rows(dtype):
    # velocity with C (B, K, D_c) and x_t (R * B, T, A) is the reference field with C repeated row by row
    head = random_head(dtype)
    _, cond, mask, _ = batch(head, dtype)
    cond, R, B = cond.detach(), 3, cond.shape[0]
    g = torch.Generator().manual_seed(4)
    x = torch.randn(R * B, head.cfg.horizon, head.cfg.action_dim, generator=g, dtype=dtype)
    t, state = torch.rand(R * B, generator=g, dtype=dtype), torch.randn(R * B, 2, generator=g, dtype=dtype)
    with torch.no_grad():
        got = head.velocity(x, t, cond, mask, state)
        rep = lambda z: z.repeat_interleave(R, dim=0)  # noqa: E731
        want = naive_velocity(head, x, t, rep(cond), rep(mask), state)
        assert close(got, want, TOL[dtype])
        assert close(head.velocity(x, t, rep(cond), rep(mask), state), want, TOL[dtype])  # R = 1: the plain case
        wrong = naive_velocity(head, x, t, rep(cond.flip(0)), rep(mask.flip(0)), state)  # rows paired wrongly
        assert (wrong - want).abs().max() > 1e4 * TOL[dtype] * want.abs().max()
    with pytest.raises(ValueError, match=r"x_t has 18 rows, not a multiple of the 4 rows of cond"):
        head.velocity(x, t, cond[:4], mask[:4], state)


def test_a_swapped_in_velocity_still_serves_loss_and_sample():
    calls = []

    class Counted(FlowMatchingHead):
        def velocity(self, x_t, t, cond, cond_mask=None, state=None):
            calls.append((x_t.shape[0], cond.shape[0]))
            return torch.zeros_like(x_t)

    head = Counted(DiTConfig(action_dim=2, horizon=3, cond_dim=8, width=32, depth=2, n_heads=4, repeats=3))
    head.loss(torch.randn(5, 3, 2), torch.randn(5, 2, 8))
    head.sample(torch.randn(5, 2, 8), steps=2)
    assert calls == [(15, 5), (5, 5), (5, 5)]  # the loss's 3 draws per condition, then one call per Euler step
