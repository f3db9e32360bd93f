"""The LeRobot plugin without LeRobot (ecosystem/lerobot_plugin): LeRobot's eval loop finds the instruction
on the world as its make_env builds it (its check reproduced, and shown failing on the plain registration),
the wrapper that makes it so changes nothing the world computes, the policy refuses a blank or unknown
instruction instead of acting, and the plugin is packaged as LeRobot's conventions ask. The same points
against the real LeRobot are tests/test_lerobot_installed.py's."""
import os
import sys
import tomllib

import gymnasium
import numpy as np
import pytest
import torch

import toy_env
import toy_scene
import train
from ecosystem import export
from runconfig import RunConfig
from test_layout import ECOSYSTEM

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PLUGIN = os.path.join(ROOT, "ecosystem", "lerobot_plugin")
sys.path.insert(0, PLUGIN)  # where the editable install puts it
import gym_langforce  # noqa: E402

CFG = RunConfig(mode="baseline", regime="ambiguous", steps=1, n_demos=4, ema=0.0)
KW = dict(obs_type="environment_state_agent_pos", regime="ambiguous")


def make_env_as_lerobot(gym_id: str, n: int, **kw) -> gymnasium.vector.SyncVectorEnv:
    """LeRobot 0.4.4's envs/factory.make_env for a registered id: a SyncVectorEnv of gymnasium.make(id,
    disable_env_checker=True, **gym_kwargs), autoreset SAME_STEP."""
    return gymnasium.vector.SyncVectorEnv(
        [lambda: gymnasium.make(gym_id, disable_env_checker=True, **kw) for _ in range(n)],
        autoreset_mode=gymnasium.vector.AutoresetMode.SAME_STEP)


def task_as_lerobot(env: gymnasium.vector.VectorEnv) -> list:
    """LeRobot 0.4.4's envs/utils.add_envs_task: task_description, else task, asked of env.envs[0] with
    hasattr, else '' for every env."""
    if hasattr(env.envs[0], "task_description"):
        return list(env.call("task_description"))
    if hasattr(env.envs[0], "task"):
        return list(env.call("task"))
    return [""] * env.num_envs


def test_lerobots_check_finds_the_words_on_the_plugins_world_and_not_on_the_plain_one():
    seeds = [3, 4, 5]
    words = []
    for s in seeds:  # what the world instructs, from the bare env
        env = toy_env.PushEnv(**KW)
        env.reset(seed=s)
        words.append(env.task_description)
    assert all(isinstance(w, str) and toy_scene.template_of(toy_scene.encode_instruction(w)) >= 0 for w in words)
    plain = make_env_as_lerobot("LangForcePush-v0", 3, **KW)
    plain.reset(seed=seeds)
    assert task_as_lerobot(plain) == ["", "", ""]  # the blank instruction LeRobot hands on
    env = make_env_as_lerobot(gym_langforce.ENV_ID, 3, **KW)
    env.reset(seed=seeds)
    assert task_as_lerobot(env) == words
    # LeRobot's check_env_attributes_and_types asks for both attributes
    assert hasattr(env.envs[0], "task_description") and hasattr(env.envs[0], "task")
    assert list(env.call("task")) == [e.unwrapped.task for e in env.envs]
    assert list(env.call("_max_episode_steps")) == [toy_env.EnvConfig.max_steps] * 3  # rollout's bound


@pytest.mark.parametrize("obs_type", ["environment_state_agent_pos", "pixels_agent_pos"])
def test_the_wrapper_changes_nothing_the_world_computes(obs_type):
    kw = dict(KW, obs_type=obs_type)
    a, b = make_env_as_lerobot("LangForcePush-v0", 2, **kw), make_env_as_lerobot(gym_langforce.ENV_ID, 2, **kw)
    oa, ia = a.reset(seed=[7, 8])
    ob, ib = b.reset(seed=[7, 8])
    rng = np.random.default_rng(0)
    for _ in range(toy_env.EnvConfig.max_steps + 5):  # past the step limit: autoreset included
        for k in oa:
            assert oa[k].dtype == ob[k].dtype and np.array_equal(oa[k], ob[k]), k
        assert ia.keys() == ib.keys() and all(str(ia[k]) == str(ib[k]) for k in ia)  # nested dicts too
        act = rng.uniform(-1, 1, (2, 2)).astype(np.float32)
        oa, ra, ta, tra, ia = a.step(act)
        ob, rb, tb, trb, ib = b.step(act)
        assert np.array_equal(ra, rb) and np.array_equal(ta, tb) and np.array_equal(tra, trb)


