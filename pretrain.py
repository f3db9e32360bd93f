"""What a VLA's VLM brings to post-training, given to the stand-in VLM (backbone 'tiny').

The paper's VLA starts from Qwen3-VL, pretrained to ground phrases in images (asked for "the red
block" it answers with its box) and to model language. The stand-in VLM starts from nothing; this
stage gives it the same start, from the plain branch [v, l] alone, on ambiguous scenes (the cue
drawn, unrelated to the words) whose instruction is drawn independently of the scene
(toy_data.grounding_scenes, free_instructions):
  grounding  each word that names an object points at it: a linear readout regresses, from the
             last-layer state of the colour word and of the place word, the (x, y) of the object row
             each names, and from the state of the last word the task's block and goal (x, y); for
             pixels the same targets, from the patch tower. In half the scenes the agent and the
             blocks are moved anywhere, so that the rows, not the layout's statistics, carry the
             answer. Loss: the mean squared error.
  language   the instruction's NLL under the LM, -log p(l | v) per token: the words being
             independent of the scene, the LM learns the instruction language itself, so that the
             LLR's baseline term log p(l | v) is a language model's (evaluate.kept_measures reads
             both after post-training).
NOTE: the readouts serve only here and are discarded; the policy gets the backbone alone. NOTE:
captioning (scene to words, the earlier form of this stage) is not an objective: it did not help
post-training (README, "How the policies got here"). The backbone is cached by a hash of everything
that changes its weights, written atomically, under a lock file: of two commands that want it at
once one pretrains, the other waits and reads it; a cache that cannot be read is made again with a
warning.
"""
import dataclasses
import fcntl
import hashlib
import json
import os
import time
import warnings
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import toy_env
from runconfig import RunConfig, vlm_config
from evaluate import word_states
from machinery.folders import atomic_write, read_checkpoint, save_json
from tiny_vlm import TinyVLM
from toy_data import (SEEDS, data_dir, free_instructions, grounding_scenes, grounding_targets,
                      to_model_inputs)

VERSION = 3  # bump when the pretraining code changes, to invalidate cached backbones


@dataclass(frozen=True)
class PretrainConfig:
    """The pretraining's budget and mix (its steps: RunConfig.pretrain_steps)."""
    steps: int = 1000         # AdamW steps
    n_scenes: int = 4096      # scenes drawn once; each batch draws fresh instructions for them
    batch_size: int = 64      # scenes per step
    lr: float = 1e-3          # AdamW, constant (as for the readouts' short life, no schedule)
    moved: float = 0.5        # fraction of the scenes with the agent and the blocks moved anywhere
    lm_weight: float = 1.0    # weight of the instruction NLL (nats/token) beside the grounding MSE
    seed: int = -1            # -1: the fixed initialisation and batch order of SEEDS;
                              # s >= 0: both drawn from s

    def __post_init__(self):
        for name in ("steps", "n_scenes", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.seed < -1:
            raise ValueError(f"seed must be -1 (the fixed seeds) or >= 0, got {self.seed}")

    def seeds(self) -> tuple[int, np.random.Generator]:
        """The initialisation's torch seed and the batch order's generator."""
        if self.seed < 0:
            return SEEDS["pretrain_init"], np.random.default_rng(SEEDS["pretrain_batches"])
        init = int(np.random.SeedSequence([SEEDS["pretrain_init"], self.seed]).generate_state(1)[0])
        return init, np.random.default_rng([SEEDS["pretrain_batches"], self.seed])


def world(cfg: RunConfig) -> toy_env.EnvConfig:
    """The run's world on ambiguous scenes (the cue drawn, the task unrelated to it), holding
    nothing out: every template (free_instructions draws them all) and every colour of the
    palette."""
    return dataclasses.replace(cfg.env_config(), regime="ambiguous", rho=0.0, paraphrase=-1,
                               held_out_colour="")


def cache_key(cfg: RunConfig, pcfg: PretrainConfig) -> str:
    """A hash of everything that changes the pretrained weights: the world, the VLM, the budget, the
    seeds."""
    seeds = {k: SEEDS[k] for k in ("grounding", "pretrain_init", "pretrain_batches")}
    key = dict(world=dataclasses.asdict(world(cfg)), vlm=dataclasses.asdict(vlm_config(cfg)),
               pretrain=dataclasses.asdict(pcfg), seeds=seeds, v=VERSION,
               torch=torch.__version__.split("+")[0])
    return hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]


