"""qwen3vl.py: the Qwen3-VL adapter on a tiny random Qwen3-VL, offline. Each test checks the adapter against an
independent computation: hand-built token sequences through the model's own input_ids route, hand-built
predictor positions, the sample alone, transformers' own image processor, and the gradient tests of
test_langforce.py run through the adapter."""
import copy
import os

import pytest
import torch
import torch.nn.functional as F

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing here may touch the network
pytest.importorskip("transformers", reason="qwen3vl.py needs transformers: pip install -r requirements-qwen.txt")

from dit import DiTConfig  # noqa: E402
from langforce import LangForceConfig, LangForcePolicy  # noqa: E402
from qwen3vl import (TINY_SPECIAL, TINY_WORD_OFFSET, AdapterConfig, Qwen3VLBackbone, patchify,  # noqa: E402
                     token_ids_from_tokenizer)

WORDS = ["<pad>", "push", "pull", "the", "red", "blue", "cube", "ball", "to", "left", "right", "goal"]
K, SIZE = 3, 32
N_V = (SIZE // 8) ** 2 // 4           # tiny model: patch 8, merge 2
HEAD = DiTConfig(action_dim=2, horizon=4, cond_dim=64, width=32, depth=2, n_heads=4, repeats=4)


def make_policy(seed=0, **kw) -> LangForcePolicy:
    backbone = Qwen3VLBackbone.tiny_random(WORDS, image_size=SIZE, seed=seed, max_instr_len=8)
    torch.manual_seed(seed)
    return LangForcePolicy(backbone, LangForceConfig(n_queries=K, **kw), HEAD)


def make_batch(lengths=(5, 3, 1, 4), seed=1):
    g = torch.Generator().manual_seed(seed)
    B, L = len(lengths), max(lengths)
    mask = torch.arange(L)[None] < torch.tensor(lengths)[:, None]
    ids = torch.randint(1, len(WORDS), (B, L), generator=g).masked_fill(~mask, 0)
    images = torch.rand(B, 3, SIZE, SIZE, generator=g)
    actions = torch.rand(B, HEAD.horizon, HEAD.action_dim, generator=g) * 2 - 1
    return images, ids, mask, actions


def first_instr_pos(mask, order):
    """Hand-built: every row is left-padded and ends with l (prior) or with Q (posterior); S = L + N_v + 2 + K."""
    L, n = mask.shape[1], mask.sum(1)
    S = L + N_V + 2 + K
    return S - n if order == "prior" else S - K - n


def grads(module):
    return [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in module.parameters()]


def backbone_and_query_grads(policy):
    return grads(policy.backbone) + [policy.queries.embedding.grad.clone()]


def prior_cross_entropy(policy, images, ids, mask):
    """Mean over the batch of the mean-token CE of l in [v, Q, l], scored at hand-built positions."""
    out = policy.backbone.forward_branch(images, ids, mask, policy.queries(), "prior")
    first = first_instr_pos(mask, "prior")
    ce = []
    for b in range(ids.shape[0]):
        n = int(mask[b].sum())
        pred = torch.arange(first[b] - 1, first[b] - 1 + n)
        target = TINY_WORD_OFFSET + ids[b, :n]  # tiny_random's map, written out
        ce.append(F.cross_entropy(policy.backbone.lm_head(out.hidden[b, pred]), target))
    return torch.stack(ce).mean()


# --- the causal mask through the adapter ----------------------------------------------------------

def test_prior_queries_are_blind_to_the_instruction_and_posterior_ones_are_not():
    policy = make_policy()
    images, ids, mask, _ = make_batch()
    other = torch.randint(1, len(WORDS), ids.shape, generator=torch.Generator().manual_seed(9)).masked_fill(~mask, 0)
    run = lambda im, i, order: policy.backbone.forward_branch(im, i, mask, policy.queries(), order).h_q
    assert torch.equal(run(images, ids, "prior"), run(images, other, "prior"))  # to the bit
    assert not torch.allclose(run(images, ids, "posterior"), run(images, other, "posterior"))
    assert not torch.allclose(run(images, ids, "prior"), run(images.flip(-1), ids, "prior"))


def test_gradient_of_prior_queries_on_instruction_embeddings_is_exactly_zero():
    policy = make_policy()
    images, ids, mask, _ = make_batch()
    captured = {}

    def hook(module, inputs, output):
        if output.dim() == 3:  # the (B, S, D) sequence, not the model's own lookup of the image-token row
            output.retain_grad()
            captured["emb"] = output

    handle = policy.backbone.model.get_input_embeddings().register_forward_hook(hook)
    for order, blind in (("prior", True), ("posterior", False)):
        out = policy.backbone.forward_branch(images, ids, mask, policy.queries(), order)
        out.h_q.pow(2).sum().backward()
        b, j = mask.nonzero(as_tuple=True)
        g = captured["emb"].grad[b, first_instr_pos(mask, order)[b] + j]
        assert (g == 0).all() if blind else g.abs().sum(1).min() > 0, order
    handle.remove()


# --- the embeddings route, M-RoPE and padding -------------------------------------------------------

@pytest.mark.parametrize("order", ["prior", "posterior"])
def test_inputs_embeds_route_equals_input_ids_route_with_queries_as_vocabulary_rows(order):
    policy = make_policy()
    images, ids, mask, _ = make_batch()
    out = policy.backbone.forward_branch(images, ids, mask, policy.queries(), order)
    ref = copy.deepcopy(policy.backbone.model)
    V = ref.config.text_config.vocab_size
    with torch.no_grad():
        ref.get_input_embeddings().weight[V - K:] = policy.queries()  # the queries as the last K vocabulary rows
    L = ids.shape[1]
    seqs = []
    for b in range(ids.shape[0]):
        n = int(mask[b].sum())
        words, qs = [TINY_WORD_OFFSET + int(t) for t in ids[b, :n]], list(range(V - K, V))
        vis = [TINY_SPECIAL["vision_start"]] + [TINY_SPECIAL["image"]] * N_V + [TINY_SPECIAL["vision_end"]]
        seqs.append([TINY_SPECIAL["pad"]] * (L - n) + vis + (qs + words if order == "prior" else words + qs))
    input_ids = torch.tensor(seqs)
    attn = (torch.arange(input_ids.shape[1])[None] >= (L - mask.sum(1))[:, None]).long()
    pixels, grid = patchify(images, 8, 2, 2)
    mm = (input_ids == TINY_SPECIAL["image"]).int()
    want = ref.model(input_ids=input_ids, attention_mask=attn, mm_token_type_ids=mm, pixel_values=pixels,
                     image_grid_thw=grid).last_hidden_state  # the model derives M-RoPE from input_ids itself
    valid = attn.bool()
    assert torch.equal(out.valid, valid)
    assert torch.allclose(out.hidden[valid], want[valid], atol=1e-5)
    # the trap this guards against: inputs_embeds without explicit position ids gives other hidden states
    ref.model.rope_deltas = None
    blind = ref.model(inputs_embeds=ref.get_input_embeddings()(input_ids), attention_mask=attn,
                      pixel_values=pixels, image_grid_thw=grid).last_hidden_state
    assert not torch.allclose(blind[valid], want[valid], atol=1e-3)


@pytest.mark.parametrize("order", ["prior", "posterior", "plain"])
def test_left_padded_batch_equals_each_sample_alone(order):
    policy = make_policy()
    images, ids, mask, _ = make_batch()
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


# --- the LLR and the gradient tests of test_langforce.py -----------------------------------------------

def test_llr_equals_difference_of_hand_scored_branches_and_is_non_zero():
    policy = make_policy()
    images, ids, mask, _ = make_batch()
    outs = {o: policy.backbone.forward_branch(images, ids, mask, policy.queries(), o) for o in ("prior", "posterior")}
    want = []
    for b in range(ids.shape[0]):
        n = int(mask[b].sum())

        def mean_logp(order):
            first = int(first_instr_pos(mask, order)[b])
            logits = policy.backbone.lm_head(outs[order].hidden[b, first - 1:first - 1 + n])
            return F.log_softmax(logits, -1).gather(1, TINY_WORD_OFFSET + ids[b, :n, None]).mean()
        want.append(mean_logp("prior") - mean_logp("posterior"))
    got = policy.llr(outs["prior"], outs["posterior"])
    assert got.dtype == torch.float32 and outs["prior"].instr_logp.dtype == torch.float32
    assert torch.allclose(got, torch.stack(want), atol=1e-5)
    assert got.abs().min() > 1e-5  # non-zero on a random batch


def test_llr_gradient_is_beta_times_prior_cross_entropy_and_skips_the_head():
    beta = 0.1
    policy = make_policy(beta=beta)
    images, ids, mask, _ = make_batch()
    run = lambda order: policy.backbone.forward_branch(images, ids, mask, policy.queries(), order)
    (-beta * policy.llr(run("prior"), run("posterior")).mean()).backward()
    got = backbone_and_query_grads(policy)
    assert all(p.grad is None for p in policy.head.parameters())
    policy.zero_grad(set_to_none=True)
    (beta * prior_cross_entropy(policy, images, ids, mask)).backward()
    want = backbone_and_query_grads(policy)
    assert sum(g.abs().sum() for g in got[:-1]) > 0  # the backbone is trained by the LLR
    assert got[-1].abs().sum() > 0                   # and so are the queries
    for g, w in zip(got, want):
        assert torch.allclose(g, w, atol=1e-8, rtol=1e-4)


def test_prior_fm_sends_no_gradient_to_the_backbone_or_the_queries():
    policy = make_policy(lam=1.0, beta=0.0)  # total = FM(sg(H_Q^prior)) exactly
    images, ids, mask, actions = make_batch()
    policy.loss(images, ids, mask, actions)["total"].backward()
    assert all((g == 0).all() for g in backbone_and_query_grads(policy))
    assert sum(g.abs().sum() for g in grads(policy.head)) > 0


def test_total_gradient_on_backbone_is_posterior_fm_plus_beta_cross_entropy():
    lam, beta = 0.3, 0.5
    policy = make_policy(lam=lam, beta=beta)
    images, ids, mask, actions = make_batch()
    torch.manual_seed(3)
    policy.loss(images, ids, mask, actions)["total"].backward()
    got = backbone_and_query_grads(policy)
    policy.zero_grad(set_to_none=True)
    torch.manual_seed(3)
    out_post = policy.backbone.forward_branch(images, ids, mask, policy.queries(), "posterior")
    ((1 - lam) * policy.head.loss(actions, out_post.h_q)).backward()  # the first noise draw, as in loss()
    (beta * prior_cross_entropy(policy, images, ids, mask)).backward()
    for g, w in zip(got, backbone_and_query_grads(policy)):
        assert torch.allclose(g, w, atol=1e-7, rtol=1e-4)


def test_one_optimizer_step_lowers_the_langforce_loss():
    policy = make_policy()
    images, ids, mask, actions = make_batch()

    def total():
        torch.manual_seed(0)  # the same (eps, t) draws before and after the step
        return policy.loss(images, ids, mask, actions)["total"]

    before = total()
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    before.backward()
    opt.step()
    with torch.no_grad():
        assert total() < before.detach() - 1e-3


# --- saving, the tiny model, the pixels --------------------------------------------------------------

def test_save_and_load_round_trips_the_model_and_the_queries_exactly(tmp_path):
    policy = make_policy(seed=3)
    with torch.no_grad():
        policy.queries.embedding.normal_()  # not the init, so a fresh policy could not pass by chance
    policy.backbone.save_pretrained(str(tmp_path), queries=policy.queries)
    loaded = make_policy(seed=0)  # other weights and other queries until loaded
    loaded.backbone = Qwen3VLBackbone.from_pretrained(str(tmp_path), WORDS, max_instr_len=8)
    Qwen3VLBackbone.load_queries(str(tmp_path), loaded.queries)
    want, got = policy.backbone.state_dict(), loaded.backbone.state_dict()
    assert want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want)
    assert torch.equal(loaded.queries.embedding, policy.queries.embedding)
    assert torch.equal(loaded.backbone.token_map, policy.backbone.token_map)
    images, ids, mask, _ = make_batch()
    a = policy.backbone.forward_branch(images, ids, mask, policy.queries(), "prior")
    b = loaded.backbone.forward_branch(images, ids, mask, loaded.queries(), "prior")
    assert torch.equal(a.hidden, b.hidden) and torch.equal(a.instr_logp, b.instr_logp)
    with pytest.raises(ValueError, match="saved with the words"):
        Qwen3VLBackbone.from_pretrained(str(tmp_path), WORDS[:-1])


