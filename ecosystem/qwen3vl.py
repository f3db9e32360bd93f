"""Qwen3-VL as the LangForce backbone: an adapter over Hugging Face transformers
(paper Sec. 3.2-3.3, Eq. 5-7).

`Qwen3VLBackbone` implements langforce.Backbone on `transformers.Qwen3VLForConditionalGeneration`,
so the same LangForcePolicy trains on a real VLM. One branch is one pass of the model over

    prior      [vb, Q, l, pad..]   (Eq. 5)    vb = <vision_start> <image_pad> x N_v <vision_end>
    posterior  [vb, l, pad.., Q]   (Eq. 6)
    plain      [vb, l, pad..]                 (the QwenGR00T baseline)

and returns H_Q from the last layer and log p(l_j | what precedes l_j) under the full LM softmax
(Eq. 7). `forward_branches` runs the vision tower and the decoder over vb once for both branches
(transformers' key-value cache) and the two suffixes [Q, l] and [l, Q] side by side against it.

Conventions
- Images (B, 3, H, W) in [0, 1] (optionally resized first, `AdapterConfig.resize_to`, bicubic as
  Qwen's processor) are patchified here in torch (no processor, no torchvision): normalised as
  Qwen3-VL's image processor does, (x - 0.5) / 0.5 per channel, the frame duplicated to fill the
  temporal patch of 2, patches flattened merge window by merge window (each m x m window of patches
  is m^2 consecutive rows, windows row-major), each row in (channel, time, y, x) order. H and W must
  be multiples of patch x merge (Qwen3-VL-4B: 16 x 2 = 32); there are
  N_v = (H / patch)(W / patch) / merge^2 vision tokens.
- Instructions arrive right-padded in the project's small vocabulary. `AdapterConfig.token_ids` maps
  each project id to one backbone token id (id 0, the project's pad, to the backbone's pad). The
  pads stay inside the instruction slot, masked out by `attention_mask` (get_rope_index skips them
  too, so every real token gets the positions and the hidden state that Hugging Face's left-padded
  layout gives it; tested). NOTE: not left padding, because then vb would start at a different slot
  in each row, and the rows would share no prefix that one cache could hold. instr_logp is 0 on
  pads.
- The queries Q are owned by the policy and written into `inputs_embeds` (their input ids are
  placeholder pads); the M-RoPE position ids come from the model's own `get_rope_index` and are
  passed explicitly, because with `inputs_embeds` alone the model silently falls back to 1-D
  positions (no 2-D image grid).
- The inputs are checked once per pass, before the vision tower (`check_inputs`): images holding
  NaN or inf raise naming the samples (langforce.check_vision), and the images are encoded once for
  all the branches of a pass.
- The LM head runs only at the positions that predict a real instruction token, in float32 (weights
  and logits, also when the model runs in bf16 on a GPU), and not at all in an unscored pass
  (acting). Outputs are returned in float32.
- `tiny_random` builds a ~0.19M-parameter Qwen3-VL from a config (no network, no files) for tests
  and CI; `from_pretrained` loads a hub id (e.g. "Qwen/Qwen3-VL-4B-Instruct", needs internet once)
  or a directory written by `save_pretrained` (the HF model, the adapter config and, optionally, the
  policy's queries).

NOTE (deviations):
- No chat template and no system prompt: the instruction directly follows the vision block, as in
  the stand-in VLM. A word is scored as one backbone token encoded with a leading space; a word that
  the real tokenizer splits into several tokens raises ValueError naming it (choose single-token
  words).
- The paper adds K tokens to the vocabulary; here Q is a separate parameter written into the
  embeddings (tests/test_qwen3vl.py checks that both routes give the same hidden states).
"""

import json
import os
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

from langforce import Backbone, BranchOutput, check_vision
from queries import ORDERS, LatentActionQueries, check_instruction

IMAGE_MEAN, IMAGE_STD = 0.5, 0.5         # Qwen3-VL's image processor: the same for all 3 channels
ADAPTER_FILE = "langforce_adapter.json"   # AdapterConfig, beside the HF model files
QUERIES_FILE = "latent_action_queries.safetensors"
# tiny_random's vocabulary: the special ids, and the words from id 8 on
TINY_SPECIAL = dict(pad=0, vision_start=1, vision_end=2, image=3, video=4)
TINY_WORD_OFFSET = 8


