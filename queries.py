"""Latent Action Queries and the sequences of the dual branch (paper Sec. 3.2-3.3, Eq. 5-7).

K learnable embeddings Q join the VLM input, and only their last-layer states H_Q (B, K, D) reach
the action head. Under causal attention, where Q sits decides what H_Q sees, and what the LM scores
(the two terms of Eq. 7's LLR):

    prior      [v, Q, l]  (Eq. 5)  Q sees v only:   H_Q^prior models p(a | v);
                                   l is scored as log p(l | v, H_Q^prior)
    posterior  [v, l, Q]  (Eq. 6)  Q sees v and l:  H_Q^post models pi(a | v, l);
                                   l is scored as log p(l | v)
    plain      [v, l]              no queries: the QwenGR00T baseline, whose head reads every
                                   hidden state

Positions are built, never searched for: `build_layout` returns the index of every token and
`pred_pos`, the hidden state that predicts each instruction token (the one before it), so nothing
looks for a span by its token ids. Instructions are right-padded to L (instr_mask True on real
tokens); the attention mask is boolean (B, S, S), True = may attend: causal minus padded keys, a pad
row attending to itself only (no empty softmax row).
NOTE: pads stay inside the instruction slot, [v, Q, l.., pad..] and [v, l.., pad.., Q], so Q's
indices are the same for the whole batch and a padded sample computes what it computes alone
(Hugging Face backbones left-pad: their adapter builds its own layout).
NOTE: position ids name a token's role, not its place: v_i -> i, l_j -> N_v + j,
Q_k -> N_v + L_max + k in every order, so a learned absolute table gives l the same embedding in
both branches; only the causal mask differs.
"""

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

ORDERS = ("prior", "posterior", "plain")


# -----------------------------------------------------------------------------
# the queries themselves

class LatentActionQueries(nn.Module):
    """Q: K learnable embeddings in the VLM's input space (the paper's <|action_1|> .. <|action_K|>,
    here a parameter written into the input embeddings)."""

    def __init__(self, n_queries: int, d_model: int, init_std: float = 0.02):
        super().__init__()
        if not isinstance(n_queries, int) or n_queries < 1:
            raise ValueError(f"n_queries (K) must be an integer >= 1, got {n_queries!r}")
        if d_model < 1:
            raise ValueError(f"d_model must be >= 1, got {d_model!r}")
        self.embedding = nn.Parameter(init_std * torch.randn(n_queries, d_model))  # (K, D)

    def forward(self) -> torch.Tensor:
        return self.embedding


# -----------------------------------------------------------------------------
# where every token goes

@dataclass
class Layout:
    """Index bookkeeping of one branch's sequence of length S = N_v + K + L (K = 0 for 'plain')."""
    order: str                 # "prior", "posterior" or "plain"
    vision_pos: torch.Tensor   # (N_v,) indices of the vision tokens v
    query_pos: torch.Tensor    # (K,) indices of the queries Q (empty for "plain")
    instr_pos: torch.Tensor    # (L,) indices of the instruction slot l (real tokens, then pads)
    pred_pos: torch.Tensor     # (L,) index of the hidden state that predicts each instruction token
    instr_mask: torch.Tensor   # (B, L) bool, True on real instruction tokens
    valid: torch.Tensor        # (B, S) bool, False on pads
    position_ids: torch.Tensor  # (B, S) long, by role: v 0.., l N_v.., Q N_v + L_max..
    attn_mask: torch.Tensor    # (B, S, S) bool, True where row i may attend to column j


def check_instruction(instr_ids: torch.Tensor, instr_mask: torch.Tensor, vocab_size: int) -> None:
    """Raise ValueError naming the bad value unless (instr_ids, instr_mask) is a right-padded batch
    with ids in [0, vocab_size). Every backbone calls it at the top of its pass."""
    if instr_ids.dim() != 2 or instr_ids.dtype != torch.long:
        raise ValueError(f"instr_ids must be a (B, L) long tensor, got shape "
                         f"{tuple(instr_ids.shape)} dtype {instr_ids.dtype}")
    if instr_mask.shape != instr_ids.shape or instr_mask.dtype != torch.bool:
        raise ValueError(f"instr_mask must be a bool tensor of shape {tuple(instr_ids.shape)}, got "
                         f"shape {tuple(instr_mask.shape)} dtype {instr_mask.dtype}")
    real = instr_ids[instr_mask]
    if real.numel() and (real.min() < 0 or real.max() >= vocab_size):
        bad = real[(real < 0) | (real >= vocab_size)][0].item()
        raise ValueError(f"instruction token id {bad} is outside the vocabulary [0, {vocab_size})")
    if (instr_mask[:, 1:] & ~instr_mask[:, :-1]).any():
        row = int((instr_mask[:, 1:] & ~instr_mask[:, :-1]).any(1).nonzero()[0])
        raise ValueError(f"instr_mask row {row} is not right-padded (a real token follows a pad): "
                         f"{instr_mask[row].int().tolist()}")


