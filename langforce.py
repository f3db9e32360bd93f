"""LangForce: the dual-branch policy and its losses (paper Sec. 3, Eq. 5-9), on any VLM backbone.

`Backbone` is what the method needs from a VLM: one pass over a branch, prior [v, Q, l] (Eq. 5),
posterior [v, l, Q] (Eq. 6) or plain [v, l], giving the hidden states, H_Q and the instruction's
per-token log-probs. `LangForcePolicy` adds the queries (queries.py) and the flow-matching head
(dit.py, Eq. 8), in one of MODES: baseline (QwenGR00T: the head reads every hidden state of [v, l]),
queries (the head reads H_Q of [v, l, Q]), vision_only (the head reads the states of v), and
langforce, trained by Eq. 9 with the LLR of Eq. 7:

    total = (1 - lam) FM(H_Q^post) + lam FM(sg(H_Q^prior)) - beta LLR
    LLR   = mean-token log p(l | v, H_Q^prior) - sg(mean-token log p(l | v))

so FM(sg(H_Q^prior)) trains the head only, and -beta LLR (beta times the prior branch's instruction
cross-entropy, plus a constant) the backbone and the queries only (the tests check both to the bit).

Conventions
- The acting branch serves pi(a | v, l): the posterior [v, l, Q] with queries, the plain [v, l]
  without. The loss's keys fm_post and nll_post are its terms in every mode (stored names).
- Inputs are refused (ValueError naming the value) once, where they enter: the policy's own (state,
  actions, the pads) by `check_inputs` at the top of `loss` and `act`, v and l by the backbone at
  the top of its pass, C by the head; an instruction without a real token where it is scored
  (`mean_token`), so acting with a blank instruction stays legitimate.
- Acting runs one branch and scores no instruction (`score=False`).

NOTE (deviations): Q is a parameter written into the input embeddings, not K new vocabulary rows
(equivalent); vision_only reads the states of v from a [v, l] pass (under the causal mask, those of
[v] alone); an instruction without a real token raises instead of scoring 0; the public code's
hard-token LLR and shortcut gate are options, off by default, and so is the paper's
auxiliary-language control (`aux_lm`: a policy without the LLR trained on -log p(l | v) of its
acting branch beside FM). Three more options, off by default, are not in the paper (each marked
NOTE: where it acts): `llr_reaches` ("queries_and_head": the LLR's gradient reaches only the queries
and the LM head, a probe of the mechanism by which the LLR teaches the shared blocks the scene's
cue); `p_null` (classifier-free guidance against a learned null instruction, mode baseline);
`cf_weight` (a counterfactual contrast of the demonstrated chunk's FM loss over the scene's
instructions). No demo here: `python tiny_vlm.py` trains every mode.
"""

import math
from dataclasses import dataclass
from typing import Annotated

import torch
import torch.nn as nn
import torch.nn.functional as F

from dit import DiTConfig, FlowMatchingHead, sample_time
from queries import LatentActionQueries

MODES = ("baseline", "queries", "vision_only", "langforce")
LLR_REACHES = ("all", "queries_and_head")


# -----------------------------------------------------------------------------
# config

