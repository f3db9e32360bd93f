"""The env as the tools of gym-pusht and LeRobot expect it: a TimeLimit from the registration, is_success,
the task as text, gym-pusht's observation types, vector envs and the standard wrappers.

Each check compares against an independent source: the registry's spec, the env's own Dict observation,
the token ids the instruction was encoded to, a count of steps kept by the test."""
import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.wrappers import RecordEpisodeStatistics

import toy_env
import toy_scene
from toy_data import expert_action
from toy_env import EnvConfig, PushEnv
from toy_scene import OBJECT_DIM, encode_instruction, tokenize


def test_registered_with_the_worlds_step_limit():
    spec = gymnasium.spec("LangForcePush-v0")
    assert spec.max_episode_steps == EnvConfig().max_steps == 80
    env = gymnasium.make("LangForcePush-v0")
    assert env.get_wrapper_attr("_max_episode_steps") == 80
    env.reset(seed=3)
    steps, done = 0, False
    while not done:  # a policy that stands still never finishes: the limit ends it, at step 80
        _, _, term, trunc, _ = env.step(np.zeros(2, np.float32))
        steps += 1
        done = term or trunc
    assert (steps, term, trunc) == (80, False, True)


def test_is_success_beside_success_and_the_task_as_text():
    env = PushEnv(regime="ambiguous")
    with pytest.raises(RuntimeError, match="reset"):
        env.task_description
    obs, info = env.reset(seed=5)
    assert info["is_success"] is info["success"] is False
    # the text encodes back to the ids the observation carries, and names the instructed task's words
    assert np.array_equal(encode_instruction(env.task_description), obs["instruction"])
    block, goal = toy_scene.task_names(env.cfg)[info["task"]]
    assert block in env.task_description.split() and goal in env.task_description.split()
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(expert_action(env))
        assert info["is_success"] == info["success"]
        done = term or trunc
    assert info["is_success"] is True  # the expert finishes the task


@pytest.mark.parametrize("obs_type", toy_env.OBS_TYPES[1:])
def test_gym_pusht_observation_types_hold_the_same_numbers(obs_type):
    cfg = EnvConfig(regime="ambiguous")
    check_env(PushEnv(cfg, obs_type=obs_type, render_mode="rgb_array"))
    ref, env = PushEnv(cfg), PushEnv(cfg, obs_type=obs_type)
    pairs = [(ref.reset(seed=7)[0], env.reset(seed=7)[0])]
    for _ in range(5):
        a = expert_action(ref)
        pairs.append((ref.step(a)[0], env.step(a)[0]))
    for want, got in pairs:
        assert env.observation_space.contains(got)
        if obs_type == "pixels":
            assert np.array_equal(got, want["pixels"])
            continue
        if obs_type == "state":  # gym-pusht's flat vector: the object rows, then the agent
            assert got.shape == (cfg.n_objects * OBJECT_DIM + 2,) and got.dtype == np.float32
            assert np.array_equal(got, np.concatenate([want["objects"].reshape(-1), want["agent"]]))
            continue
        assert np.array_equal(got["agent_pos"], want["agent"])
        if obs_type == "pixels_agent_pos":
            assert set(got) == {"pixels", "agent_pos"} and np.array_equal(got["pixels"], want["pixels"])
        else:
            assert set(got) == {"environment_state", "agent_pos"}
            assert got["environment_state"].shape == (cfg.n_objects * OBJECT_DIM,)
            assert np.array_equal(got["environment_state"].reshape(cfg.n_objects, OBJECT_DIM), want["objects"])
    assert env.task_description == ref.task_description


def test_the_default_observation_is_unchanged():
    obs, _ = PushEnv().reset(seed=1)
    assert set(obs) == {"pixels", "objects", "agent", "instruction"}
    with pytest.raises(ValueError, match="obs_type='keypoints'"):
        PushEnv(obs_type="keypoints")


def test_vector_env_reads_the_limit_and_the_task_text():
    envs = gymnasium.vector.SyncVectorEnv([lambda: gymnasium.make("LangForcePush-v0", regime="ambiguous",
                                                                   obs_type="pixels_agent_pos")] * 3)
    obs, info = envs.reset(seed=[10, 11, 12])
    assert envs.call("_max_episode_steps") == (80, 80, 80)
    texts = envs.call("task_description")
    for s, text in zip((10, 11, 12), texts):  # each text is the one a single env of that seed draws
        single = PushEnv(regime="ambiguous")
        single.reset(seed=s)
        assert text == single.task_description and tokenize(text)
    assert obs["pixels"].shape == (3, 32, 32, 3) and list(info["is_success"]) == [False] * 3
    envs.close()


def test_record_episode_statistics_counts_the_steps():
    env = RecordEpisodeStatistics(gymnasium.make("LangForcePush-v0"))
    env.reset(seed=2)
    steps, done = 0, False
    while not done:
        _, reward, term, trunc, info = env.step(expert_action(env.unwrapped))
        steps, done = steps + 1, term or trunc
    assert info["episode"]["l"] == steps and info["episode"]["r"] == pytest.approx(1.0) and info["is_success"]

