"""train.py: information collapse on the toy world, and an honest measurement of whether the LLR fixes it.

    python train.py                  goal-driven data (deterministic regime, H(l|v) = 0)
    python train.py --ambiguous      ambiguous data (H(l|v) = log #tasks)
    python train.py --rho 0.1        graded: a fraction rho of the scenes is ambiguous
    python train.py --quick          the same path on tiny budgets (CI; --help says what it sets)
    torchrun --nproc_per_node N train.py ...   each run as one policy across N processes (distributed.py)

(The claims study and the cue calibration sit on top of this file: `python claims.py [--calibrate]`.)

Stages: expert data in one regime (toy_env.py); an optional stand-in for VLM pretraining (grounded
captioning of scenes whose cue is unrelated to the words); post-training in one of the four modes of
langforce.py; every measure of evaluate.py (closed loop on fixed scenes with fixed sampling noise, the
open-loop task choice, the instruction NLLs, I(l; a | v), guided sampling). Runs of different seeds and
methods go to parallel one-thread processes. Every loss term is logged separately; the report gives each
measure's mean and 95% interval over seeds, in a table and plots.

`RunConfig` is evaluate.EvalConfig (the world, the chunk length, the evaluation budget) plus the model and
the training budget. Under torchrun `--batch-size` is the global batch, split into equal shares over the
ranks; rank 0 alone writes and evaluates (README, "More than one GPU"). For a real Qwen3-VL the weights stay
float32 (`--bf16` autocasts the compute) and the backbone has its own learning rate (`--backbone-lr`).
"""

import argparse
import copy
import dataclasses
import hashlib
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass

import numpy as np
import torch

import distributed
import toy_env
from dit import DiTConfig
from evaluate import EvalConfig, caption_dataset, closed_loop, evaluate, load_data, policy_fn, rate, to_model_inputs
from langforce import MODES, LangForceConfig, LangForcePolicy
from tiny_vlm import TinyVLM, VLMConfig

QWEN3VL_PATCH_MERGE = 32  # an image side Qwen3-VL takes is a multiple of patch 16 x merge 2
T_95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}


# -----------------------------------------------------------------------------
# config

@dataclass
class RunConfig(EvalConfig):
    """One training run: evaluate.EvalConfig plus the method, the model and the training budget; `name` names
    its folder. Validated on construction, with every config the run builds (toy_env.EnvConfig,
    LangForceConfig, DiTConfig and, for backbone 'tiny', VLMConfig), so a bad value is refused before
    anything starts."""
    mode: str = "langforce"     # one of langforce.MODES
    seed: int = 0               # seeds data order, initialisation, noise; evaluation scenes are fixed separately
    pretrain: bool = False      # start from the captioning-pretrained backbone
    steps: int = 4000           # optimizer steps of post-training (closed-loop learning curves: README)
    batch_size: int = 64        # B
    lr: float = 1e-3            # peak AdamW learning rate (linear warm-up, cosine decay to 10%)
    n_demos: int = 1000         # expert demonstrations in the training set
    n_queries: int = 8          # K
    lam: float = 0.3            # lambda (Eq. 9)
    beta: float = 0.1           # beta (Eq. 9)
    d_model: int = 64           # D of the stand-in VLM
    head_depth: int = 2         # DiT blocks (cross- and self-attention alternate)
    head_repeats: int = 4       # fresh (eps, t) draws per sample in the head's loss (public code: 4)
    ema: float = 0.0            # largest decay of the weights' EMA that is evaluated (0: none; Diffusion Policy: 0.9999)
    n_layers: int = 2           # layers of the stand-in VLM
    backbone: str = "tiny"      # 'tiny' (tiny_vlm.TinyVLM), 'qwen3vl-tiny' or 'qwen3vl'
    model_id: str = ""          # Hugging Face id or local directory for backbone 'qwen3vl'
    resize_to: int = 0          # backbone 'qwen3vl': resize images to this side first (0: keep 32; 4B needs 32k)
    eval_every: int = 1000      # closed-loop ID success every this many steps, into the log (0: only at the end)
    # the scale-out fields (SCALE_DEFAULTS): stored only where they differ from their defaults
    backbone_lr: float = 0.0    # peak learning rate of the backbone (0: lr, that of the queries and the head)
    bf16: bool = False          # bf16 autocast over float32 weights (the recipe for a real Qwen3-VL on CUDA)
    fsdp: bool = False          # shard the model over torchrun's ranks with FSDP2 (a Qwen3-VL backbone)

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.backbone not in ("tiny", "qwen3vl-tiny", "qwen3vl"):
            raise ValueError(f"backbone must be 'tiny', 'qwen3vl-tiny' or 'qwen3vl', got {self.backbone!r}")
        if self.backbone == "qwen3vl" and not self.model_id:
            raise ValueError("backbone 'qwen3vl' needs --model-id (a Hugging Face id or a local directory)")
        if self.backbone != "tiny" and self.obs != "pixels":
            raise ValueError(f"backbone {self.backbone!r} sees images: it needs obs 'pixels', got {self.obs!r}")
        if self.pretrain and self.backbone != "tiny":
            raise ValueError(f"pretraining is the stand-in for a pretrained VLM; backbone {self.backbone!r} is one")
        for name in ("steps", "batch_size", "n_demos", "head_repeats"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.seed < 999:  # base seed 999 holds evaluate.instruction_nll's held-out demonstrations
            raise ValueError(f"seed must be in [0, 999), got {self.seed}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be finite and > 0, got {self.lr}")
        if not (math.isfinite(self.backbone_lr) and self.backbone_lr >= 0):
            raise ValueError(f"backbone_lr must be finite and >= 0 (0: lr), got {self.backbone_lr}")
        if self.fsdp and self.backbone == "tiny":
            raise ValueError("fsdp shards the decoder layers of a Qwen3-VL backbone; backbone 'tiny' has none "
                             "(train it with DDP: torchrun without --fsdp)")
        if self.fsdp and self.ema:
            raise ValueError(f"ema {self.ema} is not kept under fsdp (the EMA would need its own shards): use ema 0")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"ema must lie in [0, 1) (0: no EMA), got {self.ema}")
        if self.eval_every < 0:
            raise ValueError(f"eval_every must be >= 0 (0: off), got {self.eval_every}")
        self._check_model_source()
        super().__post_init__()  # the evaluation budget and the chunk length
        # every config the run builds, built here, so that a bad value is refused before anything starts
        self.env_config()
        method_config(self)
        head_config(self, cond_dim=self.d_model)
        if self.backbone == "tiny":
            vlm_config(self)
        try:
            torch.device(self.device)
        except RuntimeError as e:
            raise ValueError(f"device {self.device!r} is not a torch device: {e}") from e

    def _check_model_source(self):
        """model_id and resize_to mean something for backbone 'qwen3vl' only, and there they must be usable."""
        if self.backbone != "qwen3vl":
            for name, off in (("model_id", ""), ("resize_to", 0)):
                if getattr(self, name) != off:
                    raise ValueError(f"{name} applies to backbone 'qwen3vl' only, got {getattr(self, name)!r} "
                                     f"with backbone {self.backbone!r}")
            return
        # a path that exists, or reads as one, is a folder of save_pretrained; 'org/name' may be a hub id
        if self.model_id.startswith(("/", ".")) or os.path.exists(self.model_id):
            if not os.path.isdir(self.model_id):
                what = "is a file, not" if os.path.exists(self.model_id) else "names no folder: expected"
                raise ValueError(f"model_id {self.model_id!r} {what} a folder written by save_pretrained "
                                 f"(a hub id reads 'org/name')")
        if self.resize_to < 0 or self.resize_to % QWEN3VL_PATCH_MERGE:
            raise ValueError(f"resize_to must be a positive multiple of {QWEN3VL_PATCH_MERGE} (Qwen3-VL's patch 16 x "
                             f"merge 2), or 0 to keep the images' side, got {self.resize_to}")

    def saved(self) -> dict:
        """The config as metrics.json and checkpoints store it and --resume compares it: every field, except
        the scale-out ones at their defaults, so that runs stored before those existed still resume and a
        run without them writes the same bytes as before."""
        return {k: v for k, v in dataclasses.asdict(self).items()
                if k not in SCALE_DEFAULTS or v != SCALE_DEFAULTS[k]}

    @property
    def name(self) -> str:
        extra = "" if (self.lam, self.beta, self.n_queries) == (0.3, 0.1, 8) else \
            f"_lam{self.lam}_beta{self.beta}_K{self.n_queries}"
        return f"{self.mode}{extra}_s{self.seed}"


