"""langforce.py: what the causal mask hides, what sg() blocks, and the loss formula, each against an
independent computation (hand-built positions, F.cross_entropy, separately computed branches). The tests
of the method that every backbone must pass run on both implementations of langforce.Backbone
(tests/backbones.py); the rest run on the stand-in VLM."""
import math

import pytest
import torch
import torch.nn.functional as F

from backbones import BOTH, TINY
from dit import DiTConfig, sample_time
from langforce import MODES, LangForceConfig, LangForcePolicy, mean_token

HEAD = TINY.head


@pytest.fixture(params=BOTH, ids=lambda case: case.name)
def case(request):
    return request.param


def grads(module):
    return [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in module.parameters()]


def backbone_and_query_grads(policy):
    return grads(policy.backbone) + [policy.queries.embedding.grad.clone()]


def prior_cross_entropy(case, policy, images, ids, mask):
    """Mean over the batch of the mean-token CE of l in [v, Q, l], scored at hand-built positions."""
    out = policy.backbone.forward_branch(images, ids, mask, policy.queries(), "prior")
    first = case.first_instr_pos(mask, "prior")
    ce = []
    for b in range(ids.shape[0]):
        n = int(mask[b].sum())
        pred = torch.arange(first[b] - 1, first[b] - 1 + n)  # the token before each word predicts it
        ce.append(F.cross_entropy(policy.backbone.lm_head(out.hidden[b, pred]), case.token_ids(ids[b, :n])))
    return torch.stack(ce).mean()


# --- 1. the causal mask -----------------------------------------------------------------------

def test_prior_queries_are_blind_to_the_instruction_and_posterior_ones_are_not(case):
    policy = case.policy()
    images, ids, mask, _ = case.batch()
    other = torch.randint(1, case.vocab_size, ids.shape, generator=torch.Generator().manual_seed(9))
    other = other.masked_fill(~mask, 0)
    run = lambda im, i, order: policy.backbone.forward_branch(im, i, mask, policy.queries(), order).h_q
    assert torch.equal(run(images, ids, "prior"), run(images, other, "prior"))  # to the bit
    assert not torch.allclose(run(images, ids, "posterior"), run(images, other, "posterior"))
    assert not torch.allclose(run(images, ids, "prior"), run(images.flip(-1), ids, "prior"))


def test_gradient_of_prior_queries_on_instruction_embeddings_is_exactly_zero(case):
    policy = case.policy()
    images, ids, mask, _ = case.batch()
    captured = {}

    def hook(module, inputs, output):
        if output.dim() == 3:  # the (B, ., D) embeddings, not Qwen's own lookup of the image-token row
            output.retain_grad()
            captured["emb"] = output

    handle = case.embedding(policy).register_forward_hook(hook)
    for order, blind in (("prior", True), ("posterior", False)):
        out = policy.backbone.forward_branch(images, ids, mask, policy.queries(), order)
        out.h_q.pow(2).sum().backward()
        g = captured["emb"].grad[case.embedding_rows(mask, order)]  # (real tokens, D)
        assert (g == 0).all() if blind else g.abs().sum(1).min() > 0, order
    handle.remove()


# --- 2. padding ---------------------------------------------------------------------------------

@pytest.mark.parametrize("order", ["prior", "posterior", "plain"])
def test_padded_batch_equals_each_sample_alone(case, order):
    policy = case.policy()
    images, ids, mask, _ = case.batch()
    q = policy.queries() if order != "plain" else None
    batch = policy.backbone.forward_branch(images, ids, mask, q, order)
    for b in range(ids.shape[0]):
        n = int(mask[b].sum())
        alone = policy.backbone.forward_branch(images[b:b + 1], ids[b:b + 1, :n], mask[b:b + 1, :n], q, order)
        assert torch.allclose(batch.instr_logp[b, :n], alone.instr_logp[0], atol=1e-5)
        assert (batch.instr_logp[b, n:] == 0).all()
        assert torch.allclose(batch.hidden[b][batch.valid[b]], alone.hidden[0], atol=1e-5)
        assert torch.allclose(batch.vision[b], alone.vision[0], atol=1e-5)
        if order != "plain":
            assert torch.allclose(batch.h_q[b], alone.h_q[0], atol=1e-5)


