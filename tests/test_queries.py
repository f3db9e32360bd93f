"""queries.py against hand-built layouts and a naive per-token loop."""
import pytest
import torch
import torch.nn as nn

from queries import (LatentActionQueries, assemble, build_layout, check_instruction, gather_queries,
                     instruction_logprobs)

# N_v = 2, K = 2, L = 3; sample 0 has 3 real tokens, sample 1 has 1.
MASK = torch.tensor([[True, True, True], [True, False, False]])


def rows(*lines):
    return torch.tensor([[c == "x" for c in line] for line in lines])


def test_prior_layout_matches_hand_built_mask():
    lay = build_layout(2, MASK, 2, "prior")  # v v Q Q l l l
    assert lay.query_pos.tolist() == [2, 3] and lay.instr_pos.tolist() == [4, 5, 6]
    assert lay.pred_pos.tolist() == [3, 4, 5]  # the last Q predicts the first word
    full = rows("x......", "xx.....", "xxx....", "xxxx...", "xxxxx..", "xxxxxx.", "xxxxxxx")
    short = rows("x......", "xx.....", "xxx....", "xxxx...", "xxxxx..", "xxxxxx.", "xxxxx.x")
    assert torch.equal(lay.attn_mask[0], full) and torch.equal(lay.attn_mask[1], short)
    # by role: v 0, 1; l 2, 3, 4 (= N_v + j); Q 5, 6 (= N_v + L_max + k), whatever the order or padding
    assert lay.position_ids.tolist() == [[0, 1, 5, 6, 2, 3, 4]] * 2


def test_posterior_layout_matches_hand_built_mask():
    lay = build_layout(2, MASK, 2, "posterior")  # v v l l l Q Q
    assert lay.instr_pos.tolist() == [2, 3, 4] and lay.query_pos.tolist() == [5, 6]
    assert lay.pred_pos.tolist() == [1, 2, 3]  # the last vision token predicts the first word
    # sample 1: the two pads (columns 3, 4) are invisible to the queries
    full = rows("x......", "xx.....", "xxx....", "xxxx...", "xxxxx..", "xxxxxx.", "xxxxxxx")
    short = rows("x......", "xx.....", "xxx....", "xxxx...", "xxx.x..", "xxx..x.", "xxx..xx")
    assert torch.equal(lay.attn_mask[0], full) and torch.equal(lay.attn_mask[1], short)
    assert lay.position_ids.tolist() == [[0, 1, 2, 3, 4, 5, 6]] * 2
    assert build_layout(2, MASK, 2, "posterior", max_instr_len=5).position_ids[0].tolist() == [0, 1, 2, 3, 4, 7, 8]
    assert lay.valid[1].tolist() == [True, True, True, False, False, True, True]


def test_plain_layout_has_no_queries():
    lay = build_layout(2, MASK, 0, "plain")  # v v l l l: the baseline's and vision-only's sequence
    assert lay.query_pos.numel() == 0 and lay.instr_pos.tolist() == [2, 3, 4]
    assert lay.pred_pos.tolist() == [1, 2, 3]
    full = rows("x....", "xx...", "xxx..", "xxxx.", "xxxxx")
    short = rows("x....", "xx...", "xxx..", "xxxx.", "xxx.x")  # sample 1: each pad sees the real tokens, itself
    assert torch.equal(lay.attn_mask[0], full) and torch.equal(lay.attn_mask[1], short)
    assert lay.position_ids.tolist() == [[0, 1, 2, 3, 4]] * 2


def test_assemble_puts_each_embedding_at_its_positions():
    B, N_v, L, K, D = 2, 2, 3, 2, 4
    vision, instr, q = torch.randn(B, N_v, D), torch.randn(B, L, D), torch.randn(K, D)
    for order in ("prior", "posterior"):
        lay = build_layout(N_v, MASK, K, order)
        x = assemble(lay, vision, instr, q)
        assert torch.equal(x[:, lay.vision_pos], vision)
        assert torch.equal(x[:, lay.instr_pos], instr)
        assert torch.equal(gather_queries(x, lay), q.expand(B, K, D))


def test_instruction_logprobs_equal_naive_loop():
    torch.manual_seed(0)
    B, N_v, K, L, D, V = 2, 2, 2, 3, 8, 11
    ids = torch.tensor([[4, 7, 1], [9, 0, 0]])
    head = nn.Linear(D, V, bias=False)
    for order, first_pred in (("prior", N_v + K - 1), ("posterior", N_v - 1)):
        lay = build_layout(N_v, MASK, K, order)
        hidden = torch.randn(B, N_v + K + L, D)
        got = instruction_logprobs(hidden, lay, ids, head)
        for b in range(B):
            for j in range(L):
                if not MASK[b, j]:
                    assert got[b, j] == 0
                    continue
                logits = head(hidden[b, first_pred + j])
                want = logits[ids[b, j]] - torch.logsumexp(logits, 0)
                assert torch.allclose(got[b, j], want, atol=1e-6), (order, b, j)


@pytest.mark.parametrize("k", [0, -1, 2.5])
def test_bad_query_count(k):
    with pytest.raises(ValueError, match=str(k)):
        LatentActionQueries(k, 8)


def test_bad_order_and_bad_instructions():
    with pytest.raises(ValueError, match="sideways"):
        build_layout(2, MASK, 2, "sideways")
    with pytest.raises(ValueError, match="17"):
        check_instruction(torch.tensor([[1, 17]]), torch.tensor([[True, True]]), vocab_size=10)
    with pytest.raises(ValueError, match="right-padded"):
        check_instruction(torch.tensor([[0, 3]]), torch.tensor([[False, True]]), vocab_size=10)
    with pytest.raises(ValueError, match="float32"):
        check_instruction(torch.zeros(1, 2), torch.ones(1, 2, dtype=torch.bool), vocab_size=10)


def test_instruction_logprobs_stay_float32_inside_a_bf16_autocast():
    torch.manual_seed(0)
    mask = torch.tensor([[True, True, False], [True, True, True]])
    layout = build_layout(2, mask, 2, "prior")
    hidden, lm_head = torch.randn(2, layout.valid.shape[1], 16), torch.nn.Linear(16, 50, bias=False)
    ids = torch.randint(1, 50, (2, 3)).masked_fill(~mask, 0)
    want = instruction_logprobs(hidden, layout, ids, lm_head)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = instruction_logprobs(hidden, layout, ids, lm_head)
    assert got.dtype == torch.float32 and torch.equal(got, want)