def build_layout(n_vision: int, instr_mask: torch.Tensor, n_queries: int, order: str,
                 max_instr_len: int | None = None) -> Layout:
    """Lay out [v, Q, l] ('prior'), [v, l, Q] ('posterior') or [v, l] ('plain') for a padded batch.
    `max_instr_len` (L_max, default L) places the queries' position ids after every possible
    instruction."""
    if order not in ORDERS:
        raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
    if order == "plain" and n_queries != 0:
        raise ValueError(f"the 'plain' order has no queries, got n_queries={n_queries}")
    if order != "plain" and n_queries < 1:
        raise ValueError(f"order {order!r} needs n_queries (K) >= 1, got {n_queries}")
    B, L = instr_mask.shape
    K, dev = n_queries, instr_mask.device
    S = n_vision + K + L
    span = lambda start, n: torch.arange(start, start + n, device=dev)  # noqa: E731
    vision_pos = span(0, n_vision)
    if order == "prior":
        query_pos, instr_pos = span(n_vision, K), span(n_vision + K, L)
    else:  # the instruction directly follows v; the queries (if any) close the sequence
        instr_pos, query_pos = span(n_vision, L), span(n_vision + L, K)
    # The token before slot j predicts token j. Slots are contiguous and real tokens come first, so
    # the predictor of token 0 is the last Q (prior) or the last vision token (posterior, plain).
    pred_pos = instr_pos - 1

    L_max = L if max_instr_len is None else max_instr_len
    if L > L_max:
        raise ValueError(f"instruction length {L} exceeds max_instr_len {L_max}")
    valid = torch.ones(B, S, dtype=torch.bool, device=dev)
    valid[:, instr_pos] = instr_mask
    role = torch.empty(S, dtype=torch.long, device=dev)
    role[vision_pos] = span(0, n_vision)
    role[instr_pos] = span(n_vision, L)
    role[query_pos] = span(n_vision + L_max, K)
    position_ids = role.expand(B, S)
    causal = torch.ones(S, S, dtype=torch.bool, device=dev).tril()
    eye = torch.eye(S, dtype=torch.bool, device=dev)
    attn_mask = (causal & valid[:, None, :]) | eye  # (B, S, S)
    return Layout(order, vision_pos, query_pos, instr_pos, pred_pos, instr_mask, valid,
                  position_ids, attn_mask)


def assemble(layout: Layout, vision: torch.Tensor, instr: torch.Tensor,
             queries: torch.Tensor | None) -> torch.Tensor:
    """Concatenate the embeddings in the layout's order:
    (B, N_v, D), (B, L, D), (K, D) -> (B, S, D). The backbone has checked their shapes."""
    if layout.order == "plain":
        return torch.cat([vision, instr], dim=1)
    q = queries.unsqueeze(0).expand(len(vision), -1, -1)  # (B, K, D)
    parts = [vision, q, instr] if layout.order == "prior" else [vision, instr, q]
    return torch.cat(parts, dim=1)


# -----------------------------------------------------------------------------
# what comes out: H_Q and log p(l | ...)

def gather_queries(hidden: torch.Tensor, layout: Layout) -> torch.Tensor:
    """H_Q: the last-layer hidden states of the query tokens, (B, S, D) -> (B, K, D)."""
    return hidden[:, layout.query_pos]


def instruction_logprobs(hidden: torch.Tensor, layout: Layout, instr_ids: torch.Tensor,
                         lm_head: nn.Module) -> torch.Tensor:
    """log p(l_j | everything before l_j) for every instruction slot, (B, L) float32, 0 on pads
    (their mean over the real tokens: langforce.mean_token).

    The LM head runs only at the L predictor positions, in float32 (a real vocabulary is ~152k
    wide), also inside the caller's bf16 autocast.
    """
    h = hidden[:, layout.pred_pos].float()                 # (B, L, D)
    with torch.autocast(h.device.type, enabled=False):
        logp = F.log_softmax(lm_head(h).float(), dim=-1)   # (B, L, V)
    logp = logp.gather(-1, instr_ids.unsqueeze(-1)).squeeze(-1)  # (B, L)
    return logp.masked_fill(~layout.instr_mask, 0.0)


if __name__ == "__main__":
    # Print the two masks of a batch of two instructions (lengths 3 and 1) with N_v = 2 and K = 2.
    mask = torch.tensor([[True, True, True], [True, False, False]])
    for order in ("prior", "posterior"):
        lay = build_layout(2, mask, 2, order)
        names = ["v"] * 2 + (["Q"] * 2 + ["l"] * 3 if order == "prior" else ["l"] * 3 + ["Q"] * 2)
        print(f"{order}: {' '.join(names)}   Q at {lay.query_pos.tolist()}, "
              f"l at {lay.instr_pos.tolist()}, "
              f"predicted from {lay.pred_pos.tolist()}")
        for b in range(2):
            print(f" sample {b} (position ids {lay.position_ids[b].tolist()})")
            for i, name in enumerate(names):
                print("   ", name, "".join("x" if a else "." for a in lay.attn_mask[b, i].tolist()))
