"""Tests of dit.py against closed forms: the one-point flow, a Gaussian flow, Beta(1.5, 1), brute-force Jacobians."""
import math

import pytest
import torch

from backbones import randomise_zero_init
from dit import DiTConfig, FlowMatchingHead, sample_time

torch.set_num_threads(1)
F64 = torch.float64
SMALL = dict(action_dim=2, horizon=3, cond_dim=8, width=32, depth=2, n_heads=4)


def random_head(seed=0, **kw):
    """A head whose zero-initialised layers are randomised too, so its field is a non-trivial function."""
    torch.manual_seed(seed)
    return randomise_zero_init(FlowMatchingHead(DiTConfig(**{**SMALL, **kw})))


class PointField(FlowMatchingHead):
    """The exact marginal field of the one-point data set {a*}: v(x, t) = (a* - x) / (1 - t)."""

    def __init__(self, cfg, a_star):
        super().__init__(cfg)
        self.a_star = a_star

    def velocity(self, x_t, t, cond, cond_mask=None, state=None):
        return (self.a_star - x_t) / (1 - t)[:, None, None]


class GaussianField(FlowMatchingHead):
    """The exact marginal field of data N(mu, s^2) (per element) under x_t = (1 - t) eps + t a.
    x_t ~ N(t mu, sig_t^2) with sig_t^2 = (1 - t)^2 + t^2 s^2, and v = E[a - eps | x_t]
    = mu + Cov(a - eps, x_t) / sig_t^2 (x - t mu), with Cov(a - eps, x_t) = t s^2 - (1 - t)."""

    def __init__(self, cfg, mu, s):
        super().__init__(cfg)
        self.mu, self.s = mu, s

    def velocity(self, x_t, t, cond, cond_mask=None, state=None):
        t = t[:, None, None]
        var = (1 - t) ** 2 + t**2 * self.s**2
        return self.mu + (t * self.s**2 - (1 - t)) / var * (x_t - t * self.mu)


# -- 7. the flow convention -------------------------------------------------------------------

@pytest.mark.parametrize("steps", [1, 2, 3, 4, 7, 16])
def test_euler_with_exact_field_lands_on_the_point(steps):
    cfg = DiTConfig(**SMALL)
    a_star = torch.randn(3, 2, dtype=F64, generator=torch.Generator().manual_seed(1))
    head = PointField(cfg, a_star)
    x = head.sample(torch.zeros(5, 1, 8, dtype=F64), steps=steps, generator=torch.Generator().manual_seed(2))
    assert torch.allclose(x, a_star.expand(5, -1, -1), atol=1e-12, rtol=0)


def test_fm_loss_of_exact_field_is_zero_for_one_point():
    # For one point the conditional target a* - eps equals the marginal field at x_t, so the loss is 0
    # exactly when x_t = (1 - t) eps + t a* and the target is a - eps; a flipped target gives 4|a* - eps|^2.
    cfg = DiTConfig(**SMALL, repeats=4)
    a_star = torch.randn(3, 2, dtype=F64, generator=torch.Generator().manual_seed(1))
    loss = PointField(cfg, a_star).loss(a_star.expand(256, -1, -1), torch.zeros(256, 1, 8, dtype=F64),
                                        generator=torch.Generator().manual_seed(3))
    assert loss.item() < 1e-20
    wrong = PointField(cfg, a_star + 0.5).loss(a_star.expand(256, -1, -1), torch.zeros(256, 1, 8, dtype=F64),
                                               generator=torch.Generator().manual_seed(3))
    assert wrong.item() > 0.1


