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