@dataclass
class AdapterConfig:
    """How the project's words map to the backbone's tokens and what size the images are resized to
    (both saved beside the model by save_pretrained, so a reloaded backbone sees the same tokens
    and the same N_v), and the adapter's runtime option (not saved)."""
    words: list[str]       # the project's vocabulary; words[0] is its pad
    token_ids: list[int]   # backbone token id of each project id (token_ids[0] = pad_id)
    pad_id: int            # backbone id of the pads and of the query placeholders (never attended /
    #                        replaced)
    max_instr_len: int = 32  # L, the longest instruction accepted (runtime option, not saved)
    resize_to: int | None = None  # resize images to resize_to x resize_to (bicubic) first; None: as
    #                               given

    def __post_init__(self):
        if len(self.token_ids) != len(self.words) or not self.words:
            raise ValueError(f"{len(self.words)} words but {len(self.token_ids)} token ids")
        if self.max_instr_len < 1:
            raise ValueError(f"max_instr_len must be >= 1, got {self.max_instr_len}")
        if self.resize_to is not None and self.resize_to < 1:
            raise ValueError(f"resize_to must be None or >= 1, got {self.resize_to}")

    def saved(self) -> dict:
        return dict(words=self.words, token_ids=self.token_ids, pad_id=self.pad_id,
                    resize_to=self.resize_to)


@dataclass
class Sequence:
    """One branch's inputs to the decoder and where its tokens sit (Qwen3VLBackbone.sequence)."""
    embeds: torch.Tensor       # (B, S, D) input embeddings, Q written in, the image placeholders
    #                            not yet encoded
    valid: torch.Tensor        # (B, S) bool, False on pads
    positions: torch.Tensor    # (3, B, S) M-RoPE position ids (temporal, height, width)
    pixels: torch.Tensor       # pixel_values for the vision tower
    grid: torch.Tensor         # (B, 3) image_grid_thw
    prefix: int                # P = N_v + 2, the length of the vision block that opens every row
    vision_pos: torch.Tensor   # (N_v,) slots of the image tokens
    query_pos: torch.Tensor    # (K,) slots of Q
    real: tuple                # (b, j) of every real instruction token
    instr_pos: torch.Tensor    # (N_real,) its slot in the sequence
    targets: torch.Tensor      # (N_real,) its backbone token id


# -----------------------------------------------------------------------------
# helpers