# --- 3/4. instruction log-probs and the LLR ------------------------------------------------------

def test_llr_equals_difference_of_independently_scored_branches(case):
    policy = case.policy()
    images, ids, mask, _ = case.batch()
    outs = {o: policy.backbone.forward_branch(images, ids, mask, policy.queries(), o) for o in ("prior", "posterior")}
    want = []
    for b in range(ids.shape[0]):
        n = int(mask[b].sum())

        def mean_logp(order):
            first = int(case.first_instr_pos(mask, order)[b])
            logits = policy.backbone.lm_head(outs[order].hidden[b, first - 1:first - 1 + n])
            return F.log_softmax(logits, -1).gather(1, case.token_ids(ids[b, :n, None])).mean()
        want.append(mean_logp("prior") - mean_logp("posterior"))
    got = policy.llr(outs["prior"], outs["posterior"])
    assert got.dtype == torch.float32 and outs["prior"].instr_logp.dtype == torch.float32
    assert torch.allclose(got, torch.stack(want), atol=1e-5)
    assert got.abs().min() > 1e-5  # non-zero on a random batch


def test_llr_gradient_is_beta_times_prior_cross_entropy_and_skips_the_head(case):
    beta = 0.1
    policy = case.policy(beta=beta)
    images, ids, mask, _ = case.batch()
    run = lambda order: policy.backbone.forward_branch(images, ids, mask, policy.queries(), order)
    (-beta * policy.llr(run("prior"), run("posterior")).mean()).backward()
    got = backbone_and_query_grads(policy)
    assert all(p.grad is None for p in policy.head.parameters())  # the LLR never reaches the action head
    policy.zero_grad(set_to_none=True)
    (beta * prior_cross_entropy(case, policy, images, ids, mask)).backward()
    want = backbone_and_query_grads(policy)
    assert sum(g.abs().sum() for g in got[:-1]) > 0  # the backbone is trained by the LLR
    assert got[-1].abs().sum() > 0                   # and so are the queries
    for g, w in zip(got, want):
        assert torch.allclose(g, w, atol=1e-8, rtol=1e-4)


# --- 5. the prior flow-matching loss ---------------------------------------------------------------

def test_prior_fm_trains_the_head_only(case):
    policy = case.policy(lam=1.0, beta=0.0)  # total = FM(sg(H_Q^prior)) exactly
    images, ids, mask, actions = case.batch()
    policy.loss(images, ids, mask, actions)["total"].backward()
    assert all((g == 0).all() for g in backbone_and_query_grads(policy))
    assert sum(g.abs().sum() for g in grads(policy.head)) > 0
    control = case.policy(lam=0.0, beta=0.0)  # total = FM(H_Q^post): the same head's loss does reach them
    control.loss(images, ids, mask, actions)["total"].backward()
    assert sum(g.abs().sum() for g in grads(control.backbone)) > 0 and control.queries.embedding.grad.abs().sum() > 0


# --- 6. the total loss ------------------------------------------------------------------------------

@pytest.mark.parametrize("lam,beta", [(0.3, 0.1), (0.0, 0.0), (1.0, 1.0), (0.0, 1.0), (1.0, 0.0), (0.5, 2.0)])
def test_total_equals_formula_from_independent_terms(lam, beta):
    policy = TINY.policy(lam=lam, beta=beta)
    images, ids, mask, actions = TINY.batch()
    torch.manual_seed(5)
    terms = policy.loss(images, ids, mask, actions)
    # recompute every term from separate branch passes, drawing the same noise in the same order
    torch.manual_seed(5)
    out_post = policy.backbone.forward_branch(images, ids, mask, policy.queries(), "posterior")
    fm_post = policy.head.loss(actions, out_post.h_q)
    out_prior = policy.backbone.forward_branch(images, ids, mask, policy.queries(), "prior")
    fm_prior = policy.head.loss(actions, out_prior.h_q)
    n = mask.sum(1)
    lp_prior, lp_post = out_prior.instr_logp.sum(1) / n, out_post.instr_logp.sum(1) / n
    llr = (lp_prior - lp_post).mean()
    want = (1 - lam) * fm_post + lam * fm_prior - beta * llr
    assert torch.allclose(terms["total"], want, atol=1e-6)
    for name, value in (("fm_post", fm_post), ("fm_prior", fm_prior), ("llr", llr),
                        ("nll_prior", -lp_prior.mean()), ("nll_post", -lp_post.mean())):
        assert torch.allclose(terms[name], value, atol=1e-6), name