def test_loss_interpolation_target_and_repeats():
    # Record what the loss feeds the field; eps is the loss's first draw from the generator.
    seen = {}

    class Zero(FlowMatchingHead):
        def velocity(self, x_t, t, cond, cond_mask=None, state=None):
            seen.update(x_t=x_t, t=t, cond=cond)
            return torch.zeros_like(x_t)

    B, R = 5, 3
    a = torch.randn(B, 3, 2, dtype=F64)
    cond = torch.randn(B, 2, 8, dtype=F64)
    loss = Zero(DiTConfig(**SMALL, repeats=R)).loss(a, cond, generator=torch.Generator().manual_seed(4))
    eps = torch.randn(B * R, 3, 2, dtype=F64, generator=torch.Generator().manual_seed(4))
    a_rep = a.repeat_interleave(R, 0)  # each sample R times, each with its own (eps, t)
    t = seen["t"]
    assert t.shape == (B * R,) and seen["cond"] is cond  # C once per sample: velocity gives it to its R rows
    assert torch.unique(t).numel() == B * R
    assert torch.allclose(seen["x_t"], (1 - t)[:, None, None] * eps + t[:, None, None] * a_rep, atol=1e-14)
    assert torch.allclose(loss, ((a_rep - eps) ** 2).mean(), atol=1e-14)  # MSE of v = 0 against a - eps


def test_time_sampler_matches_beta_rule():
    n = 200_000
    t = sample_time(n, torch.Generator().manual_seed(5), dtype=F64)
    # t = 1 - u / 0.999, u ~ Beta(1.5, 1): E[u] = 1.5 / 2.5, Var[u] = 1.5 / (2.5^2 * 3.5).
    mean = 1 - 0.6 / 0.999
    sd = math.sqrt(1.5 / (2.5**2 * 3.5)) / 0.999
    assert abs(t.mean().item() - mean) < 4 * sd / math.sqrt(n)  # 4 standard errors (SE = 5.9e-4)
    assert t.min() >= -1 / 999 - 1e-12 and t.max() <= 1
    for s in (0.1, 0.5, 0.9):  # CDF: P(t <= s) = P(u >= 0.999 (1 - s)) = 1 - (0.999 (1 - s))^1.5
        p = 1 - (0.999 * (1 - s)) ** 1.5
        assert abs((t <= s).double().mean().item() - p) < 4 * math.sqrt(p * (1 - p) / n)
    assert torch.equal(t, sample_time(n, torch.Generator().manual_seed(5), dtype=F64))


# -- 8. log_prob ------------------------------------------------------------------------------

def test_log_prob_of_gaussian_flow_matches_closed_form():
    g = torch.Generator().manual_seed(6)
    mu = torch.randn(3, 2, dtype=F64, generator=g)
    s = 0.5 + 1.5 * torch.rand(3, 2, dtype=F64, generator=g)
    head = GaussianField(DiTConfig(**SMALL), mu, s)
    a = torch.cat([mu + s * torch.randn(4, 3, 2, dtype=F64, generator=g), (mu + 3 * s)[None], mu[None]])
    exact = (-0.5 * ((a - mu) / s) ** 2 - s.log() - 0.5 * math.log(2 * math.pi)).flatten(1).sum(-1)
    with torch.no_grad():  # log_prob must not depend on the caller's grad mode
        got = head.log_prob(a, torch.zeros(6, 1, 8, dtype=F64), steps=64)
    assert torch.allclose(got, exact, atol=1e-3, rtol=0)


def test_divergence_matches_brute_force_jacobian():
    head = random_head(7, state_dim=2).double()
    B = 3
    x, t = torch.randn(B, 3, 2, dtype=F64), torch.rand(B, dtype=F64)
    cond, state = torch.randn(B, 4, 8, dtype=F64), torch.randn(B, 2, dtype=F64)
    mask = torch.tensor([[True] * 4, [True, True, False, False], [True, False, False, False]])
    v, div = head.velocity_and_divergence(x, t, cond, mask, state)
    for b in range(B):  # one sample at a time, full 6 x 6 Jacobian
        sl = slice(b, b + 1)
        f = lambda xb: head.velocity(xb[None], t[sl], cond[sl], mask[sl], state[sl])[0].flatten()  # noqa: E731
        jac = torch.autograd.functional.jacobian(f, x[b]).reshape(6, 6)
        assert torch.allclose(div[b], jac.trace(), atol=1e-10)
        assert torch.allclose(v[b].flatten(), f(x[b]), atol=1e-12)
    assert div.abs().min() > 1e-3  # a field with a non-trivial divergence


