"""The stand-in VLM: a small causal transformer that implements langforce.Backbone (paper
Sec. 3.2-3.3, Eq. 5-7).

`TinyVLM` stands in for Qwen3-VL (ecosystem/qwen3vl.py) on a CPU. One branch is one pass over the
sequence that queries.build_layout lays out, prior [v, Q, l] (Eq. 5), posterior [v, l, Q] (Eq. 6) or
plain [v, l], returning the last-layer hidden states, H_Q and, unless the pass is unscored (acting),
log p(l_j | what precedes l_j) (Eq. 7); `forward_branches` runs several branches in one pass over
[v | suffix_1 | suffix_2 ..], v computed once (shared_prefix_mask). The inputs are checked once, at
the top of each pass (`check_inputs`).
v comes from one of two towers (VLMConfig.obs): "pixels" cuts images (B, 3, H, W) in [0, 1] into
patches, one token each; "objects" embeds each object row (B, N_v, F) as a token, a perfect detector
(the transformer must still bind the words to the objects). l: right-padded word ids, pad 0,
embeddings tied to the LM head as in GPT-2. Positions: a learned absolute table indexed by role
(queries.py). Pre-LN blocks obey the layout's (B, S, S) mask.
NOTE: each image is standardised per channel before the patch embedding (embed_vision says why).
NOTE: the output projection of every residual branch (attention and MLP) starts at zero, so each
block starts as the identity (as DiT's adaLN-Zero, or the zero-init residuals of Goyal et al. 2017),
not GPT-2's N(0, 0.02).
"""

from dataclasses import dataclass
from typing import Annotated

import torch
import torch.nn as nn
import torch.nn.functional as F

from dit import DiTConfig
from langforce import MODES, Backbone, BranchOutput, LangForceConfig, LangForcePolicy, check_vision
from queries import (Layout, assemble, build_layout, check_instruction, gather_queries,
                     instruction_logprobs)


# -----------------------------------------------------------------------------
# config

@dataclass
class VLMConfig:
    """Size and vision tower of the stand-in VLM (TinyVLM). Validated on construction."""
    image_size: Annotated[int, "H = W of the input image"] = 32
    patch_size: Annotated[int, "side of a square patch; N_v = (H / patch)^2 vision tokens"] = 8
    obs: Annotated[str, "what v is, hence the vision tower: 'pixels' (image patches) or 'objects' "
                        "(a token per object)"] = "pixels"
    n_objects: Annotated[int, "'objects': N_v, rows per observation"] = 6
    object_dim: Annotated[int, "'objects': F, features per row (toy_scene.object_features: kind, "
                               "position, angle, colour)"] = 11
    vocab_size: Annotated[int, "instruction vocabulary, pad (id 0) included"] = 32
    max_instr_len: Annotated[int, "L, the longest instruction the position table holds"] = 16
    max_queries: Annotated[int, "the largest K the position table holds"] = 64
    d_model: Annotated[int, "D, the hidden size (the width of H_Q)"] = 64
    n_layers: Annotated[int, "transformer blocks"] = 2
    n_heads: Annotated[int, "attention heads"] = 4
    mlp_ratio: Annotated[float, "MLP width / D"] = 4.0
    zero_init: Annotated[bool, "residual branches' output projections start at 0 (NOTE in the "
                               "module docstring)"] = True

    def __post_init__(self):
        if self.obs not in ("pixels", "objects"):
            raise ValueError(f"obs must be 'pixels' or 'objects', got {self.obs!r}")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size "
                             f"{self.patch_size}")
        if self.d_model % self.n_heads:
            raise ValueError(f"d_model {self.d_model} is not divisible by n_heads {self.n_heads}")
        for name in ("vocab_size", "max_instr_len", "max_queries", "n_layers", "n_objects",
                     "object_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")

    @property
    def n_vision(self) -> int:  # N_v
        if self.obs == "objects":
            return self.n_objects
        return (self.image_size // self.patch_size) ** 2


# -----------------------------------------------------------------------------
# the transformer block

class Block(nn.Module):
    """Pre-LN transformer block; attention obeys an explicit boolean (B, S, S) mask."""

    def __init__(self, cfg: VLMConfig):
        super().__init__()
        D = cfg.d_model
        self.n_heads = cfg.n_heads
        self.ln1, self.ln2 = nn.LayerNorm(D), nn.LayerNorm(D)
        self.qkv, self.proj = nn.Linear(D, 3 * D), nn.Linear(D, D)
        hidden = int(cfg.mlp_ratio * D)
        self.mlp = nn.Sequential(nn.Linear(D, hidden), nn.GELU(), nn.Linear(hidden, D))

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor) -> torch.Tensor:
        B, S, D = x.shape
        H = self.n_heads
        qkv = self.qkv(self.ln1(x)).view(B, S, 3, H, D // H).permute(2, 0, 3, 1, 4)
        q, k, v = qkv  # each (B, H, S, D/H); v here the attention's values, not the observation
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask[:, None])  # (B, H, S, D/H)
        x = x + self.proj(a.transpose(1, 2).reshape(B, S, D))
        return x + self.mlp(self.ln2(x))