def test_total_gradient_on_backbone_is_posterior_fm_plus_beta_cross_entropy(case):
    lam, beta = 0.3, 0.5
    policy = case.policy(lam=lam, beta=beta)
    images, ids, mask, actions = case.batch()
    torch.manual_seed(3)
    policy.loss(images, ids, mask, actions)["total"].backward()
    got = backbone_and_query_grads(policy)
    policy.zero_grad(set_to_none=True)
    torch.manual_seed(3)
    out_post = policy.backbone.forward_branch(images, ids, mask, policy.queries(), "posterior")
    ((1 - lam) * policy.head.loss(actions, out_post.h_q)).backward()  # the first noise draw, as in loss()
    fm_part = backbone_and_query_grads(policy)
    assert sum(g.abs().sum() for g in fm_part[:-1]) > 0 and fm_part[-1].abs().sum() > 0  # both halves count
    (beta * prior_cross_entropy(case, policy, images, ids, mask)).backward()
    for g, w in zip(got, backbone_and_query_grads(policy)):
        assert torch.allclose(g, w, atol=1e-7, rtol=1e-4)


# --- the public code's optional extras ------------------------------------------------------------

def test_hard_token_llr_averages_the_k_hardest_tokens():
    policy = TINY.policy(hard_token_k=2)
    images, ids, mask, _ = TINY.batch()
    out_prior = policy.backbone.forward_branch(images, ids, mask, policy.queries(), "prior")
    out_post = policy.backbone.forward_branch(images, ids, mask, policy.queries(), "posterior")
    got = policy.llr(out_prior, out_post)
    for b in range(ids.shape[0]):
        n = int(mask[b].sum())
        nll = [-out_post.instr_logp[b, j].item() for j in range(n)]
        hardest = sorted(range(n), key=lambda j: -nll[j])[:2]
        want = sum(out_prior.instr_logp[b, j] - out_post.instr_logp[b, j] for j in hardest) / len(hardest)
        assert torch.allclose(got[b], want, atol=1e-5)


def test_shortcut_gate_weights_each_sample_by_its_posterior_nll():
    policy = TINY.policy(shortcut_gate=True)
    images, ids, mask, _ = TINY.batch()
    out_prior = policy.backbone.forward_branch(images, ids, mask, policy.queries(), "prior")
    out_post = policy.backbone.forward_branch(images, ids, mask, policy.queries(), "posterior")
    n = mask.sum(1)
    nll_post = -out_post.instr_logp.sum(1) / n
    raw = out_prior.instr_logp.sum(1) / n + nll_post
    for step in range(2):  # the first batch initialises the EMA, the second moves it
        ema_before = policy.gate_nll_ema.clone()
        got = policy.llr(out_prior, out_post)
        ema = nll_post.mean() if step == 0 else 0.99 * ema_before + 0.01 * nll_post.mean()
        assert torch.allclose(policy.gate_nll_ema, ema.detach(), atol=1e-6)
        assert torch.allclose(got, raw * torch.sigmoid((0.7 * ema - nll_post) / 0.5), atol=1e-5)