def test_density_of_a_1d_network_flow_integrates_to_one():
    head = random_head(8, action_dim=1, horizon=1).double()
    grid = torch.linspace(-10, 10, 801, dtype=F64)
    with torch.no_grad():
        lp = head.log_prob(grid[:, None, None], torch.zeros(801, 1, 8, dtype=F64), steps=32)
    mass = torch.trapezoid(lp.exp(), grid).item()
    assert abs(mass - 1) < 1e-2
    assert (lp.exp() - torch.distributions.Normal(0.0, 1.0).log_prob(grid).exp()).abs().max() > 0.02  # not N(0,1)


# -- training and sampling --------------------------------------------------------------------

def test_trained_head_overfits_and_samples_the_right_chunk():
    torch.manual_seed(9)
    head = FlowMatchingHead(DiTConfig(**SMALL, repeats=2))
    conds = torch.randn(2, 2, 8)
    chunks = torch.stack([torch.linspace(-1, 1, 6).view(3, 2), torch.tensor([[1.0, -1], [-1, 1], [1, -1]])])
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(9)
    losses = []
    for _ in range(300):
        k = torch.randint(0, 2, (32,), generator=g)
        loss = head.loss(chunks[k], conds[k], generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:10]) / 10, sum(losses[-20:]) / 20
    assert first / last >= 10, (first, last)
    k = torch.tensor([0, 1] * 8)
    x = head.sample(conds[k], generator=torch.Generator().manual_seed(10))
    assert (x - chunks[k]).abs().max() < 0.3  # the chunks are 2 apart in max norm: this is the right one


def test_sampler_is_deterministic_given_a_generator():
    head = random_head(11)
    cond = torch.randn(4, 3, 8)
    x1 = head.sample(cond, steps=5, generator=torch.Generator().manual_seed(0))
    x2 = head.sample(cond, steps=5, generator=torch.Generator().manual_seed(0))
    x3 = head.sample(cond, steps=5, generator=torch.Generator().manual_seed(1))
    assert torch.equal(x1, x2) and not torch.allclose(x1, x3)


def test_guidance():
    head = random_head(12)
    cond, cond_neg = torch.randn(4, 3, 8), torch.randn(4, 5, 8)
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    pos = head.sample(cond, generator=gen())
    neg = head.sample(cond_neg, generator=gen())
    assert torch.allclose(head.sample(cond, generator=gen(), cond_neg=cond_neg, guidance=1.0), pos,
                          atol=1e-6)
    assert torch.allclose(head.sample(cond, generator=gen(), cond_neg=cond_neg, guidance=0.0), neg,
                          atol=1e-6)
    # one Euler step from eps: x_1 = eps + v(C_neg) + w (v(C) - v(C_neg)) at t = 0
    eps = torch.randn(4, 3, 2, generator=gen())
    t0 = torch.zeros(4)
    v_pos, v_neg = head.velocity(eps, t0, cond), head.velocity(eps, t0, cond_neg)
    got = head.sample(cond, steps=1, generator=gen(), cond_neg=cond_neg, guidance=3.0)
    assert torch.allclose(got, eps + v_neg + 3.0 * (v_pos - v_neg), atol=1e-5)
    assert not torch.allclose(got, head.sample(cond, steps=1, generator=gen()), atol=1e-3)


def test_padded_condition_tokens_are_irrelevant():
    head = random_head(13)
    B, K = 3, 5
    lengths = [5, 3, 1]
    mask = torch.arange(K)[None] < torch.tensor(lengths)[:, None]  # (B, K)
    cond = torch.randn(B, K, 8)
    x, t = torch.randn(B, 3, 2), torch.rand(B)
    v = head.velocity(x, t, cond, mask)
    changed = torch.where(mask[..., None], cond, 100 * torch.randn(B, K, 8))
    assert torch.equal(head.velocity(x, t, changed, mask), v)
    for b, n in enumerate(lengths):  # same as if the padding were not there at all
        alone = head.velocity(x[b:b + 1], t[b:b + 1], cond[b:b + 1, :n])
        assert torch.allclose(alone, v[b:b + 1], atol=1e-6)
    assert not torch.allclose(head.velocity(x, t, changed), v, atol=1e-3)  # without the mask they matter
    samples = [head.sample(c, mask, generator=torch.Generator().manual_seed(0)) for c in (cond, changed)]
    assert torch.equal(*samples)