@dataclass
class LangForceConfig:
    """The method's settings: the mode, K and the weights lambda, beta of Eq. 9, and the public
    code's optional LLR extras (off by default). Validated on construction."""
    mode: Annotated[str, "one of MODES"] = "langforce"
    n_queries: Annotated[int, "K, the number of Latent Action Queries (paper: 64)"] = 8
    lam: Annotated[float, "lambda, weight of the prior-branch FM loss (Eq. 9)"] = 0.3
    beta: Annotated[float, "beta, weight of the LLR (Eq. 9)"] = 0.1
    hard_token_k: Annotated[int, "public-code extra: LLR over the k tokens of highest posterior "
                                 "NLL (0: all; public: 16)"] = 0
    shortcut_gate: Annotated[bool, "public-code extra: weight each sample's LLR by how predictable "
                                   "l is from v"] = False
    gate_ratio: Annotated[float, "tau = gate_ratio * EMA(mean posterior NLL)"] = 0.7
    gate_momentum: Annotated[float, "EMA momentum of that mean"] = 0.99
    gate_temp: Annotated[float, "temperature of the gate's sigmoid"] = 0.5
    shared_prefix: Annotated[bool, "one pass over v for both branches (Backbone.forward_branches); "
                                   "False: 2 passes"] = True
    # beyond the paper (NOTE:), each off by default
    llr_reaches: Annotated[str, "what -beta LLR trains, one of LLR_REACHES: 'all' (the paper) or "
                                "'queries_and_head' (not the shared blocks)"] = "all"
    p_null: Annotated[float, "mode baseline: fraction of the training samples whose words a "
                             "learned null instruction replaces (0: off; guided acting then "
                             "v_null + w (v_l - v_null))"] = 0.0
    cf_weight: Annotated[float, "weight of the counterfactual contrast of the FM loss over the "
                                "scene's instructions (0: off)"] = 0.0
    cf_tau: Annotated[float, "tau, temperature of that contrast's softmax over -FM / tau"] = 0.1
    aux_lm: Annotated[float, "the paper's auxiliary-language control: weight of -log p(l | v), "
                             "mean over l's tokens, of the acting branch, added to the loss "
                             "(0: off)"] = 0.0

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if not isinstance(self.n_queries, int) or self.n_queries < 1:
            raise ValueError(f"n_queries (K) must be an integer >= 1, got {self.n_queries!r}")
        if not 0.0 <= self.lam <= 1.0:
            raise ValueError(f"lam (lambda) must lie in [0, 1], got {self.lam}")
        if self.beta < 0 or not math.isfinite(self.beta):
            raise ValueError(f"beta must be finite and >= 0, got {self.beta}")
        if self.hard_token_k < 0:
            raise ValueError(f"hard_token_k must be >= 0, got {self.hard_token_k}")
        if self.llr_reaches not in LLR_REACHES:
            raise ValueError(f"llr_reaches must be one of {LLR_REACHES}, got {self.llr_reaches!r}")
        if self.llr_reaches != "all" and self.mode != "langforce":
            raise ValueError(f"llr_reaches {self.llr_reaches!r} needs mode 'langforce' (the LLR), "
                             f"got {self.mode!r}")
        if not 0.0 <= self.p_null <= 1.0:
            raise ValueError(f"p_null must lie in [0, 1], got {self.p_null}")
        if self.p_null and self.mode != "baseline":
            raise ValueError(f"p_null {self.p_null} needs mode 'baseline' (its condition is "
                             f"[v, l]), got {self.mode!r}")
        if self.cf_weight < 0 or not math.isfinite(self.cf_weight):
            raise ValueError(f"cf_weight must be finite and >= 0, got {self.cf_weight}")
        if not (self.cf_tau > 0 and math.isfinite(self.cf_tau)):
            raise ValueError(f"cf_tau must be finite and > 0, got {self.cf_tau}")
        if self.aux_lm < 0 or not math.isfinite(self.aux_lm):
            raise ValueError(f"aux_lm must be finite and >= 0, got {self.aux_lm}")
        if self.aux_lm and self.mode == "langforce":
            raise ValueError(f"aux_lm {self.aux_lm} is the control of a policy without the LLR; "
                             f"mode 'langforce' trains the language through -beta LLR: use beta")

    @property
    def uses_queries(self) -> bool:
        return self.mode in ("queries", "langforce")


# -----------------------------------------------------------------------------
# checks: bad input is named where it enters, once, not where it first breaks something

PAD_ID = 0  # word id 0 is the pad in every backbone's vocabulary (TinyVLM's, qwen3vl's word map)


def _which_samples(flags: torch.Tensor) -> str:
    """'sample 2' or 'samples 0, 1, 2' for the True entries of a (B,) bool tensor (the first 8)."""
    idx = flags.nonzero().flatten().tolist()
    names = ", ".join(map(str, idx[:8])) + (f" and {len(idx) - 8} more" if len(idx) > 8 else "")
    return f"sample{'s' if len(idx) > 1 else ''} {names}"


