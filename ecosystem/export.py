"""export.py: a trained policy as LeRobot's files, and acting through LeRobot's interface.

    python -m ecosystem.export runs/ambiguous/ambiguous_rho0/baseline_s0/checkpoint.pt exported/baseline_s0

Files, as a LeRobot policy folder holds them (checked against huggingface/lerobot v0.4.4, docs/lerobot.md):
`config.json`, LeRobot's policy-config fields (`type`, `input_features`, `output_features` as PolicyFeature
{type, shape}, `normalization_mapping`, ...) and, under "langforce", the run's stored config
(RunConfig.saved(), the dict metrics.json holds; `load` rebuilds the policy from it); `model.safetensors`,
the weights (the EMA's where the run kept one, as the evaluation used); `policy_preprocessor.json` and
`policy_postprocessor.json`, LeRobot's processor pipelines, their normaliser steps' statistics (the
training data's, lerobot_format.dataset_stats, with quantiles) in safetensors beside them. The stand-in
VLM ties its word embedding and LM head to one tensor; safetensors' save_file refuses shared storage,
save_model writes it once and load_model ties it again. NOTE: the policy reads the env's values as they are
(positions and actions in [-1, 1], images in [0, 1]), so every normalisation mode is IDENTITY.

Interface (`LeRobotPolicy`, an nn.Module with PreTrainedPolicy's methods): `select_action(batch)` gives
one action per environment from a queue of `n_action_steps` actions, refilled by `predict_action_chunk`
(a whole chunk of T); `reset()` empties the queue at each episode's start; `forward(batch)` is the
training loss, (loss, {term: float}); `get_optim_params()` train.py's parameter groups. A batch holds
LeRobot's keys: `observation.state` (B, 2), `observation.environment_state` (B, n_objects * OBJECT_DIM)
or one camera, `observation.image` or `observation.images.<camera>` (B, 3, H, W) float in [0, 1],
`task`, a list of B instruction strings (a blank or unknown one refused, naming it: the policy would
act on the scene alone), and for `forward` `action` (B, T, 2) with `action_is_pad`.
`lerobot_batch` makes one from an observation of PushEnv(obs_type=...) and its task_description, as
LeRobot's preprocess_observation would. The sampling noise comes from the wrapper's own generator, seeded
like evaluate.closed_loop's. ecosystem/lerobot_policy.py registers the type with LeRobot itself.
"""
import json
import os
import sys
from collections import deque

import numpy as np
import torch
from safetensors.torch import load_model, save_file, save_model

from ecosystem import lerobot_format
import toy_data
import toy_env
import toy_scene
from runconfig import RunConfig
from train import load_policy, make_policy, param_groups, training_data

WEIGHTS, CONFIG = "model.safetensors", "config.json"
POLICY_TYPE = "langforce"  # config.json's "type", the name ecosystem/lerobot_policy.py registers
PREPROCESSOR, POSTPROCESSOR = "policy_preprocessor", "policy_postprocessor"  # LeRobot's default pipeline names
NORMALIZATION = {"VISUAL": "IDENTITY", "STATE": "IDENTITY", "ENV": "IDENTITY", "ACTION": "IDENTITY"}
EPS = 1e-8  # LeRobot's normaliser's default eps


def policy_features(cfg: RunConfig) -> tuple[dict, dict]:
    """LeRobot's input_features and output_features of the policy: {key: {"type", "shape"}}, images (C, H, W)."""
    inputs = {"observation.state": {"type": "STATE", "shape": [toy_env.AGENT_DIM]}}
    if cfg.obs == "objects":
        inputs["observation.environment_state"] = {"type": "ENV", "shape": [cfg.n_objects * toy_scene.OBJECT_DIM]}
    else:
        inputs[lerobot_format.IMAGE_KEY] = {"type": "VISUAL", "shape": [3, cfg.image_size, cfg.image_size]}
    return inputs, {"action": {"type": "ACTION", "shape": [toy_env.ACTION_DIM]}}


def lerobot_config(cfg: RunConfig) -> dict:
    """config.json: PreTrainedConfig's fields (those of LeRobot 0.4.4 that newer releases keep), the chunking
    fields LeRobot's policies carry, and the run's own config under "langforce"."""
    inputs, outputs = policy_features(cfg)
    return {"type": POLICY_TYPE, "n_obs_steps": 1, "input_features": inputs, "output_features": outputs,
            "device": cfg.device, "use_amp": False, "push_to_hub": False, "repo_id": None, "private": None,
            "tags": None, "license": None, "normalization_mapping": NORMALIZATION, "chunk_size": cfg.horizon,
            "n_action_steps": cfg.n_action_steps, "langforce": cfg.saved()}


