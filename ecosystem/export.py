"""export.py: a trained policy as LeRobot's files, and acting through LeRobot's interface.

    python export.py runs/ambiguous/ambiguous_rho0/baseline_s0/checkpoint.pt exported/baseline_s0

Files, as a LeRobot policy folder holds them: `config.json`, the run's stored config (RunConfig.saved(),
the same dict metrics.json holds; `load` rebuilds the policy from it), and `model.safetensors`, the
weights (the EMA's where the run kept one, as the evaluation used). The stand-in VLM ties its word
embedding and LM head to one tensor; safetensors' save_file refuses shared storage, save_model writes it
once and load_model ties it again.

Interface (`LeRobotPolicy`), as LeRobot's policies act in its evaluation loop: `select_action(batch)` gives
one action per environment from a queue of `n_action_steps` actions, refilled by `predict_action_chunk`
(a whole chunk of T); `reset()` empties the queue at each episode's start. A batch holds LeRobot's keys:
`observation.state` (B, 2), `observation.environment_state` (B, n_objects * OBJECT_DIM) or
`observation.image` (B, 3, H, W) float in [0, 1], and `task`, a list of B instruction strings.
`lerobot_batch` makes one from an observation of PushEnv(obs_type="environment_state_agent_pos" or
"pixels_agent_pos") and its task_description, as LeRobot's preprocess_observation would. The sampling
noise comes from the wrapper's own generator, seeded like evaluate.closed_loop's, so a plain gymnasium
loop over one scene takes exactly the actions of the batched evaluation run on that scene alone.
"""
import json
import os
import sys
from collections import deque

import numpy as np
import torch
from safetensors.torch import load_model, save_model

import toy_data
import toy_env
from config import RunConfig
from train import load_policy, make_policy

WEIGHTS, CONFIG = "model.safetensors", "config.json"


def export(policy, cfg: RunConfig, out_dir: str) -> str:
    """config.json and model.safetensors of `policy` (a LangForcePolicy built from `cfg`) in `out_dir`."""
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, CONFIG), "w") as f:
        json.dump(cfg.saved(), f, indent=1, sort_keys=True)
    save_model(policy, os.path.join(out_dir, WEIGHTS))
    return out_dir


def export_checkpoint(checkpoint: str, out_dir: str) -> str:
    """A run's checkpoint.pt exported: the EMA weights where the run kept them (train.load_policy)."""
    policy, cfg = load_policy(checkpoint)
    return export(policy, cfg, out_dir)


def load(path: str, device: str | None = None):
    """(policy in eval mode, RunConfig) from a folder `export` wrote."""
    for name in (CONFIG, WEIGHTS):
        if not os.path.isfile(os.path.join(path, name)):
            raise FileNotFoundError(f"{path} holds no {name}: not a folder written by export.export")
    cfg = RunConfig(**json.load(open(os.path.join(path, CONFIG))))
    policy = make_policy(cfg, device=device)
    load_model(policy, os.path.join(path, WEIGHTS), strict=True, device=str(device or cfg.device))
    return policy.eval(), cfg


def lerobot_batch(obs: dict, task: str) -> dict:
    """One observation of PushEnv(obs_type=...) and its task text as LeRobot's batch of one: the keys
    LeRobot's preprocess_observation maps gym-pusht's to, images as float (1, 3, H, W) in [0, 1]."""
    batch = {"observation.state": torch.as_tensor(obs["agent_pos"])[None], "task": [task]}
    if "environment_state" in obs:
        batch["observation.environment_state"] = torch.as_tensor(obs["environment_state"])[None]
    if "pixels" in obs:
        batch["observation.image"] = torch.as_tensor(obs["pixels"]).permute(2, 0, 1)[None].float().div(255.0)
    return batch


class LeRobotPolicy:
    """A trained LangForcePolicy behind LeRobot's acting interface: reset, select_action, predict_action_chunk."""

    def __init__(self, policy, cfg: RunConfig,
                 seed: int = toy_data.SEEDS["closed_loop"] + toy_data.SEEDS["closed_loop_noise"]):
        self.policy, self.cfg = policy.eval(), cfg
        self.device = next(policy.parameters()).device
        self.generator = torch.Generator(self.device).manual_seed(seed)
        self.queue = deque()

    @classmethod
    def from_pretrained(cls, path: str, **kw):
        return cls(*load(path), **kw)

    def reset(self, seed: int | None = None) -> None:
        """At an episode's start: the queue emptied (and, given a seed, the noise started again from it)."""
        self.queue.clear()
        if seed is not None:
            self.generator.manual_seed(seed)

    def _inputs(self, batch: dict):
        cfg = self.cfg
        if cfg.obs == "objects":
            if "observation.environment_state" not in batch:
                raise KeyError(f"the policy reads the object rows: the batch needs 'observation.environment_state', "
                               f"it holds {sorted(batch)}")
            x = batch["observation.environment_state"].float().reshape(-1, cfg.n_objects, toy_env.OBJECT_DIM)
        else:
            if "observation.image" not in batch:
                raise KeyError(f"the policy reads images: the batch needs 'observation.image', it holds "
                               f"{sorted(batch)}")
            x = batch["observation.image"].float()
        ids = torch.as_tensor(np.stack([toy_env.encode_instruction(t) for t in batch["task"]]), dtype=torch.long)
        return (x.to(self.device), ids.to(self.device), (ids != toy_env.PAD_ID).to(self.device),
                batch["observation.state"].float().to(self.device))

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict) -> torch.Tensor:
        """(B, T, 2): a whole chunk for each environment of the batch."""
        x, ids, mask, state = self._inputs(batch)
        return self.policy.act(x, ids, mask, state=state, generator=self.generator)

    @torch.no_grad()
    def select_action(self, batch: dict) -> torch.Tensor:
        """(B, 2): the next action of the queue, refilled with the first n_action_steps of a new chunk."""
        if not self.queue:
            self.queue.extend(self.predict_action_chunk(batch)[:, :self.cfg.n_action_steps].transpose(0, 1))
        return self.queue.popleft()


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python export.py RUN/checkpoint.pt OUT_DIR")
    print(f"wrote {export_checkpoint(sys.argv[1], sys.argv[2])}/{{{CONFIG},{WEIGHTS}}}")