def check_vision(v: torch.Tensor) -> None:
    """Refuse an empty batch (B = 0: every mean would be NaN) and name the samples whose observation
    v (image or object rows) holds NaN or inf. Backbones call it before their first layer;
    unchecked, a NaN surfaced in the head as "cond contains NaN or inf"."""
    if (v.shape[0] if v.dim() else 0) == 0:
        raise ValueError(f"empty batch: v has shape {tuple(v.shape)} (B = 0); give at least one "
                         f"sample")
    bad = ~torch.isfinite(v).flatten(1).all(1)
    if bad.any():
        raise ValueError(f"v holds NaN or inf in {_which_samples(bad)}")


def check_inputs(instr_ids, instr_mask, state=None, actions=None, dtype=torch.float32):
    """The policy's own inputs of `loss` and `act`, refused (ValueError naming the value) where the
    backbone and the head would compute on them silently: a pad id under a True instr_mask (it
    would be scored and attended to as a word), a state with NaN or inf (the head reads it as a
    token), actions not (B, T, A). Returns state and actions in the weights' float `dtype`
    (float64 ones cast, as images are). v and l are the backbone's to check, C and the shapes the
    head's."""
    pads = instr_mask & (instr_ids == PAD_ID) if instr_mask.shape == instr_ids.shape else None
    if pads is not None and pads.dim() == 2 and pads.any():
        raise ValueError(f"pad id {PAD_ID} under a True instr_mask in "
                         f"{_which_samples(pads.any(1))}: mark pads False in instr_mask "
                         f"(evaluate.to_model_inputs does: instr_ids != PAD_ID)")
    if state is not None:
        if not state.is_floating_point():
            raise ValueError(f"state must be a float tensor (B, state_dim), got dtype "
                             f"{state.dtype}")
        bad = ~torch.isfinite(state).flatten(1).all(1)
        if bad.any():
            raise ValueError(f"state holds NaN or inf in {_which_samples(bad)}")
        state = state.to(dtype)
    if actions is not None:
        if actions.dim() != 3 or not actions.is_floating_point():
            raise ValueError(f"actions must be a float chunk (B, T, A), got shape "
                             f"{tuple(actions.shape)} dtype {actions.dtype}")
        actions = actions.to(dtype)
    return state, actions


# -----------------------------------------------------------------------------
# the backbone interface

@dataclass
class BranchOutput:
    """What one pass of the VLM over a branch's sequence gives the method."""
    hidden: torch.Tensor        # (B, S, D) last-layer hidden states of the whole sequence
    valid: torch.Tensor         # (B, S) bool, False on padding
    vision: torch.Tensor        # (B, N_v, D) the hidden states of the vision tokens
    h_q: torch.Tensor | None    # (B, K, D) H_Q, None for the 'plain' order
    instr_logp: torch.Tensor | None  # (B, L) float32 log p(l_j | what precedes l_j), 0 on pads;
    #                                  None from a pass with score=False
    instr_mask: torch.Tensor    # (B, L) bool, True on real instruction tokens


class Backbone(nn.Module):
    """The operations LangForce needs from a VLM. Subclasses set `d_model` and implement
    forward_branch; they may override forward_branches to share the vision prefix between branches.
    Two implementations: tiny_vlm.TinyVLM, a small stand-in VLM that trains on a CPU, and
    ecosystem.qwen3vl.Qwen3VLBackbone on Qwen3-VL."""
    d_model: int

    def forward_branch(self, v: torch.Tensor, instr_ids: torch.Tensor, instr_mask: torch.Tensor,
                       queries: torch.Tensor | None, order: str,
                       score: bool = True) -> BranchOutput:
        """v: the observation as the backbone takes it, images (B, 3, H, W) floats in [0, 1] or, for
        the stand-in's object tower, object rows (B, N_v, F); instr_ids, instr_mask (B, L)
        right-padded, the ids in pad slots ignored; queries (K, D) or None; order 'prior'
        [v, Q, l], 'posterior' [v, l, Q] or 'plain' [v, l]; score False skips the LM head
        (instr_logp None: acting). v and l are checked here, once, before the first layer
        (check_vision, queries.check_instruction)."""
        raise NotImplementedError

    def forward_branches(self, v: torch.Tensor, instr_ids: torch.Tensor, instr_mask: torch.Tensor,
                         queries: torch.Tensor, orders: tuple[str, ...],
                         score: bool = True) -> tuple[BranchOutput, ...]:
        """One BranchOutput per order, for the same batch and queries ('plain' gets none).

        Every order starts with v, and under the causal mask v attends only to v, so the vision
        prefix's hidden states (and every layer's keys and values over it) are the same in each
        branch: a backbone may compute them once. This default runs each branch in full: the
        reference that a shared path must equal (tests/test_shared_prefix.py).
        """
        return tuple(self.forward_branch(v, instr_ids, instr_mask,
                                         None if o == "plain" else queries, o, score=score)
                     for o in orders)


