"""export.py: the files round-trip the weights (the EMA's where kept, the tied embedding tied again), and the
LeRobot-style wrapper in a plain gymnasium loop takes exactly the batched evaluation's actions."""
import dataclasses
import json

import gymnasium
import numpy as np
import pytest
import torch

import evaluate
from ecosystem import export
import toy_data
import toy_env
import train
from config import RunConfig

CFG = RunConfig(mode="baseline", regime="ambiguous", steps=6, batch_size=8, n_demos=4, eval_episodes=1, cmi_scenes=0,
                ema=0.9)


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    torch.set_num_threads(1)


def test_export_of_a_checkpoint_holds_the_ema_weights_and_loads_back():
    train.train_policy(CFG, "run")
    ck = torch.load("run/checkpoint.pt", weights_only=True)
    export.export_checkpoint("run/checkpoint.pt", "out")
    assert json.load(open("out/config.json")) == json.loads(json.dumps(CFG.saved()))
    policy, cfg = export.load("out")
    assert cfg == CFG
    state = policy.state_dict()
    assert state.keys() == ck["ema"].keys()
    for k, v in ck["ema"].items():
        torch.testing.assert_close(state[k], v, rtol=0, atol=0, equal_nan=True, msg=k)
    moved = [k for k, v in ck["model"].items() if v.is_floating_point() and not torch.equal(v, ck["ema"][k])]
    assert moved, "the EMA equals the raw weights: the test could not tell which were exported"
    # the stand-in VLM's tied word embedding and LM head: one tensor again after loading
    vlm = policy.backbone
    assert vlm.lm_head.weight.data_ptr() == vlm.words.weight.data_ptr()


def test_load_names_a_folder_without_the_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="model.safetensors|config.json"):
        export.load(str(tmp_path))


@pytest.mark.parametrize("obs", ["objects", "pixels"])
def test_a_plain_gymnasium_loop_takes_the_batched_evaluations_actions(obs):
    cfg = dataclasses.replace(CFG, obs=obs, ema=0.0)
    policy = train.train_policy(cfg, "run")
    export.export(policy, cfg, "out")
    lerobot_policy = export.LeRobotPolicy.from_pretrained("out")
    obs_type = "environment_state_agent_pos" if obs == "objects" else "pixels_agent_pos"
    env = gymnasium.make("LangForcePush-v0", cfg=cfg.env_config("train"), obs_type=obs_type)
    for base in range(3):  # one scene per base seed: the batched evaluation of that scene alone
        executed = []

        def recording(act):
            def wrapped(*a):
                chunk = act(*a)
                executed.append(chunk[0, :cfg.n_action_steps])
                return chunk
            return wrapped
        ref = evaluate.rollout(recording(evaluate.policy_fn(policy, seed=base + toy_data.SEEDS["closed_loop_noise"])),
                               cfg.env_config("train"), n_episodes=1, seed=base, n_action_steps=cfg.n_action_steps,
                               obs=obs)[0]
        o, info = env.reset(seed=toy_data.eval_seeds(base, 1)[0])
        lerobot_policy.reset(seed=base + toy_data.SEEDS["closed_loop_noise"])
        actions, done = [], False
        while not done:
            a = lerobot_policy.select_action(export.lerobot_batch(o, env.unwrapped.task_description))
            actions.append(a[0].numpy())
            o, _, term, trunc, info = env.step(actions[-1])
            done = term or trunc
        want = np.concatenate(executed)[:len(actions)]
        assert len(actions) == ref["steps"] and info["is_success"] == ref["success"]
        np.testing.assert_array_equal(np.stack(actions), want)


def test_the_queue_serves_n_action_steps_of_each_chunk():
    cfg = dataclasses.replace(CFG, ema=0.0, steps=1)
    p = export.LeRobotPolicy(train.make_policy(cfg), cfg, seed=5)
    env = toy_env.PushEnv(cfg.env_config(), obs_type="environment_state_agent_pos")
    o, _ = env.reset(seed=1)
    batch = export.lerobot_batch(o, env.task_description)
    chunk = export.LeRobotPolicy(train.make_policy(cfg), cfg, seed=5).predict_action_chunk(batch)
    assert chunk.shape == (1, cfg.horizon, 2)
    got = torch.stack([p.select_action(batch) for _ in range(cfg.n_action_steps)], 1)
    torch.testing.assert_close(got, chunk[:, :cfg.n_action_steps], rtol=0, atol=0)
    assert len(p.queue) == 0
    p.select_action(batch)  # the next call draws a new chunk
    assert len(p.queue) == cfg.n_action_steps - 1
    p.reset()
    assert len(p.queue) == 0