def test_tiny_random_is_small_seeded_and_leaves_the_global_rng_alone():
    torch.manual_seed(0)
    expected_next = torch.rand(1)
    torch.manual_seed(0)
    a = Qwen3VLBackbone.tiny_random(WORDS, seed=1)
    assert torch.equal(torch.rand(1), expected_next)
    b, c = Qwen3VLBackbone.tiny_random(WORDS, seed=1), Qwen3VLBackbone.tiny_random(WORDS, seed=2)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    assert 1e5 < sum(p.numel() for p in a.parameters()) < 1e6


def test_patches_are_ordered_as_transformers_image_processor_orders_them():
    pytest.importorskip("PIL", reason="transformers' PIL image processor needs Pillow")
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil
    g = torch.Generator().manual_seed(0)
    frames = torch.randint(0, 256, (2, 32, 64, 3), dtype=torch.uint8, generator=g)  # a non-square grid too
    proc = Qwen2VLImageProcessorPil(patch_size=8, merge_size=2, temporal_patch_size=2, do_resize=False,
                                    image_mean=[0.5] * 3, image_std=[0.5] * 3)
    want = proc(list(frames.numpy()), return_tensors="pt")
    got, grid = patchify(frames.permute(0, 3, 1, 2).float() / 255, 8, 2, 2)
    assert torch.equal(grid, want["image_grid_thw"])
    assert torch.allclose(got, want["pixel_values"].float(), atol=1e-6)


