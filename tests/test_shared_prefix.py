"""The shared vision prefix (Backbone.forward_branches) against the reference, two full passes.

Both branches start with v, and v attends only to v, so computing v once must change nothing but the cost.
The reference is Backbone's default forward_branches, which runs each branch through forward_branch in
full; the shared path must give the same H_Q of both branches, the same instruction log-probs, the same
loss terms and the same gradient of every parameter, to 1e-5 relative, on a batch of mixed instruction
lengths (padding), with K = 1 and K = 8, on both backbones; the other modes run one branch, one pass.
"""
import pytest
import torch

from backbones import BOTH, HAS_TRANSFORMERS, QWEN
from langforce import MODES, Backbone

RTOL = 1e-5


@pytest.fixture(params=BOTH, ids=lambda case: case.name)
def case(request):
    return request.param


def close(got: torch.Tensor, want: torch.Tensor, floor: float = 0.0) -> bool:
    """Relative to the reference's norm: |got - want| <= RTOL |want| + floor (exact where want is zero and
    floor is 0)."""
    return bool((got - want).norm() <= RTOL * want.norm() + floor)


@pytest.mark.parametrize("K", [1, 8])
@pytest.mark.parametrize("orders", [("posterior", "prior"), ("prior", "posterior"), ("prior", "plain")])
def test_shared_branches_equal_full_passes(case, K, orders):
    policy = case.policy("langforce", n_queries=K)
    images, ids, mask, _ = case.batch()
    assert len(set(mask.sum(1).tolist())) > 1  # mixed lengths: padding in the batch
    q = policy.queries()
    shared = policy.backbone.forward_branches(images, ids, mask, q, orders)
    full = Backbone.forward_branches(policy.backbone, images, ids, mask, q, orders)
    assert type(policy.backbone).forward_branches is not Backbone.forward_branches  # a shared path to test
    for s, f, order in zip(shared, full, orders):
        if order != "plain":
            assert s.h_q.shape == (len(mask), K, policy.backbone.d_model) and close(s.h_q, f.h_q)
        assert close(s.vision, f.vision)
        assert close(s.instr_logp, f.instr_logp) and torch.equal(s.instr_mask, f.instr_mask)
        assert close(s.hidden[s.valid], f.hidden[f.valid]) and torch.equal(s.valid, f.valid)


def loss_and_grads(policy, batch, shared: bool):
    policy.cfg.shared_prefix = shared
    policy.zero_grad()
    torch.manual_seed(3)  # the head's noise (eps, t): the same draws on both paths
    terms = policy.loss(*batch)
    terms["total"].backward()
    return terms, {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("K", [1, 8])
def test_shared_prefix_gives_the_reference_loss_terms_and_every_gradient(case, K):
    policy = case.policy("langforce", n_queries=K)
    batch = case.batch()
    terms, grads = loss_and_grads(policy, batch, shared=True)
    ref_terms, ref_grads = loss_and_grads(policy, batch, shared=False)
    assert terms.keys() == ref_terms.keys() and all(close(terms[k], v) for k, v in ref_terms.items())
    assert grads and grads.keys() == ref_grads.keys()
    # With K = 1 the head's cross-attention has one key, so its query's gradient is zero in exact arithmetic
    # (a softmax over one score is 1 whatever the score) and float noise (~1e-9) on both paths: the floor,
    # a millionth of the whole gradient's norm, lets noise be noise and still sees any real gradient differ.
    floor = 1e-6 * torch.cat([g.flatten() for g in ref_grads.values()]).norm()
    bad = [n for n, g in ref_grads.items() if not close(grads[n], g, floor)]
    assert not bad, f"gradients differ beyond {RTOL} relative: {bad}"


@pytest.mark.parametrize("mode", [m for m in MODES if m != "langforce"])
def test_the_other_modes_train_on_one_backbone_pass(case, mode, monkeypatch):
    """Only LangForce has a second branch; the other modes' loss runs the acting branch alone."""
    policy = case.policy(mode)
    calls = []
    one, many = policy.backbone.forward_branch, policy.backbone.forward_branches
    monkeypatch.setattr(policy.backbone, "forward_branch",
                        lambda *a, **kw: calls.append(a[-1]) or one(*a, **kw))
    monkeypatch.setattr(policy.backbone, "forward_branches",
                        lambda *a, **kw: calls.append(a[-1]) or many(*a, **kw))
    policy.loss(*case.batch())
    assert calls == [policy.acting_order]


def test_guided_acting_runs_the_shared_branches(case, monkeypatch):
    policy = case.policy("langforce")
    images, ids, mask, _ = case.batch()
    shared_calls, shared_path = [], policy.backbone.forward_branches
    monkeypatch.setattr(policy.backbone, "forward_branches",
                        lambda *a, **kw: shared_calls.append(a[-1]) or shared_path(*a, **kw))
    chunks = []
    for shared in (True, False):
        policy.cfg.shared_prefix = shared
        chunks.append(policy.act(images, ids, mask, generator=torch.Generator().manual_seed(0), guidance=2.0))
    assert shared_calls == [("posterior", "prior")]  # the shared pass once, then two full passes
    assert close(*chunks)


@pytest.mark.skipif(not HAS_TRANSFORMERS, reason="qwen3vl.py needs transformers")
def test_qwen_under_gradient_checkpointing_gives_the_reference():
    """Checkpointed decoder layers drop transformers' key-value cache; the adapter then runs both branches in
    full (it crashed on the missing cache before)."""
    policy = QWEN.policy()
    policy.backbone.model.activation_checkpointing_enable()
    policy.train()
    batch = QWEN.batch()
    terms, grads = loss_and_grads(policy, batch, shared=True)
    ref_terms, ref_grads = loss_and_grads(policy, batch, shared=False)
    assert close(terms["total"], ref_terms["total"]) and all(close(grads[n], g) for n, g in ref_grads.items())