SCALE_DEFAULTS = dict(backbone_lr=0.0, bf16=False, fsdp=False)  # RunConfig fields added with torchrun support


# -----------------------------------------------------------------------------
# small helpers: atomic files, statistics, seeding

def atomic_write(path: str, write) -> None:
    """Write through a temporary file and rename, so an interrupted run never leaves half a file."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    write(tmp)
    os.replace(tmp, path)


def save_json(obj, path: str) -> None:
    atomic_write(path, lambda p: open(p, "w").write(json.dumps(obj, indent=1, sort_keys=True)))


def mean_ci(values) -> tuple[float, float]:
    """Mean and half-width of the 95% t-interval (NaN half-width for a single value)."""
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], dtype=float)
    if len(v) == 0:
        return float("nan"), float("nan")
    if len(v) == 1:
        return float(v[0]), float("nan")
    return float(v.mean()), float(T_95.get(len(v) - 1, 1.96) * v.std(ddof=1) / math.sqrt(len(v)))


def config_hash(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]


def num(x: float, digits: int = 2) -> str:
    """x with `digits` decimals, and no minus sign on a value that rounds to zero ("-0.00" reads as a sign)."""
    s = f"{x:.{digits}f}"
    return s[1:] if s.startswith("-") and float(s) == 0 else s


def check_writable(out_dir: str) -> None:
    """Create `out_dir` and write a file in it, so that a folder which cannot hold the results fails now,
    not at the first checkpoint (raises OSError)."""
    os.makedirs(out_dir, exist_ok=True)
    fd, probe = tempfile.mkstemp(dir=out_dir, prefix=".write_probe")
    os.close(fd)
    os.remove(probe)


def load_stored(path: str, cfg: "RunConfig"):
    """A run's metrics.json or checkpoint.pt, for --resume: refused (ValueError) if it cannot be read, or
    if it was made with settings other than `cfg` (the whole config is compared, field by field)."""
    try:
        stored = json.load(open(path)) if path.endswith(".json") else \
            torch.load(path, weights_only=True, map_location=cfg.device)
    except (OSError, EOFError, RuntimeError, ValueError) as e:  # torch's "file is corrupted" names no path
        said = str(e).splitlines()[0] if str(e) else "no data"
        raise ValueError(f"{path} cannot be read ({type(e).__name__}: {said}); it is truncated or corrupt: "
                         f"delete it to redo that run, or run without --resume") from e
    want = json.loads(json.dumps(cfg.saved()))  # as metrics.json holds it (tuples as lists)
    have = stored.get("config", {})
    diff = [f"{k} {have.get(k, '(absent)')!r} there, {want.get(k, '(absent)')!r} now"
            for k in sorted(want.keys() | have.keys()) if have.get(k, "(absent)") != want.get(k, "(absent)")]
    if diff:
        raise ValueError(f"--resume: {path} was made with other settings: {'; '.join(diff)}. Give another --out, "
                         f"or run without --resume to redo it")
    return stored


def check_resumable(cfg: "RunConfig", run_dir: str) -> None:
    """Refuse (ValueError) stored results in `run_dir` that --resume could not use as they are."""
    for name in ("metrics.json", "checkpoint.pt"):
        if os.path.exists(os.path.join(run_dir, name)):
            load_stored(os.path.join(run_dir, name), cfg)


# -----------------------------------------------------------------------------
# model

def vlm_config(cfg: RunConfig) -> VLMConfig:
    """The stand-in VLM of backbone 'tiny'."""
    env_cfg = cfg.env_config()
    return VLMConfig(vision=cfg.obs, n_objects=env_cfg.n_objects, object_dim=toy_env.OBJECT_DIM,
                     image_size=env_cfg.image_size, patch_size=8, vocab_size=len(toy_env.VOCAB),
                     max_instr_len=toy_env.MAX_INSTR_LEN, max_queries=max(64, cfg.n_queries),
                     d_model=cfg.d_model, n_layers=cfg.n_layers)


def method_config(cfg: RunConfig) -> LangForceConfig:
    return LangForceConfig(mode=cfg.mode, n_queries=cfg.n_queries, lam=cfg.lam, beta=cfg.beta)


def head_config(cfg: RunConfig, cond_dim: int) -> DiTConfig:
    """The action head on a backbone of width `cond_dim`."""
    return DiTConfig(action_dim=2, horizon=cfg.horizon, cond_dim=cond_dim, state_dim=2,
                     width=64, depth=cfg.head_depth, n_heads=4, repeats=cfg.head_repeats)


def make_backbone(cfg: RunConfig):
    if cfg.backbone == "tiny":
        return TinyVLM(vlm_config(cfg))
    from qwen3vl import Qwen3VLBackbone  # optional dependency: transformers
    if cfg.backbone == "qwen3vl-tiny":
        return Qwen3VLBackbone.tiny_random(list(toy_env.VOCAB), image_size=32, seed=cfg.seed)
    # float32 weights on every device: the optimizer's updates of a fine-tuning rate are far below bf16's
    # resolution (8 bits of mantissa) and would round away; cfg.bf16 runs the matmuls in bf16 (autocast)
    return Qwen3VLBackbone.from_pretrained(cfg.model_id, list(toy_env.VOCAB), resize_to=cfg.resize_to or None,
                                           dtype=torch.float32)


def make_policy(cfg: RunConfig, device: str | None = None) -> LangForcePolicy:
    """The run's policy, initialised from cfg.seed, on `device` (default cfg.device)."""
    torch.manual_seed(cfg.seed)
    backbone = make_backbone(cfg)
    return LangForcePolicy(backbone, method_config(cfg), head_config(cfg, backbone.d_model)).to(device or cfg.device)