def test_resize_to_resizes_before_patchifying():
    small = Qwen3VLBackbone.tiny_random(WORDS, image_size=SIZE)
    big = Qwen3VLBackbone(small.model, AdapterConfig(WORDS, small.cfg.token_ids, small.cfg.pad_id, resize_to=64))
    images, ids, mask, _ = make_batch()
    got = big.forward_branch(images, ids, mask, None, "plain")
    resized = F.interpolate(images, size=(64, 64), mode="bicubic", antialias=True).clamp(0, 1)
    want = small.forward_branch(resized, ids, mask, None, "plain")
    assert got.vision.shape[1] == (64 // 8) ** 2 // 4
    assert torch.equal(got.hidden, want.hidden)
    with pytest.raises(ValueError, match="40"):
        Qwen3VLBackbone(small.model, AdapterConfig(WORDS, small.cfg.token_ids, small.cfg.pad_id, resize_to=40))


class _Tokenizer:
    """A stand-in for a real tokenizer: one id per known word, two pieces for anything else."""
    pad_token_id, eos_token_id = 0, 0
    vocab = {" push": 5, " the": 6, " cube": 7}

    def encode(self, text, add_special_tokens=False):
        return [self.vocab[text]] if text in self.vocab else [1, 2]


def test_token_map_from_a_tokenizer_takes_single_tokens_and_names_a_split_word():
    assert token_ids_from_tokenizer(_Tokenizer(), ["<pad>", "push", "the", "cube"]) == [0, 5, 6, 7]
    with pytest.raises(ValueError, match="'sideways'"):
        token_ids_from_tokenizer(_Tokenizer(), ["<pad>", "push", "sideways"])


def test_bad_input_raises_value_error_naming_the_value():
    policy = make_policy()
    images, ids, mask, actions = make_batch()
    with pytest.raises(ValueError, match="24"):  # not a multiple of patch x merge = 16
        policy.loss(images[:, :, :24], ids, mask, actions)
    long_ids = torch.ones(4, 9, dtype=torch.long)
    with pytest.raises(ValueError, match="9"):  # max_instr_len is 8
        policy.loss(images, long_ids, torch.ones_like(long_ids, dtype=torch.bool), actions)
    with pytest.raises(ValueError, match=str(len(WORDS))):  # an id outside the project vocabulary
        policy.loss(images, ids.masked_fill(mask, len(WORDS)), mask, actions)
    with pytest.raises(ValueError, match="uint8"):
        policy.loss((images * 255).to(torch.uint8), ids, mask, actions)
    with pytest.raises(ValueError, match="20"):
        Qwen3VLBackbone.tiny_random(WORDS, image_size=20)