def shared_prefix_mask(layouts: list[Layout], n_vision: int) -> torch.Tensor:
    """The (B, S', S') mask of [v | suffix_1 | suffix_2 ..], S' = N_v + the suffixes' lengths: v
    sees v as in every branch, and each branch's suffix sees v and itself exactly as in its own
    layout, nothing else."""
    N_v = n_vision
    spans = [lay.attn_mask.shape[1] - N_v for lay in layouts]
    B, S = layouts[0].attn_mask.shape[0], N_v + sum(spans)
    mask = torch.zeros(B, S, S, dtype=torch.bool, device=layouts[0].attn_mask.device)
    mask[:, :N_v, :N_v] = layouts[0].attn_mask[:, :N_v, :N_v]
    start = N_v
    for lay, n in zip(layouts, spans):
        rows = slice(start, start + n)
        mask[:, rows, :N_v] = lay.attn_mask[:, N_v:, :N_v]
        mask[:, rows, rows] = lay.attn_mask[:, N_v:, N_v:]
        start += n
    return mask


# -----------------------------------------------------------------------------
# the stand-in VLM

class TinyVLM(Backbone):
    """A small causal transformer VLM (vision tower, word embeddings, pre-LN blocks, tied LM head)
    that runs the three branch orders of queries.build_layout; see the module docstring for its
    conventions."""

    def __init__(self, cfg: VLMConfig):
        super().__init__()
        self.cfg, self.d_model = cfg, cfg.d_model
        D = cfg.d_model
        if cfg.obs == "pixels":
            self.patch = nn.Conv2d(3, D, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        else:
            self.objects = nn.Sequential(nn.Linear(cfg.object_dim, D), nn.GELU(), nn.Linear(D, D))
        self.words = nn.Embedding(cfg.vocab_size, D)
        self.pos = nn.Embedding(cfg.n_vision + cfg.max_queries + cfg.max_instr_len, D)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(D)
        self.lm_head = nn.Linear(D, cfg.vocab_size, bias=False)
        self.lm_head.weight = self.words.weight  # tied, as in GPT-2
        self.apply(self._init_weights)
        for block in self.blocks if cfg.zero_init else ():  # NOTE: zero-init residual branches
            nn.init.zeros_(block.proj.weight)
            nn.init.zeros_(block.mlp[-1].weight)

    @staticmethod
    def _init_weights(m: nn.Module):
        if isinstance(m, (nn.Linear, nn.Embedding, nn.Conv2d)):
            nn.init.normal_(m.weight, std=0.02)
            if getattr(m, "bias", None) is not None:
                nn.init.zeros_(m.bias)

    def check_inputs(self, v, instr_ids, instr_mask, queries) -> torch.Tensor:
        """Refuse (ValueError naming the value), once per pass, what this VLM cannot read: v not of
        its tower's shape, empty or not finite (check_vision), l not a right-padded batch of B rows
        in its vocabulary (queries.check_instruction; its length build_layout checks), queries not
        (K, D) or more than its position table holds. Returns instr_ids with every pad slot set to
        id 0: pads are ignored everywhere, their ids too (any id of the vocabulary serves the
        embedding lookup and the log-prob gather, and both are masked out: attention,
        instr_logp)."""
        if self.cfg.obs == "objects":
            shape = (self.cfg.n_objects, self.cfg.object_dim)
            if v.dim() != 3 or tuple(v.shape[1:]) != shape or not v.is_floating_point():
                raise ValueError(f"object rows must be a float tensor of shape (B, {shape[0]}, "
                                 f"{shape[1]}), got shape {tuple(v.shape)} dtype {v.dtype}")
        else:
            s = self.cfg.image_size
            if v.dim() != 4 or tuple(v.shape[1:]) != (3, s, s) or not v.is_floating_point():
                raise ValueError(f"images must be a float tensor of shape (B, 3, {s}, {s}), got "
                                 f"shape {tuple(v.shape)} dtype {v.dtype}")
        check_vision(v)
        check_instruction(instr_ids, instr_mask, self.cfg.vocab_size)
        if instr_ids.shape[0] != v.shape[0]:
            raise ValueError(f"batch of {v.shape[0]} images but {instr_ids.shape[0]} instructions")
        if queries is not None and (queries.dim() != 2 or queries.shape[1] != self.d_model):
            raise ValueError(f"queries must be (K, {self.d_model}), got {tuple(queries.shape)}")
        if queries is not None and len(queries) > self.cfg.max_queries:
            raise ValueError(f"K = {len(queries)} queries exceed max_queries "
                             f"{self.cfg.max_queries}")
        return instr_ids.masked_fill(~instr_mask, 0)

    def embed_vision(self, v: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) images, or (B, N_v, F) object rows, -> (B, N_v, D) vision tokens."""
        if self.cfg.obs == "objects":
            return self.objects(v.to(self.objects[0].weight.dtype))
        v = v.to(self.patch.weight.dtype)  # any float precision: the convolution needs the weights'
        # NOTE: each image is standardised per channel first. A uniform background fills most of
        # every patch; unnormalised, its constant colour swamped the vision tokens and the toy's
        # policies learned to ignore the image (docs/notes.md, section 8).
        x = (v - v.mean((2, 3), keepdim=True)) / (v.std((2, 3), keepdim=True) + 1e-2)
        return self.patch(x).flatten(2).transpose(1, 2)

    def embed(self, vision, instr_ids, instr_mask, queries, order):
        """The layout of one branch and its input embeddings (B, S, D), positions added, from the
        vision token embeddings (B, N_v, D) and the ids that `check_inputs` returns."""
        B, N_v, D = vision.shape
        K = 0 if queries is None else queries.shape[0]
        layout = build_layout(N_v, instr_mask, K, order, self.cfg.max_instr_len)
        x = assemble(layout, vision, self.words(instr_ids), queries)       # (B, S, D)
        return layout, x + self.pos(layout.position_ids)

    def output(self, x: torch.Tensor, layout: Layout, instr_ids: torch.Tensor,
               score: bool) -> BranchOutput:
        """What the method reads from the last block's output x (B, S, D); the LM head runs only if
        l is to be scored."""
        hidden = self.ln_f(x)
        return BranchOutput(
            hidden=hidden, valid=layout.valid, vision=hidden[:, layout.vision_pos],
            h_q=gather_queries(hidden, layout) if len(layout.query_pos) else None,
            instr_logp=instruction_logprobs(hidden, layout, instr_ids, self.lm_head) if score
            else None,
            instr_mask=layout.instr_mask)

    def forward_branch(self, v, instr_ids, instr_mask, queries, order, score=True) -> BranchOutput:
        instr_ids = self.check_inputs(v, instr_ids, instr_mask, queries)
        layout, x = self.embed(self.embed_vision(v), instr_ids, instr_mask, queries, order)
        for block in self.blocks:
            x = block(x, layout.attn_mask)
        return self.output(x, layout, instr_ids, score)

    def forward_branches(self, v, instr_ids, instr_mask, queries, orders,
                         score=True) -> tuple[BranchOutput, ...]:
        """The branches of `orders` in one pass over one sequence, [v | Q l | l Q] for (prior,
        posterior): v once, then each branch's suffix, under shared_prefix_mask
        (Backbone.forward_branches says why that is exact). NOTE: chosen over caching v's keys and
        values and running the suffixes against them (the same FLOPs): one pass over the longer
        sequence launches half the small ops (timing: docs/notes.md, 8)."""
        instr_ids = self.check_inputs(v, instr_ids, instr_mask, queries)
        vision = self.embed_vision(v)                                      # (B, N_v, D), once
        N_v = vision.shape[1]
        embedded = [self.embed(vision, instr_ids, instr_mask, None if o == "plain" else queries, o)
                    for o in orders]
        layouts = [lay for lay, _ in embedded]
        x = torch.cat([embedded[0][1][:, :N_v]] + [x[:, N_v:] for _, x in embedded], dim=1)
        mask = shared_prefix_mask(layouts, N_v)                            # x: (B, S', D)
        for block in self.blocks:
            x = block(x, mask)
        outs, start = [], N_v
        for lay in layouts:
            n = lay.attn_mask.shape[1] - N_v
            branch = torch.cat([x[:, :N_v], x[:, start:start + n]], dim=1)  # (B, N_v + n, D)
            outs.append(self.output(branch, lay, instr_ids, score))
            start += n
        return tuple(outs)


# -----------------------------------------------------------------------------
# a policy on it

def build_policy(vlm_cfg: VLMConfig, cfg: LangForceConfig, head_cfg: DiTConfig) -> LangForcePolicy:
    """A policy on the stand-in VLM, with the head's condition width set to the VLM's."""
    head_cfg = DiTConfig(**{**head_cfg.__dict__, "cond_dim": vlm_cfg.d_model})
    return LangForcePolicy(TinyVLM(vlm_cfg), cfg, head_cfg)


if __name__ == "__main__":
    # Train every mode briefly on one random batch and print every loss term.
    torch.set_num_threads(1)
    torch.manual_seed(0)
    vlm_cfg, head_cfg = VLMConfig(), DiTConfig()
    B, L = 32, 8
    images = torch.rand(B, 3, vlm_cfg.image_size, vlm_cfg.image_size)
    lengths = torch.randint(3, L + 1, (B,))
    instr_mask = torch.arange(L)[None] < lengths[:, None]
    instr_ids = torch.randint(1, vlm_cfg.vocab_size, (B, L)).masked_fill(~instr_mask, 0)
    actions = torch.randn(B, head_cfg.horizon, head_cfg.action_dim).clamp(-1, 1)
    for mode in MODES:
        policy = build_policy(vlm_cfg, LangForceConfig(mode=mode), head_cfg)
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
        n_params = sum(p.numel() for p in policy.parameters())
        for step in range(61):
            terms = policy.loss(images, instr_ids, instr_mask, actions)
            opt.zero_grad()
            terms["total"].backward()
            opt.step()
            if step % 30 == 0:
                print(f"{mode:12s} ({n_params / 1e3:.0f}k params) step {step:3d} "
                      + " ".join(f"{k} {v.item():7.4f}" for k, v in terms.items()))
        chunk = policy.act(images[:2], instr_ids[:2], instr_mask[:2],
                           generator=torch.Generator().manual_seed(0))
        print(f"{mode:12s} act -> chunk of shape {tuple(chunk.shape)}")
