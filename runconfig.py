"""Every setting of a run, each declared once: `EvalConfig` (the world and the evaluation) and
`RunConfig`.

`RunConfig` is one run: the world (toy_env.EnvConfig's fields) and the evaluation (EvalConfig's) by
inheritance; the method, the stand-in VLM and the action head as fields named after those of
langforce.LangForceConfig, tiny_vlm.VLMConfig and dit.DiTConfig (`head_` before the head's), taking
their defaults from there (MIRRORED); and the training budget. `method_config`, `vlm_config` and
`head_config` build those configs from a RunConfig, deriving what the world and the backbone fix
(vocabulary, object rows, action size, condition width). machinery/flags.py makes every field a
flag.

A stored run (metrics.json, checkpoint.pt) holds `saved()`: the fields of STORED_ALWAYS always, and
every other field only where it differs from its default, so a run at the defaults writes the same
bytes as the runs stored before that field existed.
"""
import dataclasses
import math
import os
import warnings
from dataclasses import dataclass
from typing import Annotated

import torch

import toy_data
import toy_env
import toy_scene
from dit import DiTConfig
from langforce import MODES, LangForceConfig
from tiny_vlm import VLMConfig

QWEN3VL_PATCH_MERGE = 32  # an image side Qwen3-VL takes is a multiple of patch 16 x merge 2
BACKBONES = ("tiny", "qwen3vl-tiny", "qwen3vl")


# -----------------------------------------------------------------------------
# the evaluation