def param_groups(policy: LangForcePolicy, cfg: RunConfig) -> list[dict]:
    """AdamW's parameter groups: the backbone at cfg.backbone_lr (cfg.lr if 0), the queries and the head at
    cfg.lr. Each group's `peak` is its peak rate, which lr_at scales by the schedule.

    A pretrained VLM is fine-tuned at a much lower rate than the freshly initialised parts: starVLA's config
    that the public LangForce code trains with (examples/SimplerEnv/train_files/starvla_cotrain_oxe.yaml)
    sets 1e-5 for the VLM (qwen_vl_interface) and 1e-4 for the action head (action_model). Its queries are
    rows of the VLM's vocabulary, trained at the VLM's rate; here they are a fresh parameter, with the head."""
    backbone = list(policy.backbone.parameters())
    ours = {id(p) for p in backbone}
    rest = [p for p in policy.parameters() if id(p) not in ours]
    peak = cfg.backbone_lr or cfg.lr
    return [dict(params=backbone, lr=peak, peak=peak, name="backbone"),
            dict(params=rest, lr=cfg.lr, peak=cfg.lr, name="queries and head")]


# -----------------------------------------------------------------------------
# stage 1: the stand-in for VLM pretraining (grounded captioning)

def pretrain_backbone(cfg: RunConfig, cache_dir: str = "runs/cache", steps: int = 1500, n_scenes: int = 3000) -> str:
    """Train the stand-in VLM to caption diverse scenes; the cue is present but unrelated to the words.

    The captions state true facts of the scene in the instruction vocabulary (caption_dataset), so the
    backbone learns to ground the words -- what a pretrained Qwen3-VL brings to VLA post-training.
    Returns the path of the cached checkpoint, shared by every method of a comparison.
    """
    key = config_hash(dict(d=cfg.d_model, n=cfg.n_layers, cue=cfg.cue_strength, steps=steps, scenes=n_scenes,
                           obs=cfg.obs, v=2))
    path = os.path.join(cache_dir, f"pretrain_{key}.pt")
    if os.path.exists(path):
        return path
    torch.manual_seed(12345)
    images, captions = caption_dataset(toy_env.EnvConfig(regime="ambiguous", cue_strength=cfg.cue_strength),
                                       n_scenes, seed=777, obs_key=cfg.obs_key)
    backbone = make_backbone(dataclasses.replace(cfg, backbone="tiny"))
    opt = torch.optim.AdamW(backbone.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(0)
    for step in range(steps):
        idx = torch.randint(0, len(images), (cfg.batch_size,), generator=gen).numpy()
        x, ids, mask, _ = to_model_inputs(images[idx], captions[idx])
        out = backbone.forward_branch(x, ids, mask, None, "plain")
        loss = -(out.instr_logp.sum() / mask.sum())
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 250 == 0 or step == steps - 1:
            print(f"pretrain step {step:5d} caption nll {loss.item():.4f} nats/token", flush=True)
    atomic_write(path, lambda p: torch.save(backbone.state_dict(), p))
    return path


# -----------------------------------------------------------------------------
# stage 2: post-training

def lr_at(step: int, cfg: RunConfig, peak: float) -> float:
    """The rate of a parameter group of peak rate `peak` at `step`."""
    warmup = min(100, cfg.steps // 10)
    if step < warmup:
        return peak * (step + 1) / warmup
    progress = (step - warmup) / max(1, cfg.steps - warmup)
    return peak * (0.1 + 0.45 * (1 + math.cos(math.pi * progress)))


def train(cfg: RunConfig, out_dir: str, resume: bool = False, stop_after: int | None = None,
          log_every: int = 25, ckpt_every: int = 250, pretrained: str | None = None) -> LangForcePolicy | None:
    """Post-train one policy. Checkpoints atomically; `resume` continues from the last one and ends exactly
    where an uninterrupted run ends (the checkpoint holds the optimizer, every rank's RNG states, the data
    order and the log). `stop_after` stops (and checkpoints) after that many steps, as an interruption would.

    Under torchrun (distributed.py) every rank calls this: each trains on its share of every global batch of
    cfg.batch_size, rank 0 alone writes and evaluates the curve points, and it alone gets the trained policy
    (with full weights under FSDP2); the other ranks get None."""
    d = distributed.current()
    distributed.check_divides(cfg.batch_size, d.world)
    device = torch.device(cfg.device)
    data = load_data(cfg, cfg.n_demos, seed=cfg.seed)
    policy = make_policy(cfg, device="cpu" if cfg.fsdp else cfg.device)  # FSDP2 moves each shard to its GPU
    if pretrained:
        policy.backbone.load_state_dict(torch.load(pretrained, weights_only=True, map_location=cfg.device))
    if d.rank:  # rank 0 keeps the stream of one process; every rank draws the noise of its own share
        torch.manual_seed(distributed.rank_seed(cfg.seed, d.rank))
    # only langforce's loss reaches every parameter (its LLR reads the LM head, which Qwen3-VL does not tie)
    model = distributed.wrap(policy, d, fsdp=cfg.fsdp, find_unused=cfg.mode != "langforce", bf16=cfg.bf16)
    opt = torch.optim.AdamW(param_groups(policy, cfg), weight_decay=0.01)  # after wrap: FSDP2's shards
    # the evaluated weights: an EMA (Diffusion Policy's schedule, decay 1 - (1 + step)^-0.75 up to cfg.ema)
    ema = copy.deepcopy(policy).requires_grad_(False) if cfg.ema else None
    gen = torch.Generator().manual_seed(cfg.seed)  # the same on every rank: each draws the global batch
    ckpt_path = os.path.join(out_dir, "checkpoint.pt")
    step, log, acc = 0, [], {}
    if resume and os.path.exists(ckpt_path):
        ck = load_stored(ckpt_path, cfg)
        rngs = ck["rng"] if isinstance(ck["rng"], list) else [dict(cpu=ck["rng"])]  # one process's, before torchrun
        if len(rngs) != d.world:
            raise ValueError(f"--resume: {ckpt_path} was written by {len(rngs)} rank(s), and this run has {d.world}: "
                             f"each rank continues its own random stream, so resume with torchrun --nproc_per_node "
                             f"{len(rngs)}" + (" (or without torchrun)" if len(rngs) == 1 else ""))
        if cfg.fsdp:
            distributed.load_full_state(model, opt, ck["model"], ck["opt"])
        else:
            policy.load_state_dict(ck["model"])
            opt.load_state_dict(ck["opt"])
        if ema is not None:
            ema.load_state_dict(ck["ema"])
        step, log, acc = ck["step"], ck["log"], ck["acc"]
        distributed.set_rng_state(rngs[d.rank], device)
        gen.set_state(ck["gen"])

    def checkpoint():
        rngs = distributed.gather_rng(device)  # collectives first: every rank takes part
        weights, opt_state = distributed.full_state(model, opt) if cfg.fsdp else (policy.state_dict(), opt.state_dict())
        if d.main:
            ck = dict(model=weights, opt=opt_state, step=step, log=log, acc=acc, rng=rngs, gen=gen.get_state(),
                      config=cfg.saved())
            if ema is not None:
                ck["ema"] = ema.state_dict()
            atomic_write(ckpt_path, lambda p: torch.save(ck, p))
        # no rank goes on before the file is there: a rank that resumed next from an older one (or from none)
        # would run other steps than rank 0 and wait forever in a collective
        distributed.barrier()

    def evaluated() -> LangForcePolicy | None:
        """The weights to evaluate, on rank 0 (None on the others): under FSDP2, gathered into a plain policy."""
        if not cfg.fsdp:
            return (ema or policy) if d.main else None
        weights, _ = distributed.full_state(model)
        if not d.main:
            return None
        rng = distributed.rng_state(device)  # make_policy seeds torch: this rank's stream must go on untouched
        plain = make_policy(cfg)
        distributed.set_rng_state(rng, device)
        plain.load_state_dict(weights)
        return plain

    def diverged(what: str, value: torch.Tensor):
        raise FloatingPointError(f"{cfg.name}: {what} is {value.item()} at step {step}: "
                                 + ", ".join(f"{k}={v.item():.4g}" for k, v in terms.items()))

    N = len(data["task"])
    policy.train()
    t0 = time.time()
    while step < min(cfg.steps, stop_after or cfg.steps):
        idx = distributed.share(torch.randint(0, N, (cfg.batch_size,), generator=gen).numpy(), d)
        x, ids, mask, state = to_model_inputs(data[cfg.data_key][idx], data["instruction"][idx], data["agent"][idx],
                                              cfg.device)
        actions = torch.as_tensor(data["actions"][idx], device=cfg.device)
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg, g["peak"])
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
            own = model(x, ids, mask, actions, state=state)
        # the logged terms: means over the whole global batch, the same on every rank (so is the check below)
        terms = dict(zip(own, distributed.mean_over_ranks(torch.stack([v.detach().float().to(device)
                                                                       for v in own.values()])).unbind()))
        if not torch.isfinite(terms["total"]):
            diverged("loss", terms["total"])
        opt.zero_grad(set_to_none=True)
        own["total"].backward()  # DDP and FSDP2 average the gradients over the ranks here
        grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        if hasattr(grad_norm, "full_tensor"):  # FSDP2: a replicated DTensor, the norm over all shards
            grad_norm = grad_norm.full_tensor()
        if not torch.isfinite(grad_norm):  # stop before the step: its NaN weights would fail far from here
            diverged("gradient norm", grad_norm)
        opt.step()
        step += 1
        if ema is not None:
            decay = min(cfg.ema, 1.0 - (1.0 + step) ** -0.75)
            with torch.no_grad():
                for e, p in zip(ema.parameters(), policy.parameters()):
                    e.lerp_(p, 1.0 - decay)
        for k, v in terms.items():
            acc[k] = acc.get(k, 0.0) + v.item()
        curve_point = cfg.eval_every and step % cfg.eval_every == 0
        if step % log_every == 0 or step == cfg.steps or curve_point:
            n = step - (log[-1]["step"] if log else 0)
            log.append(dict(step=step, **{k: v / n for k, v in acc.items()}))
            acc = {}
            if curve_point:  # the learning curve: closed-loop success on the fixed ID scenes, on rank 0
                judged, success = evaluated(), [None]
                if judged is not None:
                    judged.eval()
                    success[0] = rate(closed_loop(judged, cfg, "train"), lambda e: e["success"])
                    policy.train()
                if d.world > 1:  # every rank's log the same as rank 0's
                    torch.distributed.broadcast_object_list(success)
                log[-1]["id_success"] = success[0]
            if step % (log_every * 20) == 0 and d.main:
                print(f"  {cfg.name} step {step}/{cfg.steps} " + " ".join(
                    f"{k} {v:.3f}" for k, v in log[-1].items() if k != "step") + f" ({time.time() - t0:.0f}s)",
                    flush=True)
        if step % ckpt_every == 0 or step == cfg.steps or step == stop_after:
            checkpoint()
    policy.eval()
    judged = evaluated()
    return None if judged is None else judged.eval()


# -----------------------------------------------------------------------------
# one run, and many in parallel

def run_folder(cfg: RunConfig, out_dir: str) -> str:
    """One run's folder: it names the regime, rho, pretraining and cfg.name; --resume compares the rest."""
    return os.path.join(out_dir, ("pre_" if cfg.pretrain else "") + f"{cfg.regime}_rho{cfg.rho:g}", cfg.name)


def run_one(args: tuple) -> dict:
    """Train (or resume) and evaluate one config in its own directory; returns its metrics."""
    cfg, out_dir, resume, pretrained = args
    torch.set_num_threads(1)
    metrics_path = os.path.join(out_dir, "metrics.json")
    if resume and os.path.exists(metrics_path):
        return load_stored(metrics_path, cfg)
    t0 = time.time()
    with distributed.main_first():  # rank 0 fills the data cache, the others read it
        load_data(cfg, cfg.n_demos, seed=cfg.seed)  # generated (or read from the cache) here, to time it apart
    t_data = time.time()
    policy = train(cfg, out_dir, resume=resume, pretrained=pretrained if cfg.pretrain else None)
    t_train = time.time()
    if policy is None:  # a rank other than 0 under torchrun: rank 0 evaluates and writes, whatever the world size
        distributed.barrier()
        return None
    log = torch.load(os.path.join(out_dir, "checkpoint.pt"), weights_only=True)["log"]
    metrics = dict(config=cfg.saved(), log=log, **evaluate(policy, cfg),
                   fm_post_final=float(np.mean([e["fm_post"] for e in log[-4:]])))
    save_json(metrics, metrics_path)
    # wall times apart from the metrics, which stay bit-identical for the same seed
    save_json(dict(data=t_data - t0, train=t_train - t_data, evaluate=time.time() - t_train),
              os.path.join(out_dir, "seconds.json"))
    why = divergence(metrics)
    print(f"  done {cfg.name} ({cfg.regime}, rho {cfg.rho:g}{', pretrained' if cfg.pretrain else ''}) in "
          f"{time.time() - t0:.0f}s: ID choice {metrics['intent_train_words']:.2f}, words score "
          f"{metrics['words_score']:.2f}, ID success {metrics['id_success']:.2f}"
          + (f"; DIVERGED ({why}): left out of the means" if why else ""), flush=True)
    distributed.barrier()
    return metrics


def run_many(cfgs: list[RunConfig], out_dir: str, resume: bool, workers: int = 2,
             deadline: float | None = None) -> list[dict]:
    """Run configs in parallel one-thread processes (processes x threads <= 2 cores), in order. With a
    `deadline` (time.time() value) no run is waited for past it: the results of the finished runs return.
    Under torchrun (workers 1) all ranks train each run together, one run after the other; rank 0 gets the
    results, the others Nones."""
    with distributed.main_first():  # rank 0 pretrains (or finds the cache), the others read its checkpoint
        pretrained = pretrain_backbone(cfgs[0]) if any(c.pretrain for c in cfgs) else None
    jobs = [(c, run_folder(c, out_dir), resume, pretrained) for c in cfgs]
    d = distributed.current()
    if d.main:
        print(f"{len(jobs)} runs on {workers} worker(s)" + (f" x {d.world} ranks" if d.world > 1 else ""), flush=True)
    if workers == 1 or len(jobs) == 1:
        return [run_one(j) for j in jobs]
    import multiprocessing as mp
    results = []
    with mp.get_context("spawn").Pool(workers) as pool:
        pending = [pool.apply_async(run_one, (j,)) for j in jobs]
        for i, p in enumerate(pending, 1):
            left = None if deadline is None else deadline - time.time()
            if left is not None and left <= 0:
                break
            try:
                results.append(p.get(timeout=left))
            except mp.TimeoutError:
                break
            print(f"[{i}/{len(jobs)}] finished", flush=True)
    if len(results) < len(jobs):
        print(f"deadline reached: {len(results)} of {len(jobs)} runs finished", flush=True)
    return results


# -----------------------------------------------------------------------------
# tables and plots

TABLE = [("intent_train_words", "ID choice"), ("intent_cf_both_words", "CF choice: words"),
         ("intent_cf_both_scene", "CF choice: scene"), ("intent_ood_nocue_words", "no-cue choice"),
         ("intent_ood_novel_words", "novel-cue choice"), ("id_success", "ID success"), ("ood_nocue_success", "no-cue success"),
         ("blank_success", "blank-l success"), ("fm_post_final", "final FM"), ("nll_post_token", "NLL l|v"),
         ("cmi_frac", "I(l;a|v)/log n")]


CMI_FLOOR = -0.1  # I(l; a | v) / log n lies in [0, 1]; below this it is negative beyond the estimator's error
FM_GROWTH = 2.0   # a final FM loss above this multiple of its first logged value: training went the wrong way


def divergence(metrics: dict) -> str:
    """Why a finished run's figures are impossible for a run that trained ('' if they are not)."""
    why = []
    if metrics.get("cmi_frac", float("nan")) < CMI_FLOOR:
        why.append(f"I(l;a|v)/log n = {metrics['cmi_frac']:.4g} < {CMI_FLOOR:g}")
    first = metrics["log"][0]["fm_post"]
    if metrics["fm_post_final"] > FM_GROWTH * first:
        why.append(f"final FM {metrics['fm_post_final']:.4g} > {FM_GROWTH:g} x the first logged {first:.4g}")
    return "; ".join(why)


def summarise(results: list[dict]) -> dict:
    """{method: {metric: (mean, ci)}} over the seeds whose run did not diverge (`divergence`); n_seeds counts
    those, n_diverged the others."""
    by = {}
    for r in results:
        c = r["config"]
        key = c["mode"] + ("" if (c["lam"], c["beta"], c["n_queries"]) == (0.3, 0.1, 8)
                           else f" (lam {c['lam']}, beta {c['beta']}, K {c['n_queries']})")
        by.setdefault(key, []).append(r)
    out = {}
    for k, rs in by.items():
        ok = [r for r in rs if not divergence(r)]
        out[k] = {m: mean_ci([r.get(m, float("nan")) for r in ok]) for m in rs[0] if m not in ("config", "log")} \
            | {"n_seeds": (len(ok), 0.0), "n_diverged": (len(rs) - len(ok), 0.0)}
    return out


def results_table(summary: dict) -> str:
    fmt = lambda mc: num(mc[0]) + ("" if math.isnan(mc[1]) else f" ± {num(mc[1])}")
    names = [n.replace("|", "\\|") for _, n in TABLE]  # a bare | inside a cell would split it in markdown
    lines = ["| method | seeds | diverged | " + " | ".join(names) + " |", "|---" * (len(TABLE) + 3) + "|"]
    for method, s in summary.items():
        lines.append(f"| {method} | {s['n_seeds'][0]} | {s['n_diverged'][0]} | "
                     + " | ".join(fmt(s.get(k, (float('nan'),) * 2)) for k, _ in TABLE) + " |")
    return "\n".join(lines)


def plot_results(results: list[dict], out_dir: str) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    paths = []
    methods = sorted({r["config"]["mode"] for r in results}, key=MODES.index)
    colors = dict(zip(MODES, ["tab:blue", "tab:orange", "tab:gray", "tab:green"]))
    terms = ["fm_post", "fm_prior", "llr", "nll_post", "nll_prior"]
    fig, axes = plt.subplots(1, len(terms), figsize=(4 * len(terms), 3.2))
    for ax, term in zip(axes, terms):
        for m in methods:
            logs = [r["log"] for r in results if r["config"]["mode"] == m]
            steps = [e["step"] for e in logs[0]]
            vals = np.array([[e[term] for e in lg] for lg in logs])  # (seeds, points); NaN: not this mode's term
            if not np.isnan(vals).all():
                vals = vals.mean(0)
                ax.plot(steps, vals, label=m, color=colors[m])
        ax.set(title=term, xlabel="step", ylabel="nats/token" if term.startswith(("nll", "llr")) else "loss")
        if term.startswith("fm"):
            ax.set_yscale("log")
    axes[0].legend()
    fig.suptitle("Training curves (mean over seeds)")
    fig.tight_layout()
    paths.append(os.path.join(out_dir, "loss_curves.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    if any("id_success" in e for r in results for e in r["log"]):  # --eval-every: the learning curves
        fig, ax = plt.subplots(figsize=(5, 3.4))
        for r in results:
            pts = [(e["step"], e["id_success"]) for e in r["log"] if "id_success" in e]
            ax.plot(*zip(*pts), marker="o", ms=3, color=colors[r["config"]["mode"]],
                    label=f"{r['config']['mode']} seed {r['config']['seed']}")
        ax.set(xlabel="step", ylabel="closed-loop ID success", ylim=(0, 1), title="Learning curves")
        ax.legend(fontsize=7)
        fig.tight_layout()
        paths.append(os.path.join(out_dir, "success_curves.png"))
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)

    summary = summarise(results)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4), sharey=True)
    for ax, s in zip(axes, ("cf_block", "cf_goal", "cf_both")):
        for i, m in enumerate(k for k in summary if k in methods):
            for j, (what, hatch) in enumerate((("words", ""), ("scene", "//"))):
                mu, ci = summary[m][f"intent_{s}_{what}"]
                ax.bar(i * 3 + j, mu, yerr=0 if math.isnan(ci) else ci, color=colors[m], hatch=hatch,
                       label=f"{m} follows {what}")
        ax.axhline(0.5, color="k", lw=0.8, ls=":")  # pairwise choice: chance is 1/2
        ax.set(title=f"counterfactual: {s[3:]} differs", xlabel="method", ylabel="rate of choosing the task", ylim=(0, 1),
               xticks=[])
    axes[-1].legend(fontsize=7, loc="upper right")
    fig.suptitle("Task chosen by the first chunk when cue and words disagree: words (plain) vs scene (hatched); "
                 "dotted: chance", fontsize=9)
    fig.tight_layout()
    paths.append(os.path.join(out_dir, "follows_words_vs_scene.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def filmstrip(out_dir: str, run_dirs: dict, cfg: RunConfig, split: str, n_frames: int = 6) -> str:
    """One episode of `split` (the same scene and words for every policy), one row per run directory in
    `run_dirs` {mode: dir}, from their final checkpoints."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = []
    for mode, d in run_dirs.items():
        policy = make_policy(dataclasses.replace(cfg, mode=mode))
        ck = torch.load(os.path.join(d, "checkpoint.pt"), weights_only=True)
        policy.load_state_dict(ck.get("ema", ck["model"]))
        policy.eval()
        act = policy_fn(policy, seed=1)
        env = toy_env.PushEnv(cfg.env_config(split), render_mode="rgb_array")
        obs, info = env.reset(seed=toy_env.eval_seeds(0, 1)[0])
        frames, done = [env.render()], False
        while not done:
            chunk = act(obs[cfg.obs_key][None], obs["agent"][None], obs["instruction"][None])[0]
            for a in chunk[:cfg.n_action_steps]:
                obs, _, term, trunc, info = env.step(a)
                frames.append(env.render())
                if (done := term or trunc):
                    break
        rows.append((mode, frames, info))
    fig, axes = plt.subplots(len(rows), n_frames, figsize=(2 * n_frames, 2.2 * len(rows)), squeeze=False)
    for r, (mode, frames, info) in enumerate(rows):
        pick = np.linspace(0, len(frames) - 1, n_frames).astype(int)
        for c, i in enumerate(pick):
            axes[r, c].imshow(frames[i])
            axes[r, c].set_xticks([]), axes[r, c].set_yticks([])
            axes[r, c].set_title(f"t={i}", fontsize=8)
        outcome = "success" if info["success"] else "another task" if info["satisfied"] >= 0 else "no task done"
        axes[r, 0].set_ylabel(f"{mode}\n{outcome}", fontsize=9)
    inst, cue = toy_env.detokenize(env.instruction), toy_env.task_names(env.cfg)[rows[0][2]["cue_task"]]
    what = f"the cue says {cue[0]} block to {cue[1]} goal" if split.startswith("cf_") else \
        f"regime {cfg.regime}: the cue {'tells' if cfg.regime == 'deterministic' else 'does not tell'} the task"
    fig.suptitle(f'Episode of split {split}: the words say "{inst}"; {what}', fontsize=10)
    fig.tight_layout()
    path = os.path.join(out_dir, f"{split}_filmstrip.png")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def time_breakdown(results: list[dict], out_dir: str) -> str:
    """Seconds per stage summed over the runs this invocation timed (seconds.json of each run folder), and
    per run on average by method: where the wall time went."""
    per = {}
    for r in results:
        path = os.path.join(run_folder(RunConfig(**r["config"]), out_dir), "seconds.json")
        if os.path.exists(path):
            per.setdefault(r["config"]["mode"], []).append(json.load(open(path)))
    if not per:
        return "no run was timed (all resumed from earlier results)"
    total = {k: sum(t[k] for ts in per.values() for t in ts) for k in ("data", "train", "evaluate")}
    lines = [f"summed over the runs (process-seconds): data {total['data']:.0f} s, training {total['train']:.0f} s, "
             f"evaluation {total['evaluate']:.0f} s"]
    lines += [f"{m}: per run {np.mean([t['train'] for t in ts]):.0f} s training, "
              f"{np.mean([t['evaluate'] for t in ts]):.0f} s evaluation ({len(ts)} runs)" for m, ts in per.items()]
    return "; ".join(lines)


def report(results: list[dict], out_dir: str, cfg: RunConfig, title: str, wall: float) -> str:
    summary = summarise(results)
    save_json(dict(summary=summary, runs=[{k: v for k, v in r.items() if k != "log"} for r in results]),
              os.path.join(out_dir, "metrics.json"))
    plots = plot_results(results, out_dir)
    table = results_table(summary)
    text = (f"# {title}\n\nRegime {cfg.regime} (rho {cfg.rho}), exact H(l|v) = "
            f"{num(results[0]['H_l_given_v'], 3)} nats; {cfg.steps} steps, {cfg.eval_episodes} episodes per split; "
            f"wall time {wall:.0f} s ({time_breakdown(results, out_dir)}).\n\n{table}\n\nMean ± 95% interval over the seeds that did not diverge ('diverged': runs "
            f"whose I(l;a|v)/log n fell below {CMI_FLOOR:g} or whose final FM loss exceeds {FM_GROWTH:g}x its first "
            f"logged value, left out). 'choice' columns: open-loop "
            f"task choice of the first chunk (evaluate.intent), pairwise, chance 0.5: ID = instructed task in "
            f"distribution; CF = counterfactual scenes whose cue contradicts both block and goal of the words "
            f"(words: the instructed task chosen; scene: the cue's task chosen); no-cue / novel-cue = out of "
            f"distribution, only the words tell the task. 'success' columns: closed loop. NLL l|v: nats/token.\n\n"
            + "\n".join(f"![{os.path.basename(p)}]({os.path.basename(p)})" for p in plots) + "\n")
    atomic_write(os.path.join(out_dir, "results.md"), lambda p: open(p, "w").write(text))
    return table


# -----------------------------------------------------------------------------
# command line

# What --quick sets, where a flag does not say otherwise; QUICK_SECONDS: its wall time, measured with
# `time python train.py --quick --out /tmp/x --workers 1` on the busy 2-core machine (cold or warm data cache).
QUICK = dict(steps=60, n_demos=40, eval_episodes=8, seeds="0", methods="baseline,langforce")
QUICK_SECONDS = "38-47 s"  # four runs


def check_workers(parser: argparse.ArgumentParser, workers: int) -> None:
    """A usage error unless 1 <= workers <= the machine's cores (one-thread processes: one per core)."""
    cores = os.cpu_count() or 1
    if not 1 <= workers <= cores:
        parser.error(f"--workers must be between 1 and {cores} (the cores of this machine), got {workers}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    d = RunConfig()
    p.add_argument("--ambiguous", action="store_true", help="train on ambiguous data (H(l|v) = log #tasks)")
    p.add_argument("--rho", type=float, default=None, help="graded regime with this ambiguous fraction (0..1)")
    p.add_argument("--methods", default="baseline,vision_only,langforce", help="comma-separated modes")
    p.add_argument("--seeds", default="0,1", help="comma-separated seeds")
    p.add_argument("--steps", type=int, default=d.steps, help="post-training steps per run")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="batch size B")
    p.add_argument("--lr", type=float, default=d.lr, help="peak learning rate")
    p.add_argument("--n-demos", type=int, default=d.n_demos, help="expert demonstrations in the training set")
    p.add_argument("--eval-episodes", type=int, default=d.eval_episodes, help="episodes per evaluation split")
    p.add_argument("--n-queries", type=int, default=d.n_queries, help="K, latent action queries")
    p.add_argument("--lam", type=float, default=d.lam, help="lambda, weight of the prior-branch FM loss")
    p.add_argument("--beta", type=float, default=d.beta, help="beta, weight of the LLR")
    p.add_argument("--cue-strength", type=float, default=d.cue_strength, help="visibility of the scene's task cue")
    p.add_argument("--pretrain", action="store_true", help="start from the captioning-pretrained backbone")
    p.add_argument("--obs", default=d.obs, choices=("objects", "pixels"),
                   help="what the stand-in VLM sees: one token per object, or 8x8 patches of the 32x32 image")
    p.add_argument("--eval-every", type=int, default=d.eval_every,
                   help="closed-loop ID success every N steps, logged and plotted as a learning curve (0: off)")
    p.add_argument("--backbone", default=d.backbone, help="tiny, qwen3vl-tiny or qwen3vl")
    p.add_argument("--model-id", default=d.model_id, help="Hugging Face id or directory for --backbone qwen3vl")
    p.add_argument("--resize-to", type=int, default=d.resize_to, help="--backbone qwen3vl: image side fed to the model")
    p.add_argument("--device", default=d.device, help="torch device, e.g. cuda for a real Qwen3-VL (under torchrun: "
                                                      "each rank's own GPU)")
    p.add_argument("--backbone-lr", type=float, default=d.backbone_lr,
                   help="peak learning rate of the backbone (0: --lr, which the queries and the head always use); "
                        "for Qwen3-VL e.g. --lr 1e-4 --backbone-lr 1e-5 (README, More than one GPU)")
    p.add_argument("--bf16", action="store_true",
                   help="bf16 autocast over float32 weights and optimizer state (for a real Qwen3-VL on CUDA)")
    p.add_argument("--fsdp", action="store_true",
                   help="under torchrun: shard a Qwen3-VL backbone's decoder layers and the rest over the ranks (FSDP2)")
    p.add_argument("--workers", type=int, default=None,
                   help="parallel one-thread processes, at most the machine's cores (default: 2 or the cores if "
                        "fewer; under torchrun 1, the only choice: the ranks share each run)")
    p.add_argument("--out", default=None, help="output directory (default runs/<name>)")
    p.add_argument("--resume", action="store_true",
                   help="continue interrupted runs from their checkpoints, and reuse finished ones; refused if a "
                        "stored run was made with other settings")
    quick = ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in QUICK.items())
    p.add_argument("--quick", action="store_true",
                   help=f"a smoke test of the whole path (CI): sets {quick}, except the flags given explicitly; "
                        f"takes {QUICK_SECONDS} with --workers 1 on a busy 2-core machine")
    return p


def run_configs(args) -> tuple[RunConfig, list[RunConfig]]:
    """The base config of the command line and one config per (method, seed); RunConfig validates each."""
    regime, rho = ("ambiguous", 0.0) if args.ambiguous else ("graded", args.rho) if args.rho is not None \
        else ("deterministic", 0.0)
    base = RunConfig(regime=regime, rho=rho, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                     n_demos=args.n_demos, eval_episodes=args.eval_episodes, n_queries=args.n_queries,
                     lam=args.lam, beta=args.beta, cue_strength=args.cue_strength, pretrain=args.pretrain,
                     backbone=args.backbone, model_id=args.model_id, resize_to=args.resize_to, device=args.device,
                     obs=args.obs, eval_every=args.eval_every, backbone_lr=args.backbone_lr, bf16=args.bf16,
                     fsdp=args.fsdp)
    return base, [dataclasses.replace(base, mode=m, seed=s) for m in args.methods.split(",") for s in args.seed_list]


def parse_args(argv=None):
    """The command line, checked before anything starts: --quick's budgets where no flag was given for them,
    every run's config built, the output folder writable and, under --resume, the stored runs made with the
    same settings. A bad value is a usage error (one line naming it, exit status 2)."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.quick:  # a second parse that fills in no default tells the flags that were given
        bare = build_parser()
        for action in bare._actions:
            action.default = argparse.SUPPRESS
        given = vars(bare.parse_args(argv))
        for k, v in QUICK.items():
            if k not in given:
                setattr(args, k, v)
    if args.rho is not None and not 0.0 <= args.rho <= 1.0:
        p.error(f"--rho must lie in [0, 1], got {args.rho}")
    if args.ambiguous and args.rho is not None:
        p.error("--ambiguous and --rho are exclusive")
    if distributed.launched():  # torchrun: the ranks are the parallelism, and the global batch is split
        if args.workers not in (None, 1):
            p.error(f"--workers {args.workers}: under torchrun every rank trains each run together with the others, "
                    f"one run after another; give --workers 1 or leave it out")
        args.workers = 1
        try:
            distributed.check_divides(args.batch_size, int(os.environ["WORLD_SIZE"]))
            distributed.check_device(args.device)
        except ValueError as e:
            p.error(str(e))
    elif args.fsdp:
        p.error("--fsdp shards the model over the ranks of torchrun: launch with "
                "torchrun --nproc_per_node N train.py --fsdp ...")
    if args.workers is None:
        args.workers = min(2, os.cpu_count() or 1)
    check_workers(p, args.workers)
    methods = args.methods.split(",")
    for m in methods:
        if m not in MODES:
            p.error(f"unknown method {m!r} in --methods; choose from {', '.join(MODES)}")
    try:
        args.seed_list = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        p.error(f"--seeds must be comma-separated integers, got {args.seeds!r}")
    for flag, items in (("--methods", methods), ("--seeds", args.seed_list)):
        repeated = sorted({str(x) for x in items if items.count(x) > 1})
        if repeated:  # a repeated run is not another sample, and two processes would write one folder
            p.error(f"{flag} {getattr(args, flag[2:])} repeats {', '.join(repeated)}")
    try:
        args.base, args.cfgs = run_configs(args)
    except ValueError as e:
        p.error(str(e))
    args.name = args.base.regime if args.base.regime != "graded" else f"rho{args.base.rho:g}"
    args.out = args.out or os.path.join("runs", args.name + ("_quick" if args.quick else ""))
    try:
        check_writable(args.out)
    except OSError as e:
        p.error(f"--out {args.out} cannot hold the results: {e}")
    if args.resume:
        try:
            for c in args.cfgs:
                check_resumable(c, run_folder(c, args.out))
        except ValueError as e:
            p.error(str(e))
    return args


def main(argv=None):
    args = parse_args(argv)
    distributed.setup(args.base.device)  # joins the torchrun job, if any
    try:
        run_main(args)
    finally:
        distributed.teardown()


def run_main(args) -> None:
    """Every run of the command line, then (on rank 0) the report, the plots and the filmstrip."""
    torch.set_num_threads(1)
    base, methods, seeds, name, out = args.base, args.methods.split(","), args.seed_list, args.name, args.out
    regime = base.regime
    t0 = time.time()
    results = run_many(args.cfgs, out, args.resume, workers=args.workers)
    if not distributed.current().main:
        return
    table = report(results, out, base, f"LangForce on the toy world: {name} data", time.time() - t0)
    run_dir = lambda m: run_folder(dataclasses.replace(base, mode=m, seed=seeds[0]), out)
    # the collapse on ambiguous scenes (the words are all there is), the shortcut on counterfactual ones
    pair, split = (("baseline", "vision_only"), "train") if regime == "ambiguous" else \
        (("baseline", "langforce"), "cf_both")
    if set(pair) <= set(methods):
        filmstrip(out, {m: run_dir(m) for m in pair}, base, split)
    print(f"\n{table}\n\nwrote {out}/metrics.json, {out}/results.md and plots ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    sys.exit(main())