def tiny_config(vocab_size: int = 256, image_size: int = 32) -> Qwen3VLConfig:
    """A ~0.19M-parameter Qwen3-VL (2+2 layers, width 64) whose vision position table is the patch
    grid."""
    patch, merge = 8, 2
    if image_size < 1 or image_size % (patch * merge):
        raise ValueError(f"image_size {image_size} is not a positive multiple of patch x merge = "
                         f"{patch * merge}")
    text = dict(vocab_size=vocab_size, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                num_attention_heads=4, num_key_value_heads=2, head_dim=16,
                max_position_embeddings=512,
                rope_parameters=dict(rope_type="default", rope_theta=10000.0,
                                     mrope_section=[4, 2, 2],  # sum(mrope_section) = head_dim / 2
                                     mrope_interleaved=True))
    vision = dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, patch_size=patch,
                  spatial_merge_size=merge, temporal_patch_size=2, out_hidden_size=64,
                  num_position_embeddings=(image_size // patch) ** 2, deepstack_visual_indexes=[0])
    ids = {f"{k}_token_id": TINY_SPECIAL[k]
           for k in ("image", "video", "vision_start", "vision_end")}
    return Qwen3VLConfig(text_config=text, vision_config=vision, **ids)


def patchify(images: torch.Tensor, patch: int, merge: int,
             temporal: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 3, H, W) in [0, 1] -> pixel_values (B * H/p * W/p, 3 * temporal * p^2) and image_grid_thw
    (B, 3)."""
    B, C, H, W = images.shape
    gh, gw = H // patch, W // patch
    x = (images - IMAGE_MEAN) / IMAGE_STD
    x = x.reshape(B, C, gh // merge, merge, patch, gw // merge, merge, patch)
    # (B, gh/m, gw/m, m, m, C, p, p): window, patch in window, pixels
    x = x.permute(0, 2, 5, 3, 6, 1, 4, 7)
    x = x.unsqueeze(6).expand(-1, -1, -1, -1, -1, -1, temporal, -1, -1)  # one frame twice: C T p p
    grid = torch.tensor([[1, gh, gw]], device=images.device).repeat(B, 1)
    return x.reshape(B * gh * gw, C * temporal * patch * patch), grid


def token_ids_from_tokenizer(tokenizer, words: list[str]) -> list[int]:
    """One backbone id per project word, each encoded with a leading space; words[0] (the pad) ->
    the pad id."""
    pad_id = tokenizer.pad_token_id
    pad_id = tokenizer.eos_token_id if pad_id is None else pad_id
    ids = [pad_id]
    for w in words[1:]:
        pieces = tokenizer.encode(" " + w, add_special_tokens=False)
        if len(pieces) != 1:
            raise ValueError(f"word {w!r} is {len(pieces)} backbone tokens {pieces}, not one: "
                             f"use a single-token word")
        ids.append(pieces[0])
    if len(set(ids)) != len(ids):
        raise ValueError(f"two words share a backbone token: {dict(zip(words, ids))}")
    return ids


# -----------------------------------------------------------------------------
# the adapter

class Qwen3VLBackbone(Backbone):
    """langforce.Backbone on Hugging Face's Qwen3VLForConditionalGeneration (conventions in the
    module docstring). Build it with `tiny_random` (random weights, no files: tests and CI) or
    `from_pretrained` (a hub id, or a folder written by `save_pretrained`)."""

    def __init__(self, model: Qwen3VLForConditionalGeneration, cfg: AdapterConfig):
        super().__init__()
        self.model, self.cfg = model, cfg
        self.d_model = model.config.text_config.hidden_size
        vocab = model.config.text_config.vocab_size
        # found by value inside the model
        reserved = (model.config.image_token_id, model.config.video_token_id)
        bad = [t for t in cfg.token_ids + [cfg.pad_id] if not 0 <= t < vocab or t in reserved]
        if bad:
            raise ValueError(f"backbone token id {bad[0]} is outside the vocabulary [0, {vocab}) "
                             f"or an image/video placeholder {reserved}")
        vc = model.config.vision_config
        if cfg.resize_to is not None and cfg.resize_to % (vc.patch_size * vc.spatial_merge_size):
            raise ValueError(f"resize_to {cfg.resize_to} is not a multiple of patch x merge = "
                             f"{vc.patch_size * vc.spatial_merge_size}")
        # config, not weights: saved in ADAPTER_FILE, hence not in the state dict
        self.register_buffer("token_map", torch.tensor(cfg.token_ids), persistent=False)

    @property
    def lm_head(self) -> torch.nn.Module:
        return self.model.lm_head

    @classmethod
    def tiny_random(cls, words: list[str], image_size: int = 32, seed: int = 0,
                    max_instr_len: int = 32):
        """A randomly initialised tiny Qwen3-VL; word i > 0 is token TINY_WORD_OFFSET + i of its
        vocabulary."""
        config = tiny_config(max(256, TINY_WORD_OFFSET + len(words)), image_size)
        with torch.random.fork_rng(devices=[]):  # seeded, without touching the caller's RNG
            torch.manual_seed(seed)
            model = Qwen3VLForConditionalGeneration(config)
        ids = [TINY_SPECIAL["pad"]] + [TINY_WORD_OFFSET + i for i in range(1, len(words))]
        return cls(model, AdapterConfig(list(words), ids, TINY_SPECIAL["pad"], max_instr_len))

    @classmethod
    def from_pretrained(cls, model_id_or_dir: str, words: list[str], max_instr_len: int = 32,
                        resize_to: int | None = None, **hf_kwargs):
        """A hub id (the map built from its tokenizer) or a save_pretrained directory (the saved map
        and resize_to; a resize_to given here must equal the saved one, None takes it).

        hf_kwargs go to Qwen3VLForConditionalGeneration.from_pretrained (e.g.
        dtype=torch.bfloat16)."""
        try:
            model = Qwen3VLForConditionalGeneration.from_pretrained(model_id_or_dir, **hf_kwargs)
        except OSError as e:  # transformers' message runs over many lines; its first says what
            said = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            offline = os.environ.get("HF_HUB_OFFLINE", "0") not in ("", "0") or \
                "couldn't connect" in said
            todo = ("A hub id needs the internet once, to download it into the cache "
                    "(HF_HUB_OFFLINE=1 then reads it from there); or give a local folder written "
                    "by save_pretrained" if offline else
                    "Give a hub id ('org/name') or a folder written by save_pretrained")
            raise ValueError(f"model_id {model_id_or_dir!r} cannot be loaded: {said} "
                             f"{todo}") from None
        saved = os.path.join(str(model_id_or_dir), ADAPTER_FILE)
        if os.path.isfile(saved):
            with open(saved) as f:
                stored = json.load(f)
            stored.setdefault("resize_to", None)  # folders saved before resize_to was
            if resize_to is not None and resize_to != stored["resize_to"]:
                raise ValueError(f"{model_id_or_dir} was saved with resize_to "
                                 f"{stored['resize_to']}, not {resize_to}: its policy was trained "
                                 f"on that many vision tokens (pass None to take it)")
            cfg = AdapterConfig(**stored, max_instr_len=max_instr_len)
            if cfg.words != list(words):
                raise ValueError(f"{model_id_or_dir} was saved with the words {cfg.words}, not "
                                 f"{list(words)}")
            return cls(model, cfg)
        from transformers import AutoTokenizer
        ids = token_ids_from_tokenizer(AutoTokenizer.from_pretrained(model_id_or_dir), words)
        return cls(model, AdapterConfig(list(words), ids, ids[0], max_instr_len, resize_to))

    def save_pretrained(self, directory: str, queries: LatentActionQueries | None = None) -> None:
        """The HF model, the adapter config and (if given) the policy's queries, in `directory`."""
        self.model.save_pretrained(directory)
        with open(os.path.join(directory, ADAPTER_FILE), "w") as f:
            json.dump(self.cfg.saved(), f, indent=1)
        if queries is not None:
            save_file({k: v.detach().cpu().contiguous() for k, v in queries.state_dict().items()},
                      os.path.join(directory, QUERIES_FILE))

    @staticmethod
    def load_queries(directory: str, queries: LatentActionQueries) -> None:
        """Copy the queries saved by save_pretrained(directory, queries=...) into `queries`, in
        place."""
        path = os.path.join(directory, QUERIES_FILE)
        if not os.path.isfile(path):
            raise ValueError(f"no saved queries in {directory!r} (expected {QUERIES_FILE})")
        state = load_file(path)
        if state["embedding"].shape != queries.embedding.shape:
            raise ValueError(f"saved queries have shape {tuple(state['embedding'].shape)}, "
                             f"the policy's {tuple(queries.embedding.shape)}")
        queries.load_state_dict(state)

    def check_inputs(self, images, instr_ids, instr_mask, queries, orders) -> None:
        """Refuse (ValueError naming the value), once per pass, what the adapter cannot read: images
        not (B, 3, H, W) floats, empty or not finite (check_vision), or with a side that is not a
        multiple of patch x merge; l not a right-padded batch of B rows in the project's vocabulary
        (queries.check_instruction), longer than max_instr_len; an unknown order; queries where the
        order has none, or missing, or not of the backbone's width."""
        vc = self.model.config.vision_config
        p, m = vc.patch_size, vc.spatial_merge_size
        if images.dim() != 4 or images.shape[1] != 3 or not images.is_floating_point():
            raise ValueError(f"images must be a float tensor of shape (B, 3, H, W), got shape "
                             f"{tuple(images.shape)} dtype {images.dtype}")
        check_vision(images)
        for side in images.shape[2:] if self.cfg.resize_to is None else ():  # resize_to is checked
            if side % (p * m):
                raise ValueError(f"image side {side} is not a multiple of patch x merge = "
                                 f"{p} x {m} = {p * m}")
        check_instruction(instr_ids, instr_mask, len(self.cfg.words))
        B, L = instr_ids.shape
        if L > self.cfg.max_instr_len:
            raise ValueError(f"instruction length {L} exceeds max_instr_len "
                             f"{self.cfg.max_instr_len}")
        if images.shape[0] != B:
            raise ValueError(f"batch of {images.shape[0]} images but {B} instructions")
        for order in orders:
            if order not in ORDERS:
                raise ValueError(f"order must be one of {ORDERS}, got {order!r}")
            if (order == "plain") != (queries is None):
                raise ValueError(f"order {order!r} needs queries "
                                 f"{'None' if order == 'plain' else 'of shape (K, D)'}")
        if queries is not None and queries.shape[-1] != self.d_model:
            raise ValueError(f"queries have width {queries.shape[-1]}, the backbone {self.d_model}")

    def encode_images(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, int]:
        """(B, 3, H, W) in [0, 1] -> pixel_values, image_grid_thw and N_v, the vision tokens per
        image."""
        vc = self.model.config.vision_config
        p, m = vc.patch_size, vc.spatial_merge_size
        if self.cfg.resize_to is not None:  # bicubic, as Qwen's image processor resizes
            size = (self.cfg.resize_to, self.cfg.resize_to)
            images = F.interpolate(images, size=size, mode="bicubic", antialias=True).clamp(0, 1)
        pixels, grid = patchify(images, p, m, vc.temporal_patch_size)
        return pixels, grid, (images.shape[2] // p) * (images.shape[3] // p) // (m * m)

    def sequence(self, instr_ids, instr_mask, queries, order, vision) -> Sequence:
        """One branch's row layout, input embeddings and M-RoPE positions (the vision block not yet
        encoded), from the checked inputs and `vision`, what encode_images returns."""
        pixels, grid, N_v = vision
        B, L = instr_ids.shape
        K, D = (0, self.d_model) if queries is None else queries.shape
        dev, mcfg = instr_ids.device, self.model.config
        ar = lambda n: torch.arange(n, device=dev)  # noqa: E731

        # [vb, Q, l, pad..] (prior) or [vb, l, pad.., Q] (posterior, plain without Q): the same
        # slots in every row
        P = N_v + 2                                           # the vision block vb: the prefix
        S = P + L + K
        vision_pos = 1 + ar(N_v)
        query_pos = P + ar(K) if order == "prior" else P + L + ar(K)
        instr_first = P + K if order == "prior" else P
        b, j = instr_mask.nonzero(as_tuple=True)              # every real token, in (b, j) order
        instr_pos = instr_first + j                           # its position in the sequence

        ids = torch.full((B, S), self.cfg.pad_id, device=dev)
        ids[:, 0], ids[:, P - 1] = mcfg.vision_start_token_id, mcfg.vision_end_token_id
        ids[:, vision_pos] = mcfg.image_token_id
        targets = self.token_map[instr_ids[b, j]]             # backbone ids of the real tokens
        ids[b, instr_pos] = targets
        valid = torch.ones(B, S, dtype=torch.bool, device=dev)
        valid[:, instr_first + ar(L)] = instr_mask            # False on the pads
        mm_types = torch.zeros(B, S, dtype=torch.int, device=dev)
        mm_types[:, vision_pos] = 1                           # 1 = image, 0 = text (Q as text)
        position_ids, _ = self.model.model.get_rope_index(ids, mm_types, image_grid_thw=grid,
                                                          attention_mask=valid.long())  # (3, B, S)
        embeds = self.model.get_input_embeddings()(ids)       # (B, S, D)
        if K:
            embeds = torch.cat([embeds[:, :query_pos[0]], queries.to(embeds.dtype).expand(B, K, D),
                                embeds[:, query_pos[-1] + 1:]], dim=1)
        return Sequence(embeds, valid, position_ids, pixels, grid, P, vision_pos, query_pos, (b, j),
                        instr_pos, targets)

    def output(self, hidden: torch.Tensor, seq: Sequence, instr_mask: torch.Tensor,
               score: bool) -> BranchOutput:
        """What the method reads from the last layer's hidden states (B, S, D); the LM head runs
        only if l is to be scored."""
        instr_logp = None
        if score:
            b, j = seq.real
            # NOTE: the LM head runs in float32 at the positions that predict a real instruction
            # token (the token before predicts it), also inside the caller's bf16 autocast: in bf16
            # its logits cost up to ~0.02 nats per token of the logged LLR.
            with torch.autocast(hidden.device.type, enabled=False):
                h = hidden[b, seq.instr_pos - 1].float()
                logits = F.linear(h, self.model.lm_head.weight.float())  # (N_real, V)
                logp = F.log_softmax(logits, dim=-1).gather(1, seq.targets[:, None]).squeeze(1)
            instr_logp = torch.zeros(instr_mask.shape, device=hidden.device).index_put((b, j), logp)
            # instr_logp: (B, L), 0 on pads
        hidden = hidden.float()
        return BranchOutput(hidden=hidden, valid=seq.valid, vision=hidden[:, seq.vision_pos],
                            h_q=hidden[:, seq.query_pos] if len(seq.query_pos) else None,
                            instr_logp=instr_logp, instr_mask=instr_mask)

    def forward_branch(self, v, instr_ids, instr_mask, queries, order, score=True) -> BranchOutput:
        self.check_inputs(v, instr_ids, instr_mask, queries, (order,))
        seq = self.sequence(instr_ids, instr_mask, queries, order, self.encode_images(v))
        hidden = self.model.model(inputs_embeds=seq.embeds, attention_mask=seq.valid.long(),
                                  position_ids=seq.positions, pixel_values=seq.pixels,
                                  image_grid_thw=seq.grid).last_hidden_state  # (B, S, D)
        return self.output(hidden, seq, instr_mask, score)

    def forward_branches(self, v, instr_ids, instr_mask, queries, orders,
                         score=True) -> tuple[BranchOutput, ...]:
        """The branches of `orders` over one pass of the vision block (Backbone.forward_branches
        says why that is exact): the vision tower and the decoder run over vb once, with
        transformers' key-value cache; the suffixes of all branches run side by side in one batch
        of n x B rows (row b of branch i at b n + i), each attending to the cached keys and values
        of its image and, causally, to itself."""
        n = len(orders)
        # 'plain' has no queries: no common suffix length. NOTE: under gradient checkpointing
        # transformers' decoder layers drop the cache (a recomputed layer would write it twice), so
        # there both branches run in full.
        plain = {o == "plain" for o in orders}
        if len(plain) > 1 or (self.model.is_activation_checkpointing and self.training):
            return super().forward_branches(v, instr_ids, instr_mask, queries, orders, score=score)
        queries = None if plain == {True} else queries
        self.check_inputs(v, instr_ids, instr_mask, queries, orders)
        vision = self.encode_images(v)                        # once for every branch
        seqs = [self.sequence(instr_ids, instr_mask, queries, o, vision) for o in orders]
        first, P = seqs[0], seqs[0].prefix
        prefix = self.model.model(inputs_embeds=first.embeds[:, :P],
                                  attention_mask=first.valid[:, :P].long(),
                                  position_ids=first.positions[..., :P], pixel_values=first.pixels,
                                  image_grid_thw=first.grid, use_cache=True)
        cache = prefix.past_key_values
        cache.batch_repeat_interleave(n)                      # (n B) rows of keys and values
        side_by_side = lambda xs, dim: torch.stack(xs, dim=dim + 1).flatten(dim, dim + 1)  # noqa
        suffix = self.model.model(
            inputs_embeds=side_by_side([seq.embeds[:, P:] for seq in seqs], 0),    # (n B, S - P, D)
            attention_mask=side_by_side([seq.valid for seq in seqs], 0).long(),    # (n B, S)
            position_ids=side_by_side([seq.positions[..., P:] for seq in seqs], 1),  # (3, n B, S-P)
            past_key_values=cache).last_hidden_state                              # (n B, S - P, D)
        suffix = suffix.unflatten(0, (-1, n))                 # (B, n, S - P, D)
        return tuple(self.output(torch.cat([prefix.last_hidden_state, suffix[:, i]], dim=1), seq,
                                 instr_mask, score) for i, seq in enumerate(seqs))


if __name__ == "__main__":
    # Train LangForce through the adapter on one random batch of 8 and print every loss term and the
    # step time.
    import time

    from dit import DiTConfig
    from langforce import LangForceConfig, LangForcePolicy

    torch.set_num_threads(1)
    torch.manual_seed(0)
    words = ["<pad>", "push", "the", "red", "blue", "green", "block", "to", "left", "right", "goal"]
    backbone = Qwen3VLBackbone.tiny_random(words, image_size=32)
    policy = LangForcePolicy(backbone, LangForceConfig(), DiTConfig(cond_dim=backbone.d_model))
    B, L = 8, 6
    images = torch.rand(B, 3, 32, 32)
    mask = torch.arange(L)[None] < torch.randint(2, L + 1, (B,))[:, None]
    ids = torch.randint(1, len(words), (B, L)).masked_fill(~mask, 0)
    actions = torch.rand(B, 8, 2) * 2 - 1
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
    print(f"backbone {sum(p.numel() for p in backbone.parameters()) / 1e3:.1f}k params, "
          f"policy {sum(p.numel() for p in policy.parameters()) / 1e3:.1f}k")
    times = []
    for step in range(41):
        t0 = time.perf_counter()
        terms = policy.loss(images, ids, mask, actions)
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        times.append(time.perf_counter() - t0)
        if step % 10 == 0:
            print(f"step {step:2d} " + " ".join(f"{k} {v.item():7.4f}" for k, v in terms.items()))
    print(f"one LangForce step (batch {B}, {torch.get_num_threads()} thread): "
          f"{1e3 * sorted(times[1:])[len(times) // 2]:.1f} ms (median)")