# -----------------------------------------------------------------------------
# the method

def mean_token(logp: torch.Tensor, instr_mask: torch.Tensor) -> torch.Tensor:
    """Mean over the real tokens of each instruction (nats per token), (B, L) -> (B,): the average
    of the LLR (Eq. 7) and of the instruction NLLs. An instruction without a real token (all
    pads, or L = 0) is refused, naming the samples: over none the mean would read exactly 0, the
    symptom of the public code's silent-zero LLR."""
    empty = ~instr_mask.any(1)
    if empty.any():
        raise ValueError(f"no real instruction token in {_which_samples(empty)} (instr_mask all "
                         f"False{', L = 0' if instr_mask.shape[1] == 0 else ''}): the LLR and the "
                         f"instruction NLLs average over the real tokens (Eq. 7); give every "
                         f"sample of a loss batch its words")
    return (logp * instr_mask).sum(1) / instr_mask.sum(1)


class LangForcePolicy(nn.Module):
    """A VLA policy pi(a | v, l): a VLM backbone (any `Backbone`), the Latent Action Queries (modes
    'queries' and 'langforce') and the flow-matching action head, in one of MODES.

    `loss` gives every term of Eq. 9 for a batch of demonstrations, `llr` the LLR of Eq. 7; `act`
    samples action chunks from the acting branch (one backbone pass); `condition` is the head's
    condition C, `branch` one pass of a branch.

        policy = LangForcePolicy(backbone, LangForceConfig(mode="langforce"),
                                 DiTConfig(cond_dim=backbone.d_model))
    """

    def __init__(self, backbone: Backbone, cfg: LangForceConfig, head_cfg: DiTConfig):
        super().__init__()
        if head_cfg.cond_dim != backbone.d_model:
            raise ValueError(f"head cond_dim {head_cfg.cond_dim} != backbone d_model "
                             f"{backbone.d_model}")
        self.cfg, self.backbone = cfg, backbone
        D = backbone.d_model
        self.queries = LatentActionQueries(cfg.n_queries, D) if cfg.uses_queries else None
        self.head = FlowMatchingHead(head_cfg)
        # NOTE: beyond the paper: the learned null instruction n of classifier-free guidance, one
        # input token (made after the head, so that the head's initialisation is the baseline's of
        # the same seed)
        self.null = LatentActionQueries(1, D) if cfg.p_null else None
        # EMA of the batch-mean posterior NLL for the shortcut gate; NaN until the first batch.
        self.register_buffer("gate_nll_ema", torch.tensor(float("nan")))

    def loss(self, v, instr_ids, instr_mask, actions, state=None,
             other_ids=None) -> dict[str, torch.Tensor]:
        """Every term of Eq. 9 separately, plus the two instruction NLLs (nats/token) and the total.

        Terms a mode does not compute are NaN, so a log can never mistake 'absent' for 'zero'. Every
        sample needs a real instruction token (mean_token), in every mode: each logs the NLL of l.
        other_ids (B, M, L): the scene's other instructions, which cf_weight > 0 needs (`contrast`).
        """
        state, actions = check_inputs(instr_ids, instr_mask, state, actions, self.head_dtype)
        if self.cfg.cf_weight and (other_ids is None or other_ids.dim() != 3 or
                                   other_ids.shape[::2] != instr_ids.shape):
            raise ValueError(f"cf_weight {self.cfg.cf_weight} needs other_ids (B, M, L) = "
                             f"({instr_ids.shape[0]}, M, {instr_ids.shape[1]}), got "
                             f"{None if other_ids is None else tuple(other_ids.shape)}")
        nan = torch.tensor(float("nan"))
        langforce = self.cfg.mode == "langforce"
        prior_own_pass = langforce and self.cfg.llr_reaches != "all"  # prior_for_llr's pass
        # the acting branch: [v, l, Q] with queries, [v, l] without; its terms keep the stored
        # names fm_post and nll_post in every mode
        orders = (self.acting_order, "prior") if langforce and not prior_own_pass else \
            (self.acting_order,)
        acting, *prior = self.branches(v, instr_ids, instr_mask, orders)
        cond, cond_mask = self._condition_from(acting)
        words_cond, words_mask = cond, cond_mask
        if self.cfg.p_null:  # NOTE: beyond the paper: a fraction p_null of the samples sees n
            drop = torch.rand(cond.shape[0], device=cond.device) < self.cfg.p_null
            null, null_mask = self.null_condition(v, instr_ids, instr_mask)  # (B, S + 1, D)
            # the words' condition gets one more token, masked, to match the null's length
            one_more = lambda x: torch.cat([x, x.new_zeros(len(x), 1, *x.shape[2:])], 1)  # noqa
            cond = torch.where(drop[:, None, None], null, one_more(cond))   # (B, S + 1, D)
            cond_mask = torch.where(drop[:, None], null_mask, one_more(cond_mask))
        fm_acting = self.head.loss(actions, cond, cond_mask=cond_mask, state=state)
        nll_acting = -mean_token(acting.instr_logp, instr_mask).mean()
        extra = {}
        if self.cfg.cf_weight:
            ce = self.contrast(v, actions, state, words_cond, words_mask, other_ids)
            fm_acting, extra = fm_acting + self.cfg.cf_weight * ce, dict(cf_ce=ce.detach())
        if not langforce:
            # the auxiliary-language control: the LLR's language term without the prior branch
            total = fm_acting + self.cfg.aux_lm * nll_acting if self.cfg.aux_lm else fm_acting
            return dict(total=total, fm_post=fm_acting.detach(), fm_prior=nan, llr=nan,
                        nll_post=nll_acting.detach(), nll_prior=nan, **extra)
        post = acting  # in mode langforce the acting branch is the posterior [v, l, Q]
        prior = self.prior_for_llr(v, instr_ids, instr_mask) if prior_own_pass else prior[0]
        fm_prior = self.head.loss(actions, prior.h_q.detach(), state=state)  # sg(H_Q^prior): head
        llr = self.llr(prior, post).mean()
        lam, beta = self.cfg.lam, self.cfg.beta
        total = (1 - lam) * fm_acting + lam * fm_prior - beta * llr
        nll_prior = -mean_token(prior.instr_logp, instr_mask).mean().detach()
        return dict(total=total, fm_post=fm_acting.detach(), fm_prior=fm_prior.detach(),
                    llr=llr.detach(), nll_post=nll_acting.detach(), nll_prior=nll_prior, **extra)

    def llr(self, prior: BranchOutput, post: BranchOutput) -> torch.Tensor:
        """Eq. 7 per sample, (B,):
        mean-token log p(l | v, H_Q^prior) - sg(mean-token log p(l | v))."""
        mask = prior.instr_mask
        lp_post = post.instr_logp.detach()
        if self.cfg.hard_token_k:
            # keep, per sample, the k real tokens that the posterior finds hardest to predict from v
            hardness = (-lp_post).masked_fill(~mask, -float("inf"))
            k = min(self.cfg.hard_token_k, mask.shape[1])
            top = hardness.topk(k, dim=1).indices                               # (B, k)
            mask = torch.zeros_like(mask).scatter(1, top, True) & mask
        llr = mean_token(prior.instr_logp, mask) - mean_token(lp_post, mask)    # (B,)
        if self.cfg.shortcut_gate:
            nll_post = -mean_token(lp_post, post.instr_mask)                    # (B,)
            if self.training:
                m, batch_mean = self.cfg.gate_momentum, nll_post.mean()
                ema = self.gate_nll_ema
                self.gate_nll_ema.copy_(batch_mean if torch.isnan(ema) else
                                        m * ema + (1 - m) * batch_mean)
            tau = self.cfg.gate_ratio * self.gate_nll_ema
            llr = llr * torch.sigmoid((tau - nll_post) / self.cfg.gate_temp)
        return llr

    # -- the branches and the head's condition --

    @property
    def head_dtype(self) -> torch.dtype:
        return next(self.head.parameters()).dtype

    @property
    def acting_order(self) -> str:
        """The branch that serves pi(a | v, l): posterior with queries, plain [v, l] without."""
        return "posterior" if self.cfg.uses_queries else "plain"

    def branch(self, v, instr_ids, instr_mask, order, score=True) -> BranchOutput:
        """One pass of the backbone over the sequence of `order`, with this policy's queries."""
        q = self.queries() if order != "plain" else None
        return self.backbone.forward_branch(v, instr_ids, instr_mask, q, order, score=score)

    def branches(self, v, instr_ids, instr_mask, orders, score=True) -> tuple[BranchOutput, ...]:
        """The branches of `orders` on one batch: over the backbone's shared vision prefix, or with
        cfg.shared_prefix False each in full (Backbone's reference path, whatever the backbone)."""
        if len(orders) == 1:
            return (self.branch(v, instr_ids, instr_mask, orders[0], score),)
        run = self.backbone.forward_branches if self.cfg.shared_prefix else \
            lambda *a, **kw: Backbone.forward_branches(self.backbone, *a, **kw)
        return run(v, instr_ids, instr_mask, self.queries(), tuple(orders), score=score)

    def _condition_from(self, out: BranchOutput) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The head's condition C and its mask, read from the acting branch of this mode."""
        if self.cfg.mode == "baseline":
            return out.hidden, out.valid          # (B, S, D): every token of [v, l]
        if self.cfg.mode == "vision_only":
            # NOTE: the states of v from the [v, l] pass: the same pass yields the NLL of l given v
            # (the collapse meter)
            return out.vision, None               # (B, N_v, D)
        return out.h_q, None                      # (B, K, D): H_Q^post

    def condition(self, v, instr_ids, instr_mask) -> tuple[torch.Tensor, torch.Tensor | None]:
        """C (B, K', D) and its mask for pi(a | v, l): one pass of the acting branch (unscored)."""
        return self._condition_from(self.branch(v, instr_ids, instr_mask, self.acting_order, False))

    # -- options: the LLR's reach, the null instruction, the counterfactual contrast --

    def prior_for_llr(self, v, instr_ids, instr_mask) -> BranchOutput:
        """The prior branch for llr_reaches 'queries_and_head' (NOTE: beyond the paper). Every
        backbone parameter enters as a constant except the LM head's, so -beta LLR's gradient
        reaches the queries (an input, through the frozen blocks) and the LM head, and no shared
        block. "The LM head" is the module `backbone.lm_head`; where it is tied to the word
        embeddings (the stand-in VLM), the shared matrix gets the gradient of its output role
        only, not that of embedding the words of [v, Q, l]."""
        lm_head = getattr(self.backbone, "lm_head", None)
        if not isinstance(lm_head, nn.Module):
            raise ValueError(f"llr_reaches 'queries_and_head' needs a backbone with an `lm_head` "
                             f"module; {type(self.backbone).__name__} has none")
        heads = {f"{name}.{p}".lstrip(".")
                 for name, m in self.backbone.named_modules(remove_duplicate=False)
                 if m is lm_head for p, _ in m.named_parameters()}
        params = {f"backbone.{n}": p if n in heads else p.detach()
                  for n, p in self.backbone.named_parameters(remove_duplicate=False)}
        return torch.func.functional_call(_PriorBranch(self.backbone), params,
                                          (v, instr_ids, instr_mask, self.queries()),
                                          tie_weights=False, strict=False)

    def null_condition(self, v, instr_ids, instr_mask) -> tuple[torch.Tensor, torch.Tensor]:
        """C and its mask for the learned null instruction (p_null, NOTE: beyond the paper): the
        sequence [v, pads, n], the words' slots all pads (masked), n the learned token;
        (B, N_v + L + 1, D)."""
        out = self.backbone.forward_branch(v, instr_ids, torch.zeros_like(instr_mask), self.null(),
                                           "posterior", score=False)
        return out.hidden, out.valid

    def contrast(self, v, actions, state, cond, cond_mask, other_ids) -> torch.Tensor:
        """The counterfactual contrast at the action level (cf_weight, NOTE: beyond the paper): the
        demonstrated chunk a scored by the head's FM loss under the true words (cond) and under
        each of the M other instructions of its scene (other_ids (B, M, L), pads PAD_ID), one
        (eps, t) per sample shared by all M + 1; the cross-entropy of the true words over
        softmax_i(-FM_i / tau), through the acting branch."""
        B, M, L = other_ids.shape
        rep = lambda x: None if x is None else x.repeat_interleave(M + 1, dim=0)  # noqa: E731
        alt, alt_mask = self.condition(v.repeat_interleave(M, dim=0), other_ids.flatten(0, 1),
                                       other_ids.flatten(0, 1) != PAD_ID)         # (B * M, S', D)
        both = lambda c, a: torch.cat([c[:, None], a.view(B, M, *a.shape[1:])], 1)  # noqa: E731
        conds = both(cond, alt).flatten(0, 1)                                 # (B (M + 1), S', D)
        masks = None if cond_mask is None else both(cond_mask, alt_mask).flatten(0, 1)
        eps = torch.randn(actions.shape, device=actions.device, dtype=actions.dtype)
        t = sample_time(B, device=actions.device, dtype=actions.dtype)
        x_t = (1 - t)[:, None, None] * eps + t[:, None, None] * actions           # (B, T, A)
        vel = self.head.velocity(rep(x_t), rep(t), conds, masks, rep(state))
        fm = ((vel - rep(actions - eps)) ** 2).mean((1, 2)).view(B, M + 1)        # (B, M + 1)
        true_words = torch.zeros(B, dtype=torch.long, device=fm.device)
        return F.cross_entropy(-fm / self.cfg.cf_tau, true_words)

    # -- acting --

    @torch.no_grad()
    def act(self, v, instr_ids, instr_mask, state=None, steps: int = 4, generator=None,
            guidance: float | None = None) -> torch.Tensor:
        """Sample an action chunk (B, T, A) from the acting branch (one backbone pass, l not
        scored).

        The actions come unclipped, as the head's ODE leaves them; toy_env.PushEnv clips each to
        [-1, 1] when it executes it (a real robot needs its own limits).

        guidance, the weight w (langforce only), also runs the prior branch and samples with vel =
        vel(H_Q^prior) + w (vel(H_Q^post) - vel(H_Q^prior)); w = 1 is plain posterior sampling. With
        p_null (NOTE: beyond the paper) the negative is the learned null instruction: vel = vel_null
        + w (vel_l - vel_null). (RunConfig.guidance, a stored bool, says whether a run also
        evaluates guided acting; this is the weight.)
        """
        state, _ = check_inputs(instr_ids, instr_mask, state, dtype=self.head_dtype)
        if guidance is None or self.cfg.p_null:
            cond, cond_mask = self.condition(v, instr_ids, instr_mask)
            null, null_mask = (None, None) if guidance is None else \
                self.null_condition(v, instr_ids, instr_mask)
            return self.head.sample(cond, cond_mask=cond_mask, state=state, steps=steps,
                                    generator=generator, cond_neg=null, cond_neg_mask=null_mask,
                                    guidance=1.0 if guidance is None else guidance)
        if self.cfg.mode != "langforce":
            raise ValueError(f"guidance needs the prior branch of mode 'langforce' or the null "
                             f"instruction of p_null > 0, not mode {self.cfg.mode!r}")
        post, prior = self.branches(v, instr_ids, instr_mask, ("posterior", "prior"), score=False)
        return self.head.sample(post.h_q, state=state, steps=steps, generator=generator,
                                cond_neg=prior.h_q, guidance=guidance)


class _PriorBranch(nn.Module):
    """The backbone's prior branch as a module's forward, so that torch.func.functional_call can run
    it with parameters of our choosing (LangForcePolicy.prior_for_llr)."""

    def __init__(self, backbone: Backbone):
        super().__init__()
        self.backbone = backbone

    def forward(self, v, instr_ids, instr_mask, queries) -> BranchOutput:
        return self.backbone.forward_branch(v, instr_ids, instr_mask, queries, "prior")