@dataclass(frozen=True)
class EvalConfig(toy_env.EnvConfig):
    """What the measures need: the world (every field of toy_env.EnvConfig, the training split's),
    what the policy sees of it, the chunk length T and how many of its actions run in closed loop,
    and the evaluation budget. RunConfig extends it with the model and the training budget.
    Validated on construction."""
    # NOTE: the run's chunks are absolute target positions; toy_env.EnvConfig's own default is
    # "delta" steps
    action: Annotated[str, "toy_env action semantics of the chunks: 'target' positions or 'delta' "
                           "steps"] = "target"
    obs: Annotated[str, "what the policy sees of v, one of toy_env.OBS_KINDS: 'objects' or "
                        "'pixels'"] = "objects"
    horizon: Annotated[int, "T, action chunk length"] = 8
    n_action_steps: Annotated[int, "actions executed per chunk in closed loop"] = 4
    eval_episodes: Annotated[int, "episodes (scenes) per evaluation split"] = 100
    guidance: Annotated[bool, "langforce (or p_null > 0): also evaluate guided sampling, "
                              "w in {0, 1, 2, 3}"] = True
    guided_full: Annotated[bool, "guided sampling also on the ID scenes and cf_both's scene rate "
                                 "(the claims study's verdicts read them)"] = False
    cmi_scenes: Annotated[int, "ambiguous scenes for I(l; a | v) (0: skip; each costs ~1 s of "
                               "exact likelihoods)"] = 8
    device: Annotated[str, "torch device ('cuda' for a real Qwen3-VL)"] = "cpu"

    def __post_init__(self):
        super().__post_init__()  # the world's fields
        if self.obs not in toy_env.OBS_KINDS:
            raise ValueError(f"obs must be one of {toy_env.OBS_KINDS}, got {self.obs!r}")
        for name in ("horizon", "n_action_steps", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_action_steps > self.horizon:
            raise ValueError(f"n_action_steps {self.n_action_steps} exceeds the horizon "
                             f"{self.horizon}")

    def env_config(self, split: str = "train") -> "toy_env.EnvConfig":
        """The world of this config, on `split`."""
        world = {f.name: getattr(self, f.name) for f in dataclasses.fields(toy_env.EnvConfig)}
        return toy_env.EnvConfig(**(world | dict(split=split)))


# -----------------------------------------------------------------------------
# the run

@dataclass(frozen=True)
class RunConfig(EvalConfig):
    """One training run: EvalConfig (the world and the evaluation) plus the method, the model and
    the training budget; `name` names its folder. Validated on construction, with every config the
    run builds, so a bad value is refused before anything starts. Fields without a comment mirror
    the field of the same name (after the prefix) in the config of their section, and take its
    default."""
    # the run
    mode: Annotated[str, "one of langforce.MODES (the command line takes "
                         "--methods)"] = LangForceConfig.mode
    seed: Annotated[int, "seeds data order, initialisation, noise (the command line takes "
                         "--seeds)"] = 0
    pretrain: Annotated[bool, "backbone 'tiny' starts pretrained (pretrain.py); a Qwen3-VL arrives "
                              "pretrained"] = True
    pretrain_steps: Annotated[int, "steps of that pretraining (pretrain.PretrainConfig), shared by "
                                   "every method"] = 1000
    pretrain_seed: Annotated[int, "seed of that pretraining's initialisation and batches (-1: the "
                                  "fixed one every run shares)"] = -1
    steps: Annotated[int, "optimizer steps of post-training (closed-loop learning curves: "
                          "README)"] = 1500
    batch_size: Annotated[int, "B (under torchrun: the global batch)"] = 64
    lr: Annotated[float, "peak AdamW learning rate of the queries and the head (linear warm-up, "
                         "cosine decay to 10%)"] = 2e-3
    n_demos: Annotated[int, "expert demonstrations in the training set"] = 1000
    ema: Annotated[float, "largest decay of the evaluated weights' EMA "
                          "(0: none; Diffusion Policy: 0.9999)"] = 0.0
    eval_every: Annotated[int, "closed-loop ID success every this many steps, into the log "
                               "(0: only at the end)"] = 1000
    dataset: Annotated[str, "a LeRobot v3 folder to train on (ecosystem/lerobot_format.py), not "
                            "the expert data (n_demos: unused)"] = ""
    # the method: langforce.LangForceConfig
    n_queries: int = LangForceConfig.n_queries
    lam: float = LangForceConfig.lam
    beta: float = LangForceConfig.beta
    hard_token_k: int = LangForceConfig.hard_token_k
    shortcut_gate: bool = LangForceConfig.shortcut_gate
    gate_ratio: float = LangForceConfig.gate_ratio
    gate_momentum: float = LangForceConfig.gate_momentum
    gate_temp: float = LangForceConfig.gate_temp
    shared_prefix: bool = LangForceConfig.shared_prefix
    llr_reaches: str = LangForceConfig.llr_reaches
    p_null: float = LangForceConfig.p_null
    cf_weight: float = LangForceConfig.cf_weight
    cf_tau: float = LangForceConfig.cf_tau
    aux_lm: float = LangForceConfig.aux_lm
    # the stand-in VLM of backbone 'tiny': tiny_vlm.VLMConfig (image_size is the world's)
    d_model: int = VLMConfig.d_model
    n_layers: int = VLMConfig.n_layers
    n_heads: int = VLMConfig.n_heads
    mlp_ratio: float = VLMConfig.mlp_ratio
    patch_size: int = VLMConfig.patch_size
    zero_init: bool = VLMConfig.zero_init
    # the action head: dit.DiTConfig, each field prefixed head_
    head_width: int = DiTConfig.width
    head_depth: Annotated[int, "DiT blocks, cross- and self-attention alternate "
                               "(NOTE: DiTConfig's default is 4)"] = 2
    head_n_heads: int = DiTConfig.n_heads
    head_mlp_ratio: float = DiTConfig.mlp_ratio
    head_repeats: Annotated[int, "fresh (eps, t) draws per sample in the head's loss "
                                 "(the public code's; DiTConfig: 1)"] = 4
    head_time_scale: float = DiTConfig.time_scale
    # the backbone and the hardware
    backbone: Annotated[str, "one of BACKBONES: tiny_vlm.TinyVLM, a tiny random or a real "
                             "Qwen3-VL"] = "tiny"
    model_id: Annotated[str, "Hugging Face id or local directory for backbone 'qwen3vl'"] = ""
    resize_to: Annotated[int, "backbone 'qwen3vl': resize images to this side first "
                              "(0: keep 32; 4B needs 32k)"] = 0
    backbone_lr: Annotated[float, "peak learning rate of the pretrained backbone, below the fresh "
                                  "queries' and head's (0: lr)"] = 3e-4
    bf16: Annotated[bool, "bf16 autocast over float32 weights (the recipe for a real Qwen3-VL on "
                          "CUDA)"] = False
    fsdp: Annotated[bool, "shard the model over torchrun's ranks with FSDP2 (a Qwen3-VL "
                          "backbone)"] = False

    def __post_init__(self):
        super().__post_init__()  # the world, the evaluation budget and the chunk length
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.backbone not in BACKBONES:
            raise ValueError("backbone must be 'tiny', 'qwen3vl-tiny' or 'qwen3vl', got "
                             f"{self.backbone!r}")
        if self.backbone == "qwen3vl" and not self.model_id:
            raise ValueError("backbone 'qwen3vl' needs --model-id (a Hugging Face id or a local "
                             "directory)")
        if self.backbone != "tiny" and self.obs != "pixels":
            raise ValueError(f"backbone {self.backbone!r} sees images: it needs obs 'pixels', got "
                             f"{self.obs!r}")
        for name in ("steps", "batch_size", "n_demos", "pretrain_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        # that base holds the held-out demonstrations
        if not 0 <= self.seed < toy_data.SEEDS["heldout_demos"]:
            raise ValueError(f"seed must be in [0, {toy_data.SEEDS['heldout_demos']}), got "
                             f"{self.seed}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be finite and > 0, got {self.lr}")
        if not (math.isfinite(self.backbone_lr) and self.backbone_lr >= 0):
            raise ValueError(f"backbone_lr must be finite and >= 0 (0: lr), got {self.backbone_lr}")
        if self.fsdp and self.backbone == "tiny":
            raise ValueError("fsdp shards the decoder layers of a Qwen3-VL backbone; backbone "
                             "'tiny' has none (train it with DDP: torchrun without --fsdp)")
        if self.fsdp and self.ema:
            raise ValueError(f"ema {self.ema} is not kept under fsdp (the EMA would need its own "
                             "shards): use ema 0")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"ema must lie in [0, 1) (0: no EMA), got {self.ema}")
        if self.eval_every < 0:
            raise ValueError(f"eval_every must be >= 0 (0: off), got {self.eval_every}")
        if self.pretrain_seed < -1:
            raise ValueError("pretrain_seed must be -1 (the shared backbone) or >= 0, got "
                             f"{self.pretrain_seed}")
        if self.palette and self.cf_weight:
            raise ValueError(f"cf_weight {self.cf_weight} swaps the words of the world's fixed "
                             f"block names; with palette {self.palette} each scene names its own "
                             "colours: use palette 0")
        if self.dataset and not os.path.isfile(os.path.join(self.dataset, "meta", "info.json")):
            raise ValueError(f"dataset {self.dataset!r} is not a LeRobot v3 folder: it holds no "
                             "meta/info.json")
        self._check_model_source()
        method_config(self)  # every config the run builds, built here: a bad value is refused now
        head_config(self, cond_dim=self.d_model)
        if self.backbone == "tiny":
            vlm_config(self)
        try:
            torch.device(self.device)
        except RuntimeError as e:
            raise ValueError(f"device {self.device!r} is not a torch device: {e}") from e

    def _check_model_source(self):
        """model_id and resize_to mean something for backbone 'qwen3vl' only, and there they must be
        usable."""
        if self.backbone != "qwen3vl":
            for name, off in (("model_id", ""), ("resize_to", 0)):
                if getattr(self, name) != off:
                    raise ValueError(f"{name} applies to backbone 'qwen3vl' only, got "
                                     f"{getattr(self, name)!r} with backbone {self.backbone!r}")
            return
        # a path that exists, or reads as one, is a folder of save_pretrained; 'org/name' may be a
        # hub id
        if self.model_id.startswith(("/", ".")) or os.path.exists(self.model_id):
            if not os.path.isdir(self.model_id):
                what = ("is a file, not" if os.path.exists(self.model_id)
                        else "names no folder: expected")
                raise ValueError(f"model_id {self.model_id!r} {what} a folder written by "
                                 "save_pretrained (a hub id reads 'org/name')")
        if self.resize_to < 0 or self.resize_to % QWEN3VL_PATCH_MERGE:
            raise ValueError(f"resize_to must be a positive multiple of {QWEN3VL_PATCH_MERGE} "
                             "(Qwen3-VL's patch 16 x merge 2), or 0 to keep the images' side, got "
                             f"{self.resize_to}")

    def saved(self) -> dict:
        """The config as metrics.json and checkpoints store it and --resume compares it: every field
        of STORED_ALWAYS, and the others where they differ from their defaults."""
        default = RunConfig()
        return {k: v for k, v in dataclasses.asdict(self).items()
                if k in STORED_ALWAYS or v != getattr(default, k)}

    @property
    def name(self) -> str:
        at_defaults = all(getattr(self, k) == getattr(LangForceConfig, k)
                          for k in ("lam", "beta", "n_queries"))
        extra = "" if at_defaults else f"_lam{self.lam}_beta{self.beta}_K{self.n_queries}"
        return f"{self.mode}{extra}_s{self.seed}"


# the fields every stored config holds, whatever their value; the others are stored where they
# differ from their defaults, so that a stored run names what it changed (the format of every stored
# run so far)
STORED_ALWAYS = frozenset(
    "action backbone backbone_lr batch_size beta cmi_scenes cue_strength d_model device ema "
    "eval_episodes eval_every guidance head_depth head_repeats horizon lam lr mode model_id "
    "n_action_steps n_demos n_layers n_queries obs pretrain regime resize_to "
    "rho seed steps".split())
# the configs a run builds from its fields, and the prefix of their fields in RunConfig
MIRRORED = ((LangForceConfig, ""), (VLMConfig, ""), (DiTConfig, "head_"))


def sub_config(cls, cfg: RunConfig, prefix: str = "", **derived):
    """cls built from cfg's fields prefix + name, except those derived from the world or the
    backbone."""
    return cls(**{f.name: getattr(cfg, prefix + f.name) for f in dataclasses.fields(cls)
                  if f.name not in derived}, **derived)


def vlm_config(cfg: RunConfig) -> VLMConfig:
    """The stand-in VLM of backbone 'tiny': its vision tower sees what cfg.obs names, its vocabulary
    is the world's."""
    return sub_config(VLMConfig, cfg, obs=cfg.obs, n_objects=cfg.n_objects,
                      object_dim=toy_scene.OBJECT_DIM, vocab_size=len(toy_scene.VOCAB),
                      max_instr_len=toy_scene.MAX_INSTR_LEN,
                      max_queries=max(64, cfg.n_queries))


def method_config(cfg: RunConfig) -> LangForceConfig:
    return sub_config(LangForceConfig, cfg)


def head_config(cfg: RunConfig, cond_dim: int) -> DiTConfig:
    """The action head on a backbone of width `cond_dim`: chunks of the world's actions, the agent
    as state."""
    return sub_config(DiTConfig, cfg, "head_", action_dim=toy_env.ACTION_DIM, horizon=cfg.horizon,
                      cond_dim=cond_dim, state_dim=toy_env.AGENT_DIM)


def from_stored(stored: dict, source: str) -> RunConfig:
    """The RunConfig of a stored run (its `saved()` dict, from a checkpoint or metrics.json at
    `source`). A key this RunConfig does not know (written by another version) is dropped, and a
    field of STORED_ALWAYS that is missing takes its default, each with a warning naming the keys; a
    value this version refuses is a ValueError naming the file."""
    known = {f.name for f in dataclasses.fields(RunConfig)}
    unknown, missing = sorted(set(stored) - known), sorted(STORED_ALWAYS - set(stored))
    if unknown:
        warnings.warn(f"{source}: ignoring stored settings this version does not know: "
                      f"{', '.join(unknown)}", stacklevel=2)
    if missing:
        warnings.warn(f"{source}: stored config lacks {', '.join(missing)}: taking the "
                      "defaults", stacklevel=2)
    try:
        return RunConfig(**{k: v for k, v in stored.items() if k in known})
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: its stored config is refused by this version: {e}") from e