def _write_pipeline(out_dir: str, name: str, steps: list, stats: dict) -> None:
    """A PolicyProcessorPipeline's files as its save_pretrained writes them: {name}.json and, for each step
    with a state (the normalisers), {name}_step_{i}_{registry_name}.safetensors of "<feature>.<stat>" tensors."""
    for i, step in enumerate(steps):
        if step["registry_name"].endswith("normalizer_processor"):
            step["state_file"] = f"{name}_step_{i}_{step['registry_name']}.safetensors"
            save_file({f"{k}.{q}": torch.tensor(v, dtype=torch.float32) for k in step["config"]["features"]
                       for q, v in stats[k].items()}, os.path.join(out_dir, step["state_file"]))
    with open(os.path.join(out_dir, f"{name}.json"), "w") as f:
        json.dump({"name": name, "steps": steps}, f, indent=2)


def export(policy, cfg: RunConfig, out_dir: str, stats: dict | None = None) -> str:
    """LeRobot's policy folder of `policy` (a LangForcePolicy built from `cfg`) in `out_dir`; `stats`
    (lerobot_format.dataset_stats' form) default to those of the run's training data."""
    inputs, outputs = policy_features(cfg)
    stats = stats or lerobot_format.dataset_stats(training_data(cfg))
    missing = sorted((set(inputs) | set(outputs)) - set(stats))
    if missing:
        raise ValueError(f"stats hold no {missing}: the normalisers need every feature the policy reads")
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, CONFIG), "w") as f:
        json.dump(lerobot_config(cfg), f, indent=1, sort_keys=True)
    save_model(policy, os.path.join(out_dir, WEIGHTS))
    norm = {"eps": EPS, "norm_map": NORMALIZATION}
    _write_pipeline(out_dir, PREPROCESSOR, [
        {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
        {"registry_name": "to_batch_processor", "config": {}},
        {"registry_name": "device_processor", "config": {"device": cfg.device, "float_dtype": None}},
        {"registry_name": "normalizer_processor", "config": {"features": inputs | outputs, **norm}}], stats)
    _write_pipeline(out_dir, POSTPROCESSOR, [
        {"registry_name": "unnormalizer_processor", "config": {"features": outputs, **norm}},
        {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}}], stats)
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
    stored = json.load(open(os.path.join(path, CONFIG)))
    cfg = RunConfig(**stored.get("langforce", stored))  # a folder of an earlier export holds RunConfig's keys alone
    policy = make_policy(cfg, device=device)
    load_model(policy, os.path.join(path, WEIGHTS), strict=True, device=str(device or cfg.device))
    return policy.eval(), cfg


def lerobot_batch(obs, task: str) -> dict:
    """One observation of PushEnv(obs_type=...) and its task text as LeRobot's batch of one: the keys
    LeRobot's preprocess_observation maps gym-pusht's to, images as it makes them (contiguous float32
    (1, 3, H, W) / 255); obs_type "state", one flat vector, split into the object rows and the agent."""
    if not isinstance(obs, dict):  # "state": the object rows flattened, then the agent
        obs = {"environment_state": obs[:-toy_env.AGENT_DIM], "agent_pos": obs[-toy_env.AGENT_DIM:]}
    batch = {"observation.state": torch.as_tensor(obs["agent_pos"])[None], "task": [task]}
    if "environment_state" in obs:
        batch["observation.environment_state"] = torch.as_tensor(obs["environment_state"])[None]
    if "pixels" in obs:
        img = torch.as_tensor(obs["pixels"])[None].permute(0, 3, 1, 2).contiguous()
        batch[lerobot_format.IMAGE_KEY] = img.to(torch.float32) / 255
    return batch


