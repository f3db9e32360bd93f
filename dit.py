"""The flow-matching action head: a small DiT v_psi(x_t, t, C) over the action chunk a (B, T, A) (paper Eq. 8).

C (B, K, D_c) are condition tokens: H_Q of a branch, or for the baseline every hidden state of [v, l] (padded,
hence `cond_mask`). Flow time, stated once and used everywhere (GR00T's convention): t = 0 is noise, t = 1 is data,
x_t = (1 - t) eps + t a with eps ~ N(0, I) (the paper's a_0 and a_1), and the loss regresses v on a - eps (Eq. 8).
`sample` integrates dx/dt = v by Euler from t = 0 to 1; `log_prob` (evaluation only) integrates back to the noise.
NOTE (deviations from GR00T's head): a continuous time embedding (GR00T floors t * 1000 to an integer), the time
enters only by adaLN (GR00T also feeds it to its action encoder), one head for one embodiment.
"""
import math
import typing
from dataclasses import dataclass, fields
from typing import Annotated

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class DiTConfig:
    """Size of the flow-matching action head (FlowMatchingHead): the action chunk (T x A), the width of the
    condition tokens (cond_dim = the backbone's d_model), the optional state token and the DiT itself.
    Validated on construction."""
    action_dim: Annotated[int, "A, size of one action"] = 2
    horizon: Annotated[int, "T, action chunk length"] = 8
    cond_dim: Annotated[int, "D_c, width of the condition tokens C (the VLM's hidden size)"] = 64
    state_dim: Annotated[int, "size of the optional proprioceptive state token (0: no state token)"] = 0
    width: Annotated[int, "DiT hidden size"] = 64
    depth: Annotated[int, "number of blocks; even blocks cross-attend to C, odd ones self-attend"] = 4
    n_heads: Annotated[int, "attention heads (width must be divisible by it)"] = 4
    mlp_ratio: Annotated[float, "MLP hidden size / width"] = 4.0
    repeats: Annotated[int, "R, fresh (eps, t) draws per sample in the loss (public code: 4)"] = 1
    time_scale: Annotated[float, "the sinusoidal embedding sees t * time_scale (GR00T: 1000 buckets)"] = 1000.0

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            low = 0 if f.name == "state_dim" else 1
            if typing.get_args(f.type)[0] is int and (not isinstance(v, int) or isinstance(v, bool) or v < low):
                raise ValueError(f"DiTConfig.{f.name} must be an int >= {low}, got {v!r}")
        if self.width % self.n_heads or self.width % 2:
            raise ValueError(f"width={self.width} must be even and divisible by n_heads={self.n_heads}")
        if not (self.mlp_ratio > 0 and self.time_scale > 0):
            raise ValueError(f"mlp_ratio={self.mlp_ratio} and time_scale={self.time_scale} must be > 0")


# ----------------------------------------------------------------------------------------------
# helpers

def sample_time(n, generator=None, device=None, dtype=torch.float32):
    """(n,) training times by GR00T's rule t = (0.999 - u) / 0.999, u ~ Beta(1.5, 1): biased towards noisy t.
    t lies in [-1/999, 1]: the rule allows a hair below 0, kept as in GR00T."""
    # Beta(1.5, 1) has CDF u^1.5, so u = U^(2/3) by inversion: exact, and seeded by `generator`
    # (torch.distributions.Beta takes no generator).
    u = torch.rand(n, generator=generator, device=device, dtype=dtype) ** (1 / 1.5)
    return (0.999 - u) / 0.999


def timestep_embedding(t, dim, scale):
    """(B,) times -> (B, dim) sinusoidal features of t * scale (cos half, sin half)."""
    # NOTE: continuous; GR00T floors t * 1000 to an integer. A smooth field in t suits the ODE of log_prob.
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=t.dtype) / half)
    args = (t * scale)[:, None] * freqs[None]  # (B, half)
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def modulate(x, shift, scale):
    return x * (1 + scale) + shift


# ----------------------------------------------------------------------------------------------
# building blocks