def test_state_token_is_used():
    head = random_head(14, state_dim=3)
    x, t, cond = torch.randn(2, 3, 2), torch.rand(2), torch.randn(2, 4, 8)
    s = torch.randn(2, 3)
    assert not torch.allclose(head.velocity(x, t, cond, state=s), head.velocity(x, t, cond, state=s + 1), atol=1e-3)


# -- bad input --------------------------------------------------------------------------------

def test_bad_input_raises_value_error_naming_the_value():
    head = FlowMatchingHead(DiTConfig(**SMALL))
    a, cond = torch.randn(2, 3, 2), torch.randn(2, 4, 8)
    with pytest.raises(ValueError, match=r"actions must be \(2, 3, 2\), got \(2, 3, 5\)"):
        head.loss(torch.randn(2, 3, 5), cond)
    with pytest.raises(ValueError, match=r"actions must be .* got \(2, 6\)"):
        head.log_prob(torch.randn(2, 6), cond)
    with pytest.raises(ValueError, match="actions has NaN or inf entries"):
        head.loss(a.index_fill(1, torch.tensor([1]), float("nan")), cond)
    with pytest.raises(ValueError, match=r"cond must be \(B, K, 8\), got \(2, 4, 7\)"):
        head.sample(torch.randn(2, 4, 7))
    with pytest.raises(ValueError, match=r"cond_mask must be bool \(2, 4\)"):
        head.loss(a, cond, cond_mask=torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"cond_mask rows \[1\] mask every token"):
        head.loss(a, cond, cond_mask=torch.tensor([[True] * 4, [False] * 4]))
    with pytest.raises(ValueError, match="state given but cfg.state_dim = 0"):
        head.loss(a, cond, state=torch.randn(2, 3))
    with pytest.raises(ValueError, match=r"t must be \(2,\), got \(2, 1\)"):
        head.velocity(a, torch.rand(2, 1), cond)
    for steps in (0, -1, 2.0):
        with pytest.raises(ValueError, match=f"steps must be an int >= 1, got {steps!r}"):
            head.sample(cond, steps=steps)
        with pytest.raises(ValueError, match=f"steps must be an int >= 1, got {steps!r}"):
            head.log_prob(a, cond, steps=steps)
    with pytest.raises(ValueError, match="cond_neg batch 3 != cond batch 2"):
        head.sample(cond, cond_neg=torch.randn(3, 4, 8))
    with pytest.raises(ValueError, match="w must be finite, got nan"):
        head.sample(cond, cond_neg=cond, guidance=float("nan"))
    with pytest.raises(ValueError, match="cond_neg_mask given without cond_neg"):
        head.sample(cond, cond_neg_mask=torch.ones(2, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="cond contains NaN or inf"):
        head.sample(cond.index_fill(1, torch.tensor([0]), float("inf")))
    with pytest.raises(ValueError, match=r"state must be \(2, 3\), got None"):
        FlowMatchingHead(DiTConfig(**SMALL, state_dim=3)).loss(a, cond)


@pytest.mark.parametrize("kw, msg", [
    (dict(width=30), "width=30 must be even and divisible by n_heads=4"),
    (dict(depth=0), r"DiTConfig.depth must be an int >= 1, got 0"),
    (dict(state_dim=-1), r"DiTConfig.state_dim must be an int >= 0, got -1"),
    (dict(horizon=2.5), r"DiTConfig.horizon must be an int >= 1, got 2.5"),
    (dict(mlp_ratio=0.0), "mlp_ratio=0.0"),
])
def test_config_validation(kw, msg):
    with pytest.raises(ValueError, match=msg):
        DiTConfig(**kw)
