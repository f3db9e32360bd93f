"""pretrain.py: the stand-in for VLM pretraining, grounded captioning of scenes (the `--pretrain` arm).

A pretrained Qwen3-VL comes to VLA post-training with words grounded in images. The stand-in VLM starts
from nothing, so this stage gives it the same kind of start: it learns to caption diverse scenes with true
facts in the instruction vocabulary (toy_data.caption_dataset: each block and the goal zone it lies
nearest to), from the plain branch [v, l] alone, with the cue drawn but never described, so nothing here
ties the cue to the words. The trained backbone is cached by its settings and shared by every method of a
comparison; evaluate.caption_nll measures how much of this language a post-trained backbone kept.
"""
import hashlib
import json
import os
import warnings

import torch

import toy_env
from config import RunConfig, vlm_config
from machinery.folders import atomic_write, read_checkpoint
from tiny_vlm import TinyVLM
from toy_data import SEEDS, caption_dataset, data_dir, to_model_inputs


def config_hash(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]


def pretrain_backbone(cfg: RunConfig, cache_dir: str | None = None, steps: int = 1500, n_scenes: int = 3000) -> str:
    """Train the stand-in VLM to caption diverse scenes; the cue is present but unrelated to the words.

    The captions state true facts of the scene in the instruction vocabulary (caption_dataset), so the
    backbone learns to ground the words -- what a pretrained Qwen3-VL brings to VLA post-training.
    Returns the path of the cached checkpoint, shared by every method of a comparison, in `cache_dir`
    (default: pretrained/ in the data folder, data_dir()).
    """
    cache_dir = cache_dir or os.path.join(data_dir(), "pretrained")
    key = config_hash(dict(d=cfg.d_model, n=cfg.n_layers, cue=cfg.cue_strength, steps=steps, scenes=n_scenes,
                           obs=cfg.obs, v=2))
    path = os.path.join(cache_dir, f"pretrain_{key}.pt")
    if os.path.exists(path):
        try:
            read_checkpoint(path, "")
            return path
        except ValueError as e:  # a cache: made again, not mended
            warnings.warn(f"{str(e).split(': it is truncated')[0]}; pretraining it again", stacklevel=2)
    torch.manual_seed(SEEDS["pretrain_init"])
    images, captions = caption_dataset(toy_env.EnvConfig(regime="ambiguous", cue_strength=cfg.cue_strength),
                                       n_scenes, seed=SEEDS["captions"], obs=cfg.obs)
    backbone = TinyVLM(vlm_config(cfg))
    opt = torch.optim.AdamW(backbone.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(SEEDS["pretrain_batches"])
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
