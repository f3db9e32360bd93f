"""The two implementations of langforce.Backbone as test cases, so that one test checks the method on both.

Each case builds a small policy (its action head randomised out of its zero start: `randomise_zero_init`)
and a padded batch, and states, written out by hand rather than read from the code under test, what an
independent computation needs: where each row's first instruction token sits in the branch's sequence, and
which backbone token each project word is.
- TINY, the stand-in VLM: right-padded rows [v, Q, l, pad..] / [v, l, pad.., Q] / [v, l, pad..].
- QWEN, a tiny random Qwen3-VL: rows [vb, Q, l, pad..] / [vb, l, pad.., Q] / [vb, l, pad..],
  vb = <vision_start> <image> x N_v <vision_end>; word i is token TINY_WORD_OFFSET + i. Its tests skip
  without transformers.
"""
import importlib.util
from dataclasses import dataclass

import pytest
import torch

from dit import DiTConfig
from langforce import LangForceConfig, LangForcePolicy
from tiny_vlm import VLMConfig, build_policy

K = 3  # queries in every test policy
HAS_TRANSFORMERS = importlib.util.find_spec("transformers") is not None


def randomise_zero_init(module: torch.nn.Module, std: float = 0.3) -> torch.nn.Module:
    """`module` with every all-zero parameter drawn from N(0, std^2), from the current torch seed. The action
    head starts as DiT does (adaLN-Zero gates and output layer at 0): its velocity is 0 for every input, so
    its FM loss ignores the condition and sends no gradient into the backbone or the queries, and a test of
    what the FM terms reach, or of how a condition steers acting, would pass whatever the code did."""
    with torch.no_grad():
        for p in module.parameters():
            if not p.any():
                p.normal_(0.0, std)
    return module


@dataclass(frozen=True)
class Case:
    name: str
    vocab_size: int        # the project's vocabulary, pad (id 0) included
    image_size: int
    n_vision: int          # N_v
    head: DiTConfig
    lengths: tuple         # instruction lengths of the default batch

    def batch(self, seed: int = 1):
        """images (B, 3, H, W), right-padded ids and mask (B, L), actions (B, T, A)."""
        g = torch.Generator().manual_seed(seed)
        B, L = len(self.lengths), max(self.lengths)
        mask = torch.arange(L)[None] < torch.tensor(self.lengths)[:, None]
        ids = torch.randint(1, self.vocab_size, (B, L), generator=g).masked_fill(~mask, 0)
        images = torch.rand(B, 3, self.image_size, self.image_size, generator=g)
        actions = torch.rand(B, self.head.horizon, self.head.action_dim, generator=g) * 2 - 1
        return images, ids, mask, actions


@dataclass(frozen=True)
class TinyCase(Case):
    vlm: VLMConfig

    def policy(self, mode: str = "langforce", seed: int = 0, **kw) -> LangForcePolicy:
        torch.manual_seed(seed)
        policy = build_policy(self.vlm, LangForceConfig(**{"mode": mode, "n_queries": K, **kw}), self.head)
        randomise_zero_init(policy.head)
        return policy

    def first_instr_pos(self, mask: torch.Tensor, order: str) -> torch.Tensor:
        """(B,): the instruction follows Q (prior) or v directly (posterior, plain), in every row."""
        return torch.full((mask.shape[0],), self.n_vision + (K if order == "prior" else 0))

    def token_ids(self, ids: torch.Tensor) -> torch.Tensor:
        return ids  # the stand-in's vocabulary is the project's

    def embedding(self, policy) -> torch.nn.Module:
        return policy.backbone.words

    def embedding_rows(self, mask: torch.Tensor, order: str):
        """(b, row) of every real token in the output of `embedding`: the stand-in embeds l alone, (B, L, D)."""
        return mask.nonzero(as_tuple=True)


@dataclass(frozen=True)
class QwenCase(Case):
    words: tuple

    def policy(self, mode: str = "langforce", seed: int = 0, **kw) -> LangForcePolicy:
        from ecosystem.qwen3vl import Qwen3VLBackbone  # optional dependency: transformers
        backbone = Qwen3VLBackbone.tiny_random(list(self.words), image_size=self.image_size, seed=seed,
                                               max_instr_len=8)
        torch.manual_seed(seed)
        policy = LangForcePolicy(backbone, LangForceConfig(**{"mode": mode, "n_queries": K, **kw}), self.head)
        randomise_zero_init(policy.head)
        return policy

    def first_instr_pos(self, mask: torch.Tensor, order: str) -> torch.Tensor:
        """(B,): the instruction follows Q (prior) or the vision block vb directly (posterior, plain)."""
        return torch.full((mask.shape[0],), self.n_vision + 2 + (K if order == "prior" else 0))

    def token_ids(self, ids: torch.Tensor) -> torch.Tensor:
        return 8 + ids  # tiny_random's map (qwen3vl.TINY_WORD_OFFSET = 8), written out

    def embedding(self, policy) -> torch.nn.Module:
        return policy.backbone.model.get_input_embeddings()

    def embedding_rows(self, mask: torch.Tensor, order: str):
        """(b, row) of every real token in the (B, S, D) embeddings of the whole sequence."""
        b, j = mask.nonzero(as_tuple=True)
        return b, self.first_instr_pos(mask, order)[b] + j


# random residual weights (not the zero-init of training): a leak through any attention path must show at init
_VLM = VLMConfig(image_size=16, patch_size=8, vocab_size=20, max_instr_len=6, d_model=32, n_layers=2, n_heads=4,
                 zero_init=False)
TINY = TinyCase(name="tiny", vocab_size=_VLM.vocab_size, image_size=_VLM.image_size, n_vision=_VLM.n_vision,
                head=DiTConfig(action_dim=2, horizon=4, width=32, depth=2, n_heads=4, repeats=8),
                lengths=(6, 4, 2, 5), vlm=_VLM)
_WORDS = ("<pad>", "push", "pull", "the", "red", "blue", "cube", "ball", "to", "left", "right", "goal")
QWEN = QwenCase(name="qwen3vl-tiny", vocab_size=len(_WORDS), image_size=32, n_vision=(32 // 8) ** 2 // 4,
                head=DiTConfig(action_dim=2, horizon=4, cond_dim=64, width=32, depth=2, n_heads=4, repeats=4),
                lengths=(5, 3, 1, 4), words=_WORDS)  # tiny Qwen3-VL: patch 8, merge 2
BOTH = [TINY, pytest.param(QWEN, marks=pytest.mark.skipif(not HAS_TRANSFORMERS, reason="qwen3vl.py needs transformers"))]