# --- 9/10. training and acting ------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("mode", MODES)
def test_every_mode_overfits_a_tiny_batch(mode):
    policy = TINY.policy(mode)
    images, ids, mask, actions = TINY.batch()

    many = [x.repeat(32, *[1] * (x.dim() - 1)) for x in (images, ids, mask, actions)]

    def fm_loss():  # 32 fixed (eps, t) draws per sample, the same before and after training
        torch.manual_seed(123)
        with torch.no_grad():
            return policy.loss(*many)["fm_post"].item()

    before = fm_loss()
    opt = torch.optim.AdamW(policy.parameters(), lr=3e-3)
    for _ in range(300):
        opt.zero_grad()
        policy.loss(images, ids, mask, actions)["total"].backward()
        opt.step()
    assert fm_loss() < before / 10


@pytest.mark.parametrize("mode", MODES)
def test_acting_runs_the_backbone_once(mode, monkeypatch):
    policy = TINY.policy(mode)
    images, ids, mask, _ = TINY.batch()
    orders = []
    original = policy.backbone.forward_branch
    monkeypatch.setattr(policy.backbone, "forward_branch",
                        lambda *a, **kw: orders.append(a[-1]) or original(*a, **kw))
    chunk = policy.act(images, ids, mask, generator=torch.Generator().manual_seed(0))
    assert len(orders) == 1 and chunk.shape == (4, HEAD.horizon, HEAD.action_dim)
    assert orders[0] == ("posterior" if mode in ("langforce", "queries") else "plain")


def test_langforce_acting_equals_queries_acting_with_the_same_weights():
    lf, q = TINY.policy("langforce"), TINY.policy("queries", seed=1)  # other weights until they are loaded
    images, ids, mask, _ = TINY.batch()

    def act(policy, ids=ids, mask=mask):
        return policy.act(images, ids, mask, generator=torch.Generator().manual_seed(0))

    assert not torch.allclose(act(lf), act(q), atol=1e-3)
    q.load_state_dict({k: v for k, v in lf.state_dict().items() if k != "gate_nll_ema"}, strict=False)
    assert torch.equal(act(lf), act(q))
    assert not torch.allclose(act(lf), act(lf, ids.flip(0), mask.flip(0)), atol=1e-3)  # the words count


def test_guidance_weight_one_is_plain_posterior_sampling():
    policy = TINY.policy()
    images, ids, mask, _ = TINY.batch()
    plain = policy.act(images, ids, mask, generator=torch.Generator().manual_seed(0))
    guided = policy.act(images, ids, mask, generator=torch.Generator().manual_seed(0), guidance=1.0)
    assert torch.allclose(plain, guided, atol=1e-5)
    stronger = policy.act(images, ids, mask, generator=torch.Generator().manual_seed(0), guidance=2.0)
    assert not torch.allclose(plain, stronger, atol=1e-3)  # the prior's velocity differs from the posterior's


def test_vision_only_ignores_the_instruction():
    images, ids, mask, _ = TINY.batch()
    for mode, ignores in (("vision_only", True), ("baseline", False)):  # the baseline: a control that reads l
        policy = TINY.policy(mode)
        a = policy.act(images, ids, mask, generator=torch.Generator().manual_seed(0))
        b = policy.act(images, ids.flip(0), mask.flip(0), generator=torch.Generator().manual_seed(0))
        assert torch.equal(a, b) == ignores, mode


# --- 11. bad input ------------------------------------------------------------------------------------

def test_bad_config_raises_value_error_naming_the_value():
    with pytest.raises(ValueError, match="teleport"):
        LangForceConfig(mode="teleport")
    with pytest.raises(ValueError, match="0"):
        LangForceConfig(n_queries=0)
    with pytest.raises(ValueError, match="1.5"):
        LangForceConfig(lam=1.5)
    policy = TINY.policy()
    images, ids, mask, _ = TINY.batch()
    with pytest.raises(ValueError, match="guidance"):
        TINY.policy("queries").act(images, ids, mask, guidance=2.0)
    with pytest.raises(ValueError, match="cond_dim"):
        LangForcePolicy(policy.backbone, LangForceConfig(), DiTConfig(cond_dim=7))


