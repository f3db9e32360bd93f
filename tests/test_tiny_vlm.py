"""tiny_vlm.py: what is particular to the stand-in VLM (the tests every backbone passes are in test_langforce.py)."""
import pytest
import torch

from backbones import TINY
from tiny_vlm import VLMConfig


def test_bad_input_raises_value_error_naming_the_value():
    with pytest.raises(ValueError, match="15"):
        VLMConfig(image_size=15, patch_size=8)
    with pytest.raises(ValueError, match="n_heads 4"):
        VLMConfig(d_model=30, n_heads=4)
    policy = TINY.policy()
    images, ids, mask, actions = TINY.batch()
    with pytest.raises(ValueError, match=r"\(4, 3, 8, 8\)"):
        policy.loss(images[:, :, :8, :8], ids, mask, actions)
    long_ids = torch.ones(4, 7, dtype=torch.long)
    with pytest.raises(ValueError, match="max_instr_len 6"):
        policy.loss(images, long_ids, torch.ones_like(long_ids, dtype=torch.bool), actions)


def test_zero_init_blocks_start_as_the_identity_and_object_rows_embed_one_token_each():
    """With zero_init every residual branch adds 0 at initialisation, so the hidden states are the final
    LayerNorm of the input embeddings (vision tokens + words + positions), computed here by hand; and the
    object tower gives one vision token per row."""
    from queries import assemble, build_layout
    from tiny_vlm import TinyVLM
    torch.manual_seed(0)
    cfg = VLMConfig(obs="objects", n_objects=6, object_dim=11, vocab_size=20, max_instr_len=6, d_model=32)
    vlm = TinyVLM(cfg)
    rows, mask = torch.rand(3, 6, 11), torch.tensor([[1, 1, 1, 0], [1, 1, 0, 0], [1, 1, 1, 1]], dtype=torch.bool)
    ids = torch.randint(1, 20, mask.shape).masked_fill(~mask, 0)
    out = vlm.forward_branch(rows, ids, mask, None, "plain")
    layout = build_layout(6, mask, 0, "plain", cfg.max_instr_len)
    by_hand = vlm.ln_f(assemble(layout, vlm.objects(rows), vlm.words(ids), None) + vlm.pos(layout.position_ids))
    torch.testing.assert_close(out.hidden, by_hand)
    assert out.vision.shape == (3, 6, 32)
    random = TinyVLM(VLMConfig(**{**cfg.__dict__, "zero_init": False}))
    random.load_state_dict({k: v for k, v in vlm.state_dict().items() if "proj" not in k and "mlp.2" not in k},
                           strict=False)
    assert not torch.allclose(random.forward_branch(rows, ids, mask, None, "plain").hidden, by_hand)
