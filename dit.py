"""The flow-matching action head: a small DiT v_psi(x_t, t, C) over the action chunk a (B, T, A)
(paper Eq. 8).

C (B, K, D_c) are condition tokens: H_Q of a branch, or for the baseline every hidden state of
[v, l] (padded, hence `cond_mask`). Flow time, stated once and used everywhere (GR00T's convention):
t = 0 is noise, t = 1 is data, x_t = (1 - t) eps + t a with eps ~ N(0, I) (the paper's a_0 and a_1),
and the loss regresses v_psi on a - eps (Eq. 8). `sample` integrates dx/dt = v_psi by Euler from
t = 0 to 1; `log_prob` (evaluation only) integrates back to the noise.

Conventions
- The paper's velocity v_psi is `vel` in code: v is the observation everywhere else (langforce.py).
- `guidance` is the weight w of guided sampling, vel = vel(C_neg) + w (vel(C) - vel(C_neg)), as in
  LangForcePolicy.act.
- Inputs are checked once, at the public methods: C, t and x_t's shape in `velocity`, the state
  and the actions in `loss`, `sample` and `log_prob` (a subclass that swaps in its own `velocity`,
  as the tests' exact fields do, takes C unchecked).

NOTE (deviations from GR00T's head): a continuous time embedding (GR00T floors t * 1000 to an
integer), the time enters only by adaLN (GR00T also feeds it to its action encoder), one head for
one embodiment.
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
    """Size of the flow-matching action head (FlowMatchingHead): the action chunk (T x A), the width
    of the condition tokens (cond_dim = the backbone's d_model), the optional state token and the
    DiT itself. Validated on construction."""
    action_dim: Annotated[int, "A, size of one action"] = 2
    horizon: Annotated[int, "T, action chunk length"] = 8
    cond_dim: Annotated[int, "D_c, width of the condition tokens C (the VLM's hidden size)"] = 64
    state_dim: Annotated[int, "size of the optional proprioceptive state token (0: no state "
                              "token)"] = 0
    width: Annotated[int, "DiT hidden size"] = 64
    depth: Annotated[int, "number of blocks; even blocks cross-attend to C, odd ones "
                          "self-attend"] = 4
    n_heads: Annotated[int, "attention heads (width must be divisible by it)"] = 4
    mlp_ratio: Annotated[float, "MLP hidden size / width"] = 4.0
    repeats: Annotated[int, "R, fresh (eps, t) draws per sample in the loss (public code: 4)"] = 1
    time_scale: Annotated[float, "the sinusoidal embedding sees t * time_scale (GR00T: 1000 "
                                 "buckets)"] = 1000.0

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            low = 0 if f.name == "state_dim" else 1
            if typing.get_args(f.type)[0] is int and (not isinstance(value, int) or
                                                      isinstance(value, bool) or value < low):
                raise ValueError(f"DiTConfig.{f.name} must be an int >= {low}, got {value!r}")
        if self.width % self.n_heads or self.width % 2:
            raise ValueError(f"width={self.width} must be even and divisible by "
                             f"n_heads={self.n_heads}")
        if not (self.mlp_ratio > 0 and self.time_scale > 0):
            raise ValueError(f"mlp_ratio={self.mlp_ratio} and time_scale={self.time_scale} must "
                             f"be > 0")


# ----------------------------------------------------------------------------------------------
# helpers

def sample_time(n, generator=None, device=None, dtype=torch.float32):
    """(n,) training times by GR00T's rule t = (0.999 - u) / 0.999, u ~ Beta(1.5, 1): biased towards
    noisy t. t lies in [-1/999, 1]: the rule allows a hair below 0, kept as in GR00T."""
    # Beta(1.5, 1) has CDF u^1.5, so u = U^(2/3) by inversion: exact, and seeded by `generator`
    # (torch.distributions.Beta takes no generator).
    u = torch.rand(n, generator=generator, device=device, dtype=dtype) ** (1 / 1.5)
    return (0.999 - u) / 0.999


def timestep_embedding(t, dim, scale):
    """(B,) times -> (B, dim) sinusoidal features of t * scale (cos half, sin half)."""
    # NOTE: continuous; GR00T floors t * 1000 to an integer. A smooth field in t suits the ODE of
    # log_prob.
    half = dim // 2
    i = torch.arange(half, device=t.device, dtype=t.dtype)
    freqs = torch.exp(-math.log(10000.0) * i / half)
    args = (t * scale)[:, None] * freqs[None]  # (B, half)
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


def modulate(x, shift, scale):
    return x * (1 + scale) + shift


# ----------------------------------------------------------------------------------------------
# building blocks

class Attention(nn.Module):
    """Multi-head attention of the tokens x (B, N, W) over context (B_c, M, D_c); context_mask
    (B_c, M) True = attend. B may be R * B_c: each context row then serves R consecutive rows of x
    (the loss's R draws)."""

    def __init__(self, width, context_dim, n_heads):
        super().__init__()
        self.n_heads = n_heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(context_dim, 2 * width)  # keys, values from the context's own width
        self.proj = nn.Linear(width, width)

    def forward(self, x, context, context_mask=None):
        B, N, W = x.shape
        B_c, M, _ = context.shape
        H = self.n_heads
        q = self.q(x).view(B, N, H, W // H).transpose(1, 2)                       # (B, H, N, W/H)
        k, v = self.kv(context).view(B_c, M, 2, H, W // H).permute(2, 0, 3, 1, 4)  # keys, values
        # k, v: (B_c, H, M, W/H) each (v here the attention's values, not the observation)
        mask = None if context_mask is None else context_mask[:, None, None, :]   # (B_c, 1, 1, M)
        if B != B_c:  # each context row serves R = B / B_c consecutive rows of x: projected once
            R = B // B_c
            k, v = k.repeat_interleave(R, dim=0), v.repeat_interleave(R, dim=0)   # (B, H, M, W/H)
            mask = None if mask is None else mask.repeat_interleave(R, dim=0)     # (B, 1, 1, M)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)               # (B, H, N, W/H)
        return self.proj(y.transpose(1, 2).reshape(B, N, W))


class Block(nn.Module):
    """Pre-norm attention (cross to C, or self) + MLP, both modulated by the time embedding
    (adaLN-Zero)."""

    def __init__(self, cfg, cross):
        super().__init__()
        W = cfg.width
        self.cross = cross
        self.norm1 = nn.LayerNorm(W, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(W, cfg.cond_dim if cross else W, cfg.n_heads)
        self.norm2 = nn.LayerNorm(W, elementwise_affine=False, eps=1e-6)
        hidden = int(W * cfg.mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(W, hidden), nn.GELU(approximate="tanh"),
                                 nn.Linear(hidden, W))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(W, 6 * W))  # shift, scale, gate per sublayer

    def forward(self, x, time_emb, cond, cond_mask):
        mods = self.ada(time_emb)[:, None].chunk(6, dim=-1)                  # 6 x (B, 1, W)
        shift1, scale1, gate1, shift2, scale2, gate2 = mods
        h = modulate(self.norm1(x), shift1, scale1)
        h = self.attn(h, cond, cond_mask) if self.cross else self.attn(h, h)
        x = x + gate1 * h
        return x + gate2 * self.mlp(modulate(self.norm2(x), shift2, scale2))


# ----------------------------------------------------------------------------------------------
# the head

class FlowMatchingHead(nn.Module):
    """v_psi(x_t, t, C): the DiT, with the flow-matching loss (Eq. 8), the Euler sampler and
    log_prob.

    The noisy chunk enters as T tokens (after an optional state token); blocks alternate
    cross-attention to C and self-attention; the time enters every block and the output layer by
    adaLN-Zero from a sinusoidal embedding of t * time_scale, and DiT's zero init makes the
    untrained head the identity in every block, predicting vel = 0. `loss`, `sample` and `log_prob`
    reach the network only through `velocity`, so a subclass can swap in any field (the tests plug
    in exact closed-form fields).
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
        self.decoder = nn.Sequential(nn.Linear(W, W), nn.GELU(approximate="tanh"),
                                     nn.Linear(W, cfg.action_dim))
        for layer in [b.ada[-1] for b in self.blocks] + [self.final_ada[-1], self.decoder[-1]]:
            nn.init.zeros_(layer.weight)  # DiT's zero init: each block the identity, vel 0
            nn.init.zeros_(layer.bias)

    def _check_rows(self, B, state=None, actions=None):
        """The state (B, state_dim), given iff the config has one, and finite actions (B, T, A) if
        given: what `loss`, `sample` and `log_prob` take beside C."""
        cfg = self.cfg
        if cfg.state_dim == 0 and state is not None:
            raise ValueError("state given but cfg.state_dim = 0")
        if cfg.state_dim and (state is None or state.shape != (B, cfg.state_dim)):
            got = None if state is None else tuple(state.shape)
            raise ValueError(f"state must be ({B}, {cfg.state_dim}), got {got}")
        if actions is not None:
            if actions.shape != (B, cfg.horizon, cfg.action_dim):
                raise ValueError(f"actions must be ({B}, {cfg.horizon}, {cfg.action_dim}), got "
                                 f"{tuple(actions.shape)}")
            if not torch.isfinite(actions).all():
                raise ValueError("actions has NaN or inf entries")

    def velocity(self, x_t, t, cond, cond_mask=None, state=None):
        """(B, T, A) v_psi(x_t, t, C) at the noisy chunks x_t (B, T, A), times t (B,) and state
        (B, state_dim); C (B_c, K, D_c) finite, its mask bool (B_c, K) with a True in every row.

        cond and cond_mask may have fewer rows than x_t, B = R * B_c: each condition then serves R
        consecutive rows (the loss's R draws per sample), its keys and values projected once."""
        cfg = self.cfg
        if cond.dim() != 3 or cond.shape[-1] != cfg.cond_dim:
            raise ValueError(f"cond must be (B, K, {cfg.cond_dim}), got {tuple(cond.shape)}")
        B_c, K, _ = cond.shape
        if not torch.isfinite(cond).all():
            raise ValueError("cond contains NaN or inf")
        if cond_mask is not None and (cond_mask.shape != (B_c, K) or cond_mask.dtype != torch.bool):
            raise ValueError(f"cond_mask must be bool ({B_c}, {K}), got {cond_mask.dtype} "
                             f"{tuple(cond_mask.shape)}")
        if cond_mask is not None and not cond_mask.any(dim=1).all():
            raise ValueError(f"cond_mask rows {(~cond_mask.any(1)).nonzero().flatten().tolist()} "
                             f"mask every token")
        B, T = x_t.shape[:2]
        if B % B_c:
            raise ValueError(f"x_t has {B} rows, not a multiple of the {B_c} rows of cond")
        if x_t.shape != (B, cfg.horizon, cfg.action_dim):
            raise ValueError(f"x_t must be ({B}, {cfg.horizon}, {cfg.action_dim}), got "
                             f"{tuple(x_t.shape)}")
        if t.shape != (B,):
            raise ValueError(f"t must be ({B},), got {tuple(t.shape)}")
        h = self.action_in(x_t) + self.pos                                   # (B, T, W)
        if self.state_in is not None:
            h = torch.cat([self.state_in(state)[:, None], h], dim=1)         # (B, 1 + T, W)
        # NOTE: time enters by adaLN only; GR00T also feeds it to its action encoder.
        time_emb = self.time_mlp(timestep_embedding(t, cfg.width, cfg.time_scale))  # (B, W)
        for block in self.blocks:
            h = block(h, time_emb, cond, cond_mask)
        shift, scale = self.final_ada(time_emb)[:, None].chunk(2, dim=-1)
        return self.decoder(modulate(self.final_norm(h[:, -T:]), shift, scale))  # (B, T, A)

    def loss(self, actions, cond, cond_mask=None, state=None, generator=None):
        """Eq. 8: MSE between v_psi(x_t, t, C) and a - eps, over all elements and cfg.repeats draws
        of (eps, t)."""
        B = cond.shape[0]
        self._check_rows(B, state, actions)
        R = self.cfg.repeats
        a = actions.repeat_interleave(R, dim=0)                                 # (B * R, T, A)
        state = None if state is None else state.repeat_interleave(R, dim=0)   # (B * R, state_dim)
        eps = torch.randn(a.shape, generator=generator, device=a.device, dtype=a.dtype)
        t = sample_time(B * R, generator, a.device, a.dtype)
        x_t = (1 - t)[:, None, None] * eps + t[:, None, None] * a
        vel = self.velocity(x_t, t, cond, cond_mask, state)  # C not repeated: its keys, values once
        return F.mse_loss(vel, a - eps)

    @torch.no_grad()
    def sample(self, cond, cond_mask=None, state=None, steps=4, generator=None, cond_neg=None,
               cond_neg_mask=None, guidance=1.0):
        """(B, T, A) chunks by Euler from t = 0 (noise) to 1; with cond_neg, guided by the weight w
        = `guidance`: vel = vel(C_neg) + w (vel(C) - vel(C_neg))."""
        if not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps must be an int >= 1, got {steps!r}")
        if not math.isfinite(guidance):
            raise ValueError(f"guidance weight w must be finite, got {guidance!r}")
        if cond_neg is None and cond_neg_mask is not None:
            raise ValueError("cond_neg_mask given without cond_neg")
        B = cond.shape[0]
        if cond_neg is not None and cond_neg.shape[0] != B:
            raise ValueError(f"cond_neg batch {cond_neg.shape[0]} != cond batch {B}")
        self._check_rows(B, state)
        x = torch.randn(B, self.cfg.horizon, self.cfg.action_dim, generator=generator,
                        device=cond.device, dtype=cond.dtype)  # x_0 = eps
        dt = 1.0 / steps
        for i in range(steps):
            t = torch.full((B,), i * dt, device=x.device, dtype=x.dtype)
            vel = self.velocity(x, t, cond, cond_mask, state)
            if cond_neg is not None:
                vel_neg = self.velocity(x, t, cond_neg, cond_neg_mask, state)
                vel = vel_neg + guidance * (vel - vel_neg)
            x = x + dt * vel
        return x

    def velocity_and_divergence(self, x_t, t, cond, cond_mask=None, state=None):
        """vel (B, T, A) and its exact divergence sum_d dvel_d/dx_d (B,), without graphs (evaluation
        only)."""
        B, T, A = x_t.shape
        D = T * A
        with torch.enable_grad():
            x = x_t.detach().requires_grad_(True)
            vel = self.velocity(x, t, cond, cond_mask, state)
            # One vector-Jacobian product per dimension d, with the one-hot e_d for every sample at
            # once, batched by vmap: samples do not interact, so product d gives row d of each
            # sample's Jacobian.
            e = torch.eye(D, device=x.device, dtype=x.dtype).view(D, 1, T, A).expand(D, B, T, A)
            (rows,) = torch.autograd.grad(vel, x, grad_outputs=e, is_grads_batched=True)
        # rows: (D, B, T, A)
        div = rows.view(D, B, D).diagonal(dim1=0, dim2=2).sum(-1)                         # (B,)
        return vel.detach(), div

    def log_prob(self, actions, cond, cond_mask=None, state=None, steps=64):
        """(B,) exact log-density (nats) of the chunks under the flow (instantaneous change of
        variables): log p_1(a) = log N(x_0; 0, I) - int_0^1 div vel(x_t, t) dt, with x_t
        integrated from x_1 = a back to t = 0 by classic RK4 on `steps` equal steps, together
        with the divergence integral. The divergence is exact (autograd: the chunk has only T * A
        dimensions). Evaluation only: the result carries no graph."""
        if not isinstance(steps, int) or steps < 1:
            raise ValueError(f"steps must be an int >= 1, got {steps!r}")
        B = cond.shape[0]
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
            # delta accumulates int_1^0 div dt = -int_0^1 div dt
            delta = delta + h / 6 * (d1 + 2 * d2 + 2 * d3 + d4)
        log_p0 = -0.5 * x.pow(2).flatten(1).sum(-1) - 0.5 * T * A * math.log(2 * math.pi)
        return log_p0 + delta


# ----------------------------------------------------------------------------------------------
if __name__ == "__main__":
    # A 2-mode toy: one condition, and the data chunk is +m or -m with equal probability. A
    # regression head would average the modes to 0; the flow should put half of its samples on each.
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
        if step % 100 == 0:  # two modes: the loss falls, not to 0 (a - eps is no function of x_t)
            print(f"step {step:4d}  loss {loss.item():.4f}")
    x = head.sample(cond.expand(200, -1, -1), generator=torch.Generator().manual_seed(1))
    near_plus = ((x - m).flatten(1).norm(dim=1) < 0.5).float().mean().item()
    near_minus = ((x + m).flatten(1).norm(dim=1) < 0.5).float().mean().item()
    print(f"200 samples (4 Euler steps): {near_plus:.0%} near +m, {near_minus:.0%} near -m")
    print("+m:", m.flatten().numpy().round(2))
    near = x[(x - m).flatten(1).norm(dim=1) < 0.5]
    print("mean of the samples near +m:", near.mean(0).flatten().numpy().round(2))
    pts = torch.stack([m, -m, torch.zeros_like(m)])
    lp = head.log_prob(pts, cond.expand(3, -1, -1), steps=32)
    print(f"log_prob (RK4, 32 steps) at +m {lp[0]:.2f}, -m {lp[1]:.2f}, between the modes "
          f"{lp[2]:.2f} nats")