def test_bad_input_raises_value_error_naming_the_value(case):
    policy = case.policy()
    images, ids, mask, actions = case.batch()
    with pytest.raises(ValueError, match=str(case.vocab_size)):  # an id outside the vocabulary
        policy.loss(images, ids.masked_fill(mask, case.vocab_size), mask, actions)
    with pytest.raises(ValueError, match="uint8"):
        policy.loss((images * 255).to(torch.uint8), ids, mask, actions)


def test_mean_token_ignores_pads():
    mask = torch.tensor([[True, True, True], [True, False, False]])
    logp = torch.tensor([[-1.0, -2.0, -3.0], [-4.0, -99.0, -99.0]])
    assert torch.allclose(mean_token(logp, mask), torch.tensor([-2.0, -4.0]))


@pytest.mark.parametrize("mode", ["langforce", "baseline"])
def test_an_instruction_without_a_real_token_is_refused_where_it_is_scored(case, mode):
    policy = case.policy(mode)
    images, ids, mask, actions = case.batch()
    blank = mask.clone()
    blank[2] = False                                        # sample 2: all pads
    with pytest.raises(ValueError, match="sample 2 "):
        policy.loss(images, ids.masked_fill(~blank, 0), blank, actions)
    with pytest.raises(ValueError, match="samples 0, 1, 2, 3 "):  # L = 0
        policy.loss(images, ids[:, :0], mask[:, :0], actions)
    if mode == "langforce":
        run = lambda order: policy.branch(images, ids, blank, order)
        with pytest.raises(ValueError, match="sample 2 "):
            policy.llr(run("prior"), run("posterior"))
    # acting with a blank instruction is legitimate (the 'blank' evaluation override does it)
    chunk = policy.act(images, torch.zeros_like(ids), torch.zeros_like(mask),
                       generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (4, case.head.horizon, case.head.action_dim) and torch.isfinite(chunk).all()


def test_float64_images_give_what_float32_images_give(case):
    policy = case.policy()
    images, ids, mask, _ = case.batch()
    want = policy.branch(images, ids, mask, "posterior")
    got = policy.branch(images.double(), ids, mask, "posterior")
    assert got.h_q.dtype == torch.float32
    assert torch.allclose(got.h_q, want.h_q, atol=1e-5) and torch.allclose(got.instr_logp, want.instr_logp, atol=1e-5)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_non_finite_observation_is_named_by_the_backbone(case, bad):
    policy = case.policy()
    images, ids, mask, actions = case.batch()
    images[1, 0, 3, 5] = bad
    with pytest.raises(ValueError, match=r"v holds NaN or inf in sample 1\b"):
        policy.backbone.forward_branch(images, ids, mask, None, "plain")
    with pytest.raises(ValueError, match=r"v holds"):
        policy.act(images, ids, mask)


@pytest.mark.parametrize("pad_id", [999, -5])
def test_an_out_of_vocabulary_id_in_a_pad_slot_is_ignored_like_every_pad(case, pad_id):
    policy = case.policy()
    images, ids, mask, actions = case.batch()
    for order in ("prior", "posterior", "plain"):
        want = policy.branch(images, ids, mask, order)
        got = policy.branch(images, ids.masked_fill(~mask, pad_id), mask, order)
        assert torch.equal(got.hidden[got.valid], want.hidden[want.valid])
        assert torch.equal(got.instr_logp, want.instr_logp)


def test_nll_terms_are_nan_where_a_mode_does_not_compute_them():
    images, ids, mask, actions = TINY.batch()
    terms = TINY.policy("queries").loss(images, ids, mask, actions)
    assert math.isnan(terms["llr"]) and math.isnan(terms["fm_prior"]) and math.isfinite(terms["nll_post"])


# --- beyond the paper: what the LLR reaches, the null instruction, the counterfactual contrast -------

def test_llr_reaching_queries_and_head_trains_no_shared_block():
    """llr_reaches 'queries_and_head': the total's gradient is the FM terms' everywhere, plus -beta LLR's on
    the queries (through the blocks, as in the paper) and on the LM head in its output role, written out as
    the closed form d/dW log softmax(h W^T)_y = (onehot(y) - softmax(h W^T))^T h at the prior's predictors."""
    lam, beta = 0.3, 0.5
    policy = TINY.policy(lam=lam, beta=beta, llr_reaches="queries_and_head")
    images, ids, mask, actions = TINY.batch()
    torch.manual_seed(3)
    terms = policy.loss(images, ids, mask, actions)
    terms["total"].backward()
    got = {n: p.grad.clone() for n, p in policy.named_parameters()}
    policy.zero_grad(set_to_none=True)
    torch.manual_seed(3)  # the FM terms alone, drawing the same noise in the same order
    out_post = policy.backbone.forward_branch(images, ids, mask, policy.queries(), "posterior")
    out_prior = policy.backbone.forward_branch(images, ids, mask, policy.queries(), "prior")
    fm = (1 - lam) * policy.head.loss(actions, out_post.h_q) + lam * policy.head.loss(actions, out_prior.h_q.detach())
    fm.backward()
    want = {n: p.grad.clone() if p.grad is not None else torch.zeros_like(p) for n, p in policy.named_parameters()}
    policy.zero_grad(set_to_none=True)
    (beta * prior_cross_entropy(TINY, policy, images, ids, mask)).backward()  # the paper's LLR, on the queries
    want["queries.embedding"] += policy.queries.embedding.grad
    W, B = policy.backbone.words.weight.detach(), ids.shape[0]
    first = TINY.first_instr_pos(mask, "prior")
    for b in range(B):
        n = int(mask[b].sum())
        h = out_prior.hidden[b, first[b] - 1: first[b] - 1 + n].detach()             # (n, D) the predictors
        p = torch.softmax(h @ W.T, -1)
        dlogp = (F.one_hot(ids[b, :n], W.shape[0]).float() - p).T @ h                  # (V, D) sum_j dlogp_j/dW
        want["backbone.words.weight"] += -beta * dlogp / n / B
    assert terms["llr"].abs() > 1e-4
    for name in got:
        # 1e-5: the policy's prior pass differs from the separate one by float rounding only
        assert torch.allclose(got[name], want[name], atol=1e-6, rtol=1e-5), name


def test_llr_reaching_queries_and_head_changes_nothing_of_the_paper_s_llr_value():
    images, ids, mask, actions = TINY.batch()
    torch.manual_seed(1)
    paper = TINY.policy().loss(images, ids, mask, actions)
    torch.manual_seed(1)
    probe = TINY.policy(llr_reaches="queries_and_head").loss(images, ids, mask, actions)
    for name in paper:
        assert torch.allclose(paper[name], probe[name], atol=1e-6), name


def test_null_instruction_replaces_the_words_of_a_p_null_fraction():
    """p_null = 1: every sample is conditioned on [v, n] (n the learned null token), which equals the
    posterior branch over an empty instruction (L = 0), built here without the pads the policy masks."""
    policy = TINY.policy("baseline", p_null=1.0)
    images, ids, mask, actions = TINY.batch()
    torch.manual_seed(2)
    got = policy.loss(images, ids, mask, actions)["fm_post"]
    torch.manual_seed(2)
    torch.rand(ids.shape[0])  # the draw of which samples lose their words
    out = policy.backbone.forward_branch(images, ids[:, :0], mask[:, :0], policy.null(), "posterior")
    want = policy.head.loss(actions, out.hidden)
    assert torch.allclose(got, want, atol=1e-5)  # masked pads against no pads: float rounding
    torch.manual_seed(2)
    torch.rand(ids.shape[0])
    words = policy.head.loss(actions, *policy.condition(images, ids, mask))  # the same draws, the words kept
    assert not torch.allclose(got, words, atol=1e-3)


def test_null_guidance_is_v_null_plus_w_times_the_words_contrast():
    """act(guidance=w) with p_null against Euler written out here on v_null + w (v_l - v_null)."""
    policy = TINY.policy("baseline", p_null=0.15).eval()
    with torch.no_grad():  # the head's zero-initialised output would make every velocity 0
        for p in policy.head.parameters():
            p.normal_(0, 0.2, generator=torch.Generator().manual_seed(p.numel()))
    images, ids, mask, _ = TINY.batch()
    words, words_mask = policy.condition(images, ids, mask)
    null, null_mask = policy.null_condition(images, ids, mask)
    for w in (0.0, 1.0, 3.0):
        got = policy.act(images, ids, mask, generator=torch.Generator().manual_seed(4), guidance=w)
        x = torch.randn(got.shape, generator=torch.Generator().manual_seed(4))
        with torch.no_grad():
            for k in range(4):  # act's 4 Euler steps from t = 0
                t = torch.full((len(x),), k / 4)
                v_null, v_l = policy.head.velocity(x, t, null, null_mask), policy.head.velocity(x, t, words, words_mask)
                x = x + (v_null + w * (v_l - v_null)) / 4
        assert torch.allclose(got, x, atol=1e-5), w
    plain = policy.act(images, ids, mask, generator=torch.Generator().manual_seed(4))
    assert not torch.allclose(plain, policy.act(images, ids, mask, generator=torch.Generator().manual_seed(4),
                                                guidance=3.0), atol=1e-3)  # the null is not the words


@pytest.mark.parametrize("mode", ["baseline", "langforce"])
def test_counterfactual_contrast_is_a_cross_entropy_over_the_scene_s_instructions(mode):
    """cf_ce recomputed sample by sample: each instruction's condition from its own pass, the FM loss of the
    demonstrated chunk with the same (eps, t), then -log softmax(-FM / tau) of the true words."""
    tau = 0.3
    policy = TINY.policy(mode, cf_weight=0.5, cf_tau=tau)
    images, ids, mask, actions = TINY.batch()
    other = torch.stack([(ids + k).clamp(max=TINY.vocab_size - 1).masked_fill(~mask, 0) for k in (1, 2)], 1)
    torch.manual_seed(6)
    terms = policy.loss(images, ids, mask, actions, other_ids=other)
    torch.manual_seed(6)  # the draws before the contrast's: the posterior FM loss's (the prior's come after)
    cond, cond_mask = policy.condition(images, ids, mask)
    policy.head.loss(actions, cond, cond_mask=cond_mask)
    eps = torch.randn(actions.shape)
    t = sample_time(ids.shape[0])
    ce = []
    for b in range(ids.shape[0]):
        fm = []
        for words in [ids[b]] + list(other[b]):
            c, cm = policy.condition(images[b:b + 1], words[None], (words != 0)[None])
            x_t = (1 - t[b]) * eps[b:b + 1] + t[b] * actions[b:b + 1]
            v = policy.head.velocity(x_t, t[b:b + 1], c, cm)
            fm.append(((v - (actions[b:b + 1] - eps[b:b + 1])) ** 2).mean())
        logits = -torch.stack(fm) / tau
        assert logits.std() > 1e-3  # the instructions steer the head, so the cross-entropy is not log(M + 1)
        ce.append(torch.logsumexp(logits, 0) - logits[0])
    assert torch.allclose(terms["cf_ce"], torch.stack(ce).mean(), atol=1e-5)  # padded batch vs one row: rounding
    with pytest.raises(ValueError, match="needs other_ids"):
        policy.loss(images, ids, mask, actions)


def test_new_options_refuse_bad_values_naming_them():
    for kw, match in ((dict(llr_reaches="blocks"), "llr_reaches"),
                      (dict(mode="baseline", llr_reaches="queries_and_head"), "needs mode 'langforce'"),
                      (dict(p_null=0.1), "p_null 0.1 needs mode 'baseline'"),
                      (dict(mode="baseline", p_null=1.5), "p_null must lie"), (dict(cf_weight=-1.0), "cf_weight"),
                      (dict(cf_tau=0.0), "cf_tau")):
        with pytest.raises(ValueError, match=match):
            LangForceConfig(**kw)
