"""qwen3vl.py: the Qwen3-VL adapter on a tiny random Qwen3-VL, offline. Each test checks the adapter against an
independent computation: hand-built token sequences through the model's own input_ids route, transformers'
own image processor, a saved and reloaded copy. The tests of the method that every backbone passes (the
causal mask, padding, the LLR and its gradients) run on this adapter too, in test_langforce.py."""
import copy
import os

import pytest
import torch
import torch.nn.functional as F

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # nothing here may touch the network
pytest.importorskip("transformers", reason="qwen3vl.py needs transformers: pip install -r requirements-qwen.txt")

from backbones import K, QWEN  # noqa: E402
from ecosystem.qwen3vl import (TINY_SPECIAL, TINY_WORD_OFFSET, AdapterConfig, Qwen3VLBackbone, patchify,  # noqa: E402
                     token_ids_from_tokenizer)

WORDS, SIZE, N_V = list(QWEN.words), QWEN.image_size, QWEN.n_vision


# --- the embeddings route and M-RoPE ---------------------------------------------------------------

@pytest.mark.parametrize("order", ["prior", "posterior"])
def test_inputs_embeds_route_equals_left_padded_input_ids_route_with_queries_as_vocabulary_rows(order):
    policy = QWEN.policy()
    images, ids, mask, _ = QWEN.batch()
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
    # the adapter pads inside the instruction slot, the reference on the left: the same real tokens, in order
    assert torch.equal(out.valid.sum(1), valid.sum(1)) and not torch.equal(out.valid, valid)
    assert torch.allclose(out.hidden[out.valid], want[valid], atol=1e-5)
    # the trap this guards against: inputs_embeds without explicit position ids gives other hidden states
    ref.model.rope_deltas = None
    blind = ref.model(inputs_embeds=ref.get_input_embeddings()(input_ids), attention_mask=attn,
                      pixel_values=pixels, image_grid_thw=grid).last_hidden_state
    assert not torch.allclose(blind[valid], want[valid], atol=1e-3)


# --- training through the adapter --------------------------------------------------------------------

def test_one_optimizer_step_lowers_the_langforce_loss():
    policy = QWEN.policy()
    images, ids, mask, actions = QWEN.batch()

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
    policy = QWEN.policy(seed=3)
    with torch.no_grad():
        policy.queries.embedding.normal_()  # not the init, so a fresh policy could not pass by chance
    policy.backbone.save_pretrained(str(tmp_path), queries=policy.queries)
    loaded = QWEN.policy(seed=0)  # other weights and other queries until loaded
    loaded.backbone = Qwen3VLBackbone.from_pretrained(str(tmp_path), WORDS, max_instr_len=8)
    Qwen3VLBackbone.load_queries(str(tmp_path), loaded.queries)
    want, got = policy.backbone.state_dict(), loaded.backbone.state_dict()
    assert want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want)
    assert torch.equal(loaded.queries.embedding, policy.queries.embedding)
    assert torch.equal(loaded.backbone.token_map, policy.backbone.token_map)
    images, ids, mask, _ = QWEN.batch()
    a = policy.backbone.forward_branch(images, ids, mask, policy.queries(), "prior")
    b = loaded.backbone.forward_branch(images, ids, mask, loaded.queries(), "prior")
    assert torch.equal(a.hidden, b.hidden) and torch.equal(a.instr_logp, b.instr_logp)
    with pytest.raises(ValueError, match="saved with the words"):
        Qwen3VLBackbone.from_pretrained(str(tmp_path), WORDS[:-1])


def test_resize_to_is_saved_with_the_model_and_a_different_one_is_refused(tmp_path):
    small = Qwen3VLBackbone.tiny_random(WORDS, image_size=SIZE)
    big = Qwen3VLBackbone(small.model, AdapterConfig(WORDS, small.cfg.token_ids, small.cfg.pad_id, resize_to=64))
    big.save_pretrained(str(tmp_path))
    loaded = Qwen3VLBackbone.from_pretrained(str(tmp_path), WORDS)  # resize_to not given: the saved one
    images, ids, mask, _ = QWEN.batch()
    assert loaded.cfg.resize_to == 64
    assert loaded.forward_branch(images, ids, mask, None, "plain").vision.shape[1] == (64 // 8) ** 2 // 4
    with pytest.raises(ValueError, match="saved with resize_to 64, not 32"):
        Qwen3VLBackbone.from_pretrained(str(tmp_path), WORDS, resize_to=32)


@pytest.mark.parametrize("bf16", ["weights", "autocast"])
def test_instruction_logprobs_come_from_float32_logits_when_the_model_runs_in_bfloat16(bf16):
    backbone = Qwen3VLBackbone.tiny_random(WORDS, image_size=SIZE, max_instr_len=8)
    if bf16 == "weights":
        backbone.model.to(torch.bfloat16)
    images, ids, mask, _ = QWEN.batch()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16 == "autocast"):
        out = backbone.forward_branch(images, ids, mask, None, "plain")
    W = backbone.model.lm_head.weight.float()
    first = QWEN.first_instr_pos(mask, "plain")
    for b in range(ids.shape[0]):
        n = int(mask[b].sum())
        logits = out.hidden[b, first[b] - 1 + torch.arange(n)] @ W.T  # float32, from the bf16 hidden states
        want = F.log_softmax(logits, -1).gather(1, QWEN.token_ids(ids[b, :n])[:, None]).squeeze(1)
        assert torch.allclose(out.instr_logp[b, :n], want, atol=1e-5, rtol=0)
    assert (out.instr_logp[~mask] == 0).all()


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
    images, ids, mask, _ = QWEN.batch()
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
    policy = QWEN.policy()
    images, ids, mask, actions = QWEN.batch()
    with pytest.raises(ValueError, match="24"):  # not a multiple of patch x merge = 16
        policy.loss(images[:, :, :24], ids, mask, actions)
    long_ids = torch.ones(4, 9, dtype=torch.long)
    with pytest.raises(ValueError, match="9"):  # max_instr_len is 8
        policy.loss(images, long_ids, torch.ones_like(long_ids, dtype=torch.bool), actions)
    with pytest.raises(ValueError, match="20"):
        Qwen3VLBackbone.tiny_random(WORDS, image_size=20)