class LeRobotPolicy(torch.nn.Module):
    """A trained LangForcePolicy behind LeRobot's PreTrainedPolicy interface (policies/pretrained.py):
    reset, select_action, predict_action_chunk, forward, get_optim_params; `name` its config's type."""
    name = POLICY_TYPE
    config_class = RunConfig  # what the policy is built from; ecosystem.lerobot_policy's class names LeRobot's

    def __init__(self, policy, cfg: RunConfig,
                 seed: int = toy_data.SEEDS["closed_loop"] + toy_data.SEEDS["closed_loop_noise"]):
        super().__init__()
        self.policy, self.cfg = policy, cfg
        self.eval()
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

    def get_optim_params(self) -> list[dict]:
        """train.py's AdamW groups: the backbone at backbone_lr, queries and head at lr (extra keys: peak, name)."""
        return param_groups(self.policy, self.cfg)

    def _image(self, batch: dict) -> torch.Tensor:
        cams = [k for k in batch if k == lerobot_format.IMAGE_KEY or k.startswith("observation.images.")]
        if len(cams) != 1:
            raise KeyError(f"the policy reads one camera, 'observation.image' or 'observation.images.<camera>': "
                           f"the batch holds {sorted(batch)}")
        return batch[cams[0]]

    def _inputs(self, batch: dict, acting: bool = True):
        cfg = self.cfg
        if cfg.obs == "objects":
            if "observation.environment_state" not in batch:
                raise KeyError(f"the policy reads the object rows: the batch needs 'observation.environment_state', "
                               f"it holds {sorted(batch)}")
            x = batch["observation.environment_state"].float().reshape(-1, cfg.n_objects, toy_scene.OBJECT_DIM)
        else:
            x = self._image(batch).float()
        ids = np.stack([self._task_ids(t, acting) for t in self._tasks(batch)])
        ids = torch.as_tensor(ids, dtype=torch.long)
        return (x.to(self.device), ids.to(self.device), (ids != toy_scene.PAD_ID).to(self.device),
                batch["observation.state"].float().to(self.device))

    @staticmethod
    def _tasks(batch: dict) -> list:
        if "task" not in batch:
            raise KeyError(f"the policy reads the instruction: the batch needs 'task', "
                           f"it holds {sorted(batch)}")
        return batch["task"]

    @staticmethod
    def _task_ids(text, acting: bool) -> np.ndarray:
        """One task string's token ids; refused, naming it, where it is no instruction: not a
        string, blank (LeRobot's eval loop passes '' for an env whose wrapper shows no
        task_description), a word outside the vocabulary, or, when acting, words that follow none of
        the world's TEMPLATES (the policy was trained on those; a blank or unknown one would make it
        act on the scene alone)."""
        if not isinstance(text, str) or not text.strip():
            raise ValueError(f"the task {text!r} is no instruction: the policy acts on the words of "
                             f"env.task_description (LeRobot's add_envs_task passes '' for an env "
                             f"without it; gym_langforce's registration has it)")
        ids = lerobot_format.encode_task(text)
        if acting and toy_scene.template_of(ids) < 0:
            raise ValueError(f"the task {text!r} is no instruction of the world: it follows none "
                             f"of {toy_scene.TEMPLATES}")
        return ids

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        """The training loss of a LeRobot batch, (total, {term: float}) with the terms the mode computes.
        NOTE: LeRobot's loader pads an action chunk past the episode's end with its last frame; for steps
        (dx, dy) the toy's "stand still" is a zero step, so padded steps are zeroed, as the toy's data are."""
        x, ids, mask, state = self._inputs(batch, acting=False)
        actions = batch["action"].float().to(self.device)                                  # (B, T, 2)
        if self.cfg.action == "delta" and "action_is_pad" in batch:
            actions = actions.masked_fill(batch["action_is_pad"].to(self.device)[..., None], 0.0)
        terms = self.policy.loss(x, ids, mask, actions, state=state)
        return terms["total"], {k: v.item() for k, v in terms.items() if not torch.isnan(v)}

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict, **kwargs) -> torch.Tensor:
        """(B, T, 2): a whole chunk for each environment of the batch."""
        x, ids, mask, state = self._inputs(batch)
        return self.policy.act(x, ids, mask, state=state, generator=self.generator)

    @torch.no_grad()
    def select_action(self, batch: dict, **kwargs) -> torch.Tensor:
        """(B, 2): the next action of the queue, refilled with the first n_action_steps of a new
        chunk. The batch's instructions are checked at every call, a queued action's too."""
        for text in self._tasks(batch):
            self._task_ids(text, acting=True)
        if not self.queue:
            self.queue.extend(self.predict_action_chunk(batch)[:, :self.cfg.n_action_steps].transpose(0, 1))
        return self.queue.popleft()


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python -m ecosystem.export RUN/checkpoint.pt OUT_DIR")
    print(f"wrote {export_checkpoint(sys.argv[1], sys.argv[2])}/{{{CONFIG},{WEIGHTS},{PREPROCESSOR}.json,"
          f"{POSTPROCESSOR}.json}} and the normalisers' statistics")