class Attention(nn.Module):
    """Multi-head attention of the tokens x (B, N, W) over context (B_c, M, D_c); context_mask (B_c, M) True =
    attend. B may be R * B_c: each context row then serves R consecutive rows of x (the loss's R draws)."""

    def __init__(self, width, context_dim, n_heads):
        super().__init__()
        self.n_heads = n_heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(context_dim, 2 * width)  # keys and values straight from the context's own width
        self.proj = nn.Linear(width, width)

    def forward(self, x, context, context_mask=None):
        B, N, W = x.shape
        B_c, M, _ = context.shape
        H = self.n_heads
        q = self.q(x).view(B, N, H, W // H).transpose(1, 2)                          # (B, H, N, W/H)
        k, v = self.kv(context).view(B_c, M, 2, H, W // H).permute(2, 0, 3, 1, 4)    # each (B_c, H, M, W/H)
        mask = None if context_mask is None else context_mask[:, None, None, :]      # (B_c, 1, 1, M)
        if B != B_c:  # each context row serves R = B / B_c consecutive rows of x: projected once, then repeated
            R = B // B_c
            k, v = k.repeat_interleave(R, dim=0), v.repeat_interleave(R, dim=0)          # each (B, H, M, W/H)
            mask = None if mask is None else mask.repeat_interleave(R, dim=0)            # (B, 1, 1, M)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)                  # (B, H, N, W/H)
        return self.proj(y.transpose(1, 2).reshape(B, N, W))


class Block(nn.Module):
    """Pre-norm attention (cross to C, or self) + MLP, both modulated by the time embedding (adaLN-Zero)."""

    def __init__(self, cfg, cross):
        super().__init__()
        W = cfg.width
        self.cross = cross
        self.norm1 = nn.LayerNorm(W, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(W, cfg.cond_dim if cross else W, cfg.n_heads)
        self.norm2 = nn.LayerNorm(W, elementwise_affine=False, eps=1e-6)
        hidden = int(W * cfg.mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(W, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, W))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(W, 6 * W))  # shift, scale, gate for each sublayer

    def forward(self, x, time_emb, cond, cond_mask):
        shift1, scale1, gate1, shift2, scale2, gate2 = self.ada(time_emb)[:, None].chunk(6, dim=-1)  # (B, 1, W) each
        h = modulate(self.norm1(x), shift1, scale1)
        h = self.attn(h, cond, cond_mask) if self.cross else self.attn(h, h)
        x = x + gate1 * h
        return x + gate2 * self.mlp(modulate(self.norm2(x), shift2, scale2))


# ----------------------------------------------------------------------------------------------
# the head

class FlowMatchingHead(nn.Module):
    """v_psi(x_t, t, C): the DiT, with the flow-matching loss (Eq. 8), the Euler sampler and log_prob.

    The noisy chunk enters as T tokens (after an optional state token); blocks alternate cross-attention to C and
    self-attention; the time enters every block and the output layer by adaLN-Zero from a sinusoidal embedding of
    t * time_scale, and DiT's zero init makes the untrained head the identity in every block, predicting v = 0.
    `loss`, `sample` and `log_prob` reach the network only through `velocity`, so a subclass can swap in any
    field (the tests plug in exact closed-form fields).
    """

    def __init__(self, cfg: DiTConfig):
        super().__init__()
        self.cfg = cfg
        W = cfg.width
        self.action_in = nn.Linear(cfg.action_dim, W)
        self.pos = nn.Parameter(0.02 * torch.randn(1, cfg.horizon, W))  # learned position embedding
        self.state_in = nn.Linear(cfg.state_dim, W) if cfg.state_dim else None
        self.time_mlp = nn.Sequential(nn.Linear(W, W), nn.SiLU(), nn.Linear(W, W))
        self.blocks = nn.ModuleList(Block(cfg, cross=(i % 2 == 0)) for i in range(cfg.depth))
        self.final_norm = nn.LayerNorm(W, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(W, 2 * W))
        self.decoder = nn.Sequential(nn.Linear(W, W), nn.GELU(approximate="tanh"), nn.Linear(W, cfg.action_dim))
        for layer in [b.ada[-1] for b in self.blocks] + [self.final_ada[-1], self.decoder[-1]]:
            nn.init.zeros_(layer.weight)  # DiT's zero init: each block starts as the identity, v starts at 0
            nn.init.zeros_(layer.bias)

    # -- input checks (every public method runs them, so a swapped-in `velocity` is checked too) --
    def _check_cond(self, cond, cond_mask=None):
        """C (B_c, K, D_c) finite, its mask bool (B_c, K) with a True in every row; returns B_c."""
        if cond.dim() != 3 or cond.shape[-1] != self.cfg.cond_dim:
            raise ValueError(f"cond must be (B, K, {self.cfg.cond_dim}), got {tuple(cond.shape)}")
        B, K, _ = cond.shape
        if not torch.isfinite(cond).all():
            raise ValueError("cond contains NaN or inf")
        if cond_mask is not None:
            if cond_mask.shape != (B, K) or cond_mask.dtype != torch.bool:
                raise ValueError(f"cond_mask must be bool ({B}, {K}), got {cond_mask.dtype} {tuple(cond_mask.shape)}")
            if not cond_mask.any(dim=1).all():
                raise ValueError(f"cond_mask rows {(~cond_mask.any(1)).nonzero().flatten().tolist()} mask every token")
        return B

    def _check_rows(self, B, state=None, chunks=None, name="actions"):
        """The state (B, state_dim), given iff the config has one, and finite chunks (B, T, A) if given."""
        cfg = self.cfg
        if cfg.state_dim == 0 and state is not None:
            raise ValueError("state given but cfg.state_dim = 0")
        if cfg.state_dim and (state is None or state.shape != (B, cfg.state_dim)):
            got = None if state is None else tuple(state.shape)
            raise ValueError(f"state must be ({B}, {cfg.state_dim}), got {got}")
        if chunks is not None:
            if chunks.shape != (B, cfg.horizon, cfg.action_dim):
                raise ValueError(f"{name} must be ({B}, {cfg.horizon}, {cfg.action_dim}), got {tuple(chunks.shape)}")
            if not torch.isfinite(chunks).all():
                raise ValueError(f"{name} has NaN or inf entries")

    def velocity(self, x_t, t, cond, cond_mask=None, state=None):
        """(B, T, A) v_psi(x_t, t, C) at the noisy chunks x_t (B, T, A), times t (B,) and state (B, state_dim).

        cond (B_c, K, D_c) and cond_mask (B_c, K) may have fewer rows than x_t, B = R * B_c: each condition then
        serves R consecutive rows (the loss's R draws per sample), its keys and values projected once."""
        B_c = self._check_cond(cond, cond_mask)
        B, T = x_t.shape[:2]
        if B % B_c:
            raise ValueError(f"x_t has {B} rows, not a multiple of the {B_c} rows of cond")
        self._check_rows(B, state, x_t, name="x_t")
        if t.shape != (B,):
            raise ValueError(f"t must be ({B},), got {tuple(t.shape)}")
        h = self.action_in(x_t) + self.pos                                   # (B, T, W)
        if self.state_in is not None:
            h = torch.cat([self.state_in(state)[:, None], h], dim=1)         # (B, 1 + T, W)
        # NOTE: time enters by adaLN only; GR00T also feeds it to its action encoder.
        time_emb = self.time_mlp(timestep_embedding(t, self.cfg.width, self.cfg.time_scale))  # (B, W)
        for block in self.blocks:
            h = block(h, time_emb, cond, cond_mask)
        shift, scale = self.final_ada(time_emb)[:, None].chunk(2, dim=-1)
        return self.decoder(modulate(self.final_norm(h[:, -T:]), shift, scale))  # (B, T, A)

    def loss(self, actions, cond, cond_mask=None, state=None, generator=None):
        """Eq. 8: MSE between v(x_t, t, C) and a - eps, over all elements and cfg.repeats draws of (eps, t)."""
        B = self._check_cond(cond, cond_mask)
        self._check_rows(B, state, actions)
        R = self.cfg.repeats
        a = actions.repeat_interleave(R, dim=0)                                   # (B * R, T, A)
        state = None if state is None else state.repeat_interleave(R, dim=0)     # (B * R, state_dim)
        eps = torch.randn(a.shape, generator=generator, device=a.device, dtype=a.dtype)
        t = sample_time(B * R, generator, a.device, a.dtype)
        x_t = (1 - t)[:, None, None] * eps + t[:, None, None] * a
        v = self.velocity(x_t, t, cond, cond_mask, state)  # C itself, not repeated: its keys and values once per sample
        return F.mse_loss(v, a - eps)

    @torch.no_grad()
    def sample(self, cond, cond_mask=None, state=None, steps=4, generator=None, cond_neg=None, cond_neg_mask=None,
               w=1.0):
        """(B, T, A) chunks by Euler from t = 0 (noise) to 1; with cond_neg, v = v(C_neg) + w (v(C) - v(C_neg))."""
        if not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps must be an int >= 1, got {steps!r}")
        if not math.isfinite(w):
            raise ValueError(f"w must be finite, got {w!r}")
        if cond_neg is None and cond_neg_mask is not None:
            raise ValueError("cond_neg_mask given without cond_neg")
        B = self._check_cond(cond, cond_mask)
        self._check_rows(B, state)
        if cond_neg is not None and self._check_cond(cond_neg, cond_neg_mask) != B:
            raise ValueError(f"cond_neg batch {cond_neg.shape[0]} != cond batch {B}")
        x = torch.randn(B, self.cfg.horizon, self.cfg.action_dim, generator=generator, device=cond.device,
                        dtype=cond.dtype)  # x_0 = eps
        dt = 1.0 / steps
        for i in range(steps):
            t = torch.full((B,), i * dt, device=x.device, dtype=x.dtype)
            v = self.velocity(x, t, cond, cond_mask, state)
            if cond_neg is not None:
                v_neg = self.velocity(x, t, cond_neg, cond_neg_mask, state)
                v = v_neg + w * (v - v_neg)
            x = x + dt * v
        return x

    def velocity_and_divergence(self, x_t, t, cond, cond_mask=None, state=None):
        """v (B, T, A) and its exact divergence sum_d dv_d/dx_d (B,), without graphs (evaluation only)."""
        B, T, A = x_t.shape
        D = T * A
        with torch.enable_grad():
            x = x_t.detach().requires_grad_(True)
            v = self.velocity(x, t, cond, cond_mask, state)
            # One vector-Jacobian product per dimension d, with the one-hot e_d for every sample at once,
            # batched by vmap: samples do not interact, so product d gives row d of each sample's Jacobian.
            e = torch.eye(D, device=x.device, dtype=x.dtype).view(D, 1, T, A).expand(D, B, T, A)
            (rows,) = torch.autograd.grad(v, x, grad_outputs=e, is_grads_batched=True)  # (D, B, T, A)
        div = rows.view(D, B, D).diagonal(dim1=0, dim2=2).sum(-1)                       # (B,)
        return v.detach(), div

    def log_prob(self, actions, cond, cond_mask=None, state=None, steps=64):
        """(B,) exact log-density (nats) of the chunks under the flow (instantaneous change of variables):
        log p_1(a) = log N(x_0; 0, I) - int_0^1 div v(x_t, t) dt, with x_t integrated from x_1 = a back to
        t = 0 by classic RK4 on `steps` equal steps, together with the divergence integral. The divergence is
        exact (autograd: the chunk has only T * A dimensions). Evaluation only: the result carries no graph."""
        if not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps must be an int >= 1, got {steps!r}")
        B = self._check_cond(cond, cond_mask)
        self._check_rows(B, state, actions)
        T, A = actions.shape[1:]
        x, delta = actions.detach(), torch.zeros(B, device=actions.device, dtype=actions.dtype)
        f = lambda x, t: self.velocity_and_divergence(x, t, cond, cond_mask, state)  # noqa: E731
        h = -1.0 / steps  # backwards: data (t = 1) -> noise (t = 0)
        for i in range(steps):
            t = torch.full((B,), 1.0 + i * h, device=x.device, dtype=x.dtype)
            k1, d1 = f(x, t)
            k2, d2 = f(x + 0.5 * h * k1, t + 0.5 * h)
            k3, d3 = f(x + 0.5 * h * k2, t + 0.5 * h)
            k4, d4 = f(x + h * k3, t + h)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            delta = delta + h / 6 * (d1 + 2 * d2 + 2 * d3 + d4)  # accumulates int_1^0 div dt = -int_0^1 div dt
        log_p0 = -0.5 * x.pow(2).flatten(1).sum(-1) - 0.5 * T * A * math.log(2 * math.pi)
        return log_p0 + delta


# ----------------------------------------------------------------------------------------------
if __name__ == "__main__":
    # A 2-mode toy: one condition, and the data chunk is +m or -m with equal probability. A regression
    # head would average the modes to 0; the flow should put half of its samples on each.
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = DiTConfig(horizon=4, cond_dim=16, depth=2)
    head = FlowMatchingHead(cfg)
    print(f"parameters: {sum(p.numel() for p in head.parameters()):,}")
    m = torch.linspace(-1, 1, cfg.horizon * cfg.action_dim).view(cfg.horizon, cfg.action_dim)
    cond = torch.randn(1, 3, cfg.cond_dim)
    opt = torch.optim.AdamW(head.parameters(), lr=2e-3, weight_decay=0.0)
    g = torch.Generator().manual_seed(0)
    for step in range(601):
        sign = torch.randint(0, 2, (64, 1, 1), generator=g) * 2 - 1.0
        loss = head.loss(sign * m, cond.expand(64, -1, -1), generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 100 == 0:  # two modes: the loss falls, but not to 0 (a - eps is not a function of x_t)
            print(f"step {step:4d}  loss {loss.item():.4f}")
    x = head.sample(cond.expand(200, -1, -1), generator=torch.Generator().manual_seed(1))
    near_plus = ((x - m).flatten(1).norm(dim=1) < 0.5).float().mean().item()
    near_minus = ((x + m).flatten(1).norm(dim=1) < 0.5).float().mean().item()
    print(f"200 samples (4 Euler steps): {near_plus:.0%} near +m, {near_minus:.0%} near -m")
    print("+m:", m.flatten().numpy().round(2))
    print("mean of the samples near +m:", x[(x - m).flatten(1).norm(dim=1) < 0.5].mean(0).flatten().numpy().round(2))
    pts = torch.stack([m, -m, torch.zeros_like(m)])
    lp = head.log_prob(pts, cond.expand(3, -1, -1), steps=32)
    print(f"log_prob (RK4, 32 steps) at +m {lp[0]:.2f}, -m {lp[1]:.2f}, between the modes {lp[2]:.2f} nats")