def test_the_policy_refuses_a_blank_or_unknown_instruction_instead_of_acting():
    p = export.LeRobotPolicy(train.make_policy(CFG), CFG)
    env = toy_env.PushEnv(CFG.env_config(), obs_type="environment_state_agent_pos")
    o, _ = env.reset(seed=1)
    batch = export.lerobot_batch(o, env.task_description)
    assert p.select_action(batch).shape == (1, 2)  # the world's own words: it acts
    for bad, why in (("", "is no instruction"), ("   ", "is no instruction"), (None, "is no instruction"),
                     ("red block to goal", "no instruction of the world"),
                     ("put the bowl on the plate", "words outside the vocabulary")):
        for act in (p.select_action, p.predict_action_chunk):
            p.reset()
            with pytest.raises(ValueError, match=f"the task {bad!r} .*{why}"):
                act({**batch, "task": [bad]})
    with pytest.raises(KeyError, match="needs 'task'"):
        p.select_action({k: v for k, v in batch.items() if k != "task"})
    # training refuses a blank task too, and takes in-vocabulary words off the templates (a dataset's own)
    train_batch = {**batch, "action": torch.zeros(1, CFG.horizon, 2), "task": [""]}
    with pytest.raises(ValueError, match="the task '' is no instruction"):
        p(train_batch)
    assert torch.isfinite(p({**train_batch, "task": ["red block to goal"]})[0])


def test_the_plugin_is_packaged_as_lerobots_commands_find_it():
    project = tomllib.load(open(os.path.join(PLUGIN, "pyproject.toml"), "rb"))
    name = project["project"]["name"]
    # utils/import_utils.register_third_party_plugins imports distributions by these prefixes
    assert name.startswith("lerobot_policy_") and name in project["tool"]["setuptools"]["packages"]
    names = set(project["tool"]["setuptools"]["packages"]) | set(project["tool"]["setuptools"]["py-modules"])
    for pkg in project["tool"]["setuptools"]["packages"]:
        assert os.path.isfile(os.path.join(PLUGIN, pkg, "__init__.py")), pkg
    for mod in project["tool"]["setuptools"]["py-modules"]:
        assert os.path.isfile(os.path.join(PLUGIN, f"{mod}.py")), mod
    import importlib.metadata
    installed = set(importlib.metadata.packages_distributions()) - names  # this venv may hold the plugin
    assert not names & (installed | ECOSYSTEM)
    # envs/configs.EnvConfig: package_name gym_<type>, gym_id <package_name>/<task>, for type "langforce"
    assert gym_langforce.ENV_ID == f"gym_{export.POLICY_TYPE}/{gym_langforce.TASK}" and "gym_langforce" in names


def test_the_docs_hold_the_command_lines_the_slow_test_runs():
    from test_lerobot_installed import DOC, doc_commands
    cmds = doc_commands()
    assert [c[0] for c in cmds] == ["pip", "lerobot-train", "lerobot-eval", "lerobot-eval", "lerobot-train"]
    assert "--policy.type=langforce" in cmds[1] and "--env.type=langforce" in cmds[2]
    assert cmds[3][1] == "--policy.path=runs/lerobot/exported" == cmds[4][1]
    # the install recipe: torch held at the CPU build, LeRobot and torchvision without their pins, and
    # the plugin (the block's pip command) installed before the .pth file that imports its module
    text = open(DOC).read()
    recipe = text[text.index("<!-- lerobot-install -->"):text.index("<!-- /lerobot-install -->")]
    steps = [ln.strip() for ln in recipe.splitlines()[1:] if ln.strip()]
    assert steps[1].endswith("pip install torch==2.13.0")
    assert steps[2].endswith("pip install --no-deps lerobot==0.4.4 torchvision==0.28.0")
    plugin = next(i for i, ln in enumerate(steps) if ln.endswith(" ".join(cmds[0][1:])))
    pth = next(i for i, ln in enumerate(steps) if "langforce_torchvision_ops" in ln)
    assert plugin < pth
    lines = open(os.path.join(PLUGIN, "requirements-lerobot.txt")).read().splitlines()
    pins = [ln.split("#")[0].strip() for ln in lines if ln.split("#")[0].strip()]
    assert "torch==2.13.0" in pins
    assert not [p for p in pins if p.startswith(("torchvision", "torchcodec", "av<", "av>", "lerobot"))]