def train_backbone(cfg: RunConfig, pcfg: PretrainConfig) -> tuple[TinyVLM, list[dict]]:
    """Pretrain a fresh stand-in VLM; returns it and its log (grounding MSE and LM NLL every 50
    steps)."""
    env_cfg = world(cfg)
    views, rows = grounding_scenes(env_cfg, pcfg.n_scenes, SEEDS["grounding"], cfg.obs, pcfg.moved)
    init, rng = pcfg.seeds()
    torch.manual_seed(init)
    backbone = TinyVLM(vlm_config(cfg))
    D = backbone.d_model
    # NOTE: the readouts are discarded afterwards
    readouts = nn.ModuleDict(dict(word=nn.Linear(D, 2), task=nn.Linear(D, 4)))
    opt = torch.optim.AdamW([*backbone.parameters(), *readouts.parameters()], lr=pcfg.lr)
    log, sums = [], np.zeros(2)
    for step in range(1, pcfg.steps + 1):
        idx = rng.integers(0, pcfg.n_scenes, pcfg.batch_size)
        instr = free_instructions(env_cfg, pcfg.batch_size, rng, rows[idx])
        g = grounding_targets(rows[idx], instr, env_cfg.n_blocks)
        x, ids, mask, _ = to_model_inputs(views[idx], instr)
        out = backbone.forward_branch(x, ids, mask, None, "plain")
        h = word_states(out, g["at"])                                               # (B, 3, D)
        pred = torch.cat([readouts["word"](h[:, :2]).flatten(1),
                          readouts["task"](h[:, 2])], 1)                            # (B, 8)
        mse = F.mse_loss(pred, torch.as_tensor(g["target"]))
        nll = -(out.instr_logp.sum() / mask.sum())
        opt.zero_grad(set_to_none=True)
        (mse + pcfg.lm_weight * nll).backward()
        opt.step()
        sums += (mse.item(), nll.item())
        if step % 50 == 0 or step == pcfg.steps:
            n = step - (log[-1]["step"] if log else 0)
            log.append(dict(step=step, grounding_mse=sums[0] / n, lm_nll_token=sums[1] / n))
            sums[:] = 0
            if step % 250 == 0 or step == pcfg.steps:
                print(f"pretrain step {step:5d}: grounding mse {log[-1]['grounding_mse']:.4f}, "
                      f"lm nll {log[-1]['lm_nll_token']:.3f} nats/token", flush=True)
    return backbone, log


def readable(path: str, warn: bool) -> bool:
    """Whether the cache at `path` holds a backbone; with `warn`, one that cannot be read says so
    (it is made again, not mended)."""
    if not os.path.exists(path):
        return False
    try:
        read_checkpoint(path, "")
        return True
    except ValueError as e:
        if warn:
            warnings.warn(f"{str(e).split('; it is truncated')[0]}; pretraining it again",
                          stacklevel=3)
        return False


def pretrain_backbone(cfg: RunConfig, cache_dir: str | None = None, steps: int | None = None,
                      n_scenes: int = PretrainConfig.n_scenes) -> str:
    """The path of the pretrained stand-in VLM of cfg's world, VLM and pretrain_seed, pretrained
    here unless cached in `cache_dir` (default: pretrained/ in the data folder, data_dir()). `steps`
    defaults to cfg.pretrain_steps. Beside it, <name>.json holds the settings, the log and the
    seconds it took."""
    pcfg = PretrainConfig(steps=steps or cfg.pretrain_steps, n_scenes=n_scenes,
                          seed=cfg.pretrain_seed)
    cache_dir = cache_dir or os.path.join(data_dir(), "pretrained")
    path = os.path.join(cache_dir, f"pretrain_{cache_key(cfg, pcfg)}.pt")
    if readable(path, warn=False):  # no lock needed to read: the file is renamed into place whole
        return path
    os.makedirs(cache_dir, exist_ok=True)
    with open(path + ".lock", "w") as lock:  # flock: released when its holder ends, however it ends
        fcntl.flock(lock, fcntl.LOCK_EX)  # another command pretraining this backbone: wait for it
        if readable(path, warn=True):  # made while this one waited, or there but unreadable
            return path
        t0 = time.time()
        backbone, log = train_backbone(cfg, pcfg)
        save_json(dict(pretrain=dataclasses.asdict(pcfg), obs=cfg.obs, log=log,
                       seconds=time.time() - t0), path[:-3] + ".json")
        atomic_write(path, lambda p: torch.save(backbone.state_dict(), p))
    return path


if __name__ == "__main__":
    # Pretrain the default backbone (or read it from the cache) and print what it holds.
    import evaluate
    torch.set_num_threads(1)
    cfg = RunConfig(regime="ambiguous")
    backbone = TinyVLM(vlm_config(cfg))
    backbone.load_state_dict(torch.load(pretrain_backbone(cfg), weights_only=True))
    print(evaluate.kept_measures(backbone, cfg))
