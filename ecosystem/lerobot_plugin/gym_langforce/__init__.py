"""The pushing world as LeRobot's `--env.type=langforce` finds it: the package gym_<type>, which
registers `gym_langforce/<task>` with gymnasium (LeRobot's make_env imports it when the id is
missing).

    import gym_langforce, gymnasium
    env = gymnasium.make("gym_langforce/LangForcePush-v0", obs_type="environment_state_agent_pos")

The id is toy_env.PushEnv with the registry's TimeLimit of EnvConfig.max_steps (80), then
`TaskText` outermost. Why: LeRobot's eval loop asks the first env of its SyncVectorEnv, the wrapper
gymnasium.make returned, `hasattr(env, "task_description")` before it reads the instruction
(`add_envs_task`), and gymnasium 1.x wrappers do not forward attributes, so on toy_env's own
"LangForcePush-v0" the check is False and LeRobot hands the policy '' instead of the words.
TaskText answers `task_description` (the words) and `task` (the world's task index, PushEnv.task)
from the env inside; it changes nothing else.

It also puts the repository's root on sys.path (at the end: an installed package of the same name
wins, and then the import below fails naming it), since LeRobot's commands run from anywhere and the
world is the repository's toy_env.py. NOTE: so this package works only installed editable
(pip install -e ecosystem/lerobot_plugin), where this file stays inside the repository.
"""
import importlib.util
import os
import sys

import gymnasium

HERE = os.path.abspath(__file__)
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(HERE))))
TASK = "LangForcePush-v0"
ENV_ID = f"gym_langforce/{TASK}"


def _repository_on_path() -> None:
    if not os.path.isfile(os.path.join(ROOT, "toy_env.py")):
        raise ImportError(f"gym_langforce at {__file__} is not inside the LangForce repository (no "
                          f"toy_env.py in {ROOT}): install it editable, "
                          f"pip install -e ecosystem/lerobot_plugin")
    if ROOT not in sys.path:
        sys.path.append(ROOT)
    for name in ("toy_env", "ecosystem"):
        origin = importlib.util.find_spec(name).origin
        if not origin.startswith(ROOT + os.sep):
            raise ImportError(f"{name!r} resolves to {origin}, not the repository's {ROOT}: an "
                              f"installed package of that name shadows it")


_repository_on_path()
import toy_env  # noqa: E402  (after the path is set)


class TaskText(gymnasium.Wrapper):
    """The env with the instruction readable on the wrapper itself: `task_description` (the words)
    and `task` (the world's task index), as LeRobot's add_envs_task and
    check_env_attributes_and_types ask."""

    @property
    def task_description(self) -> str:
        return self.env.unwrapped.task_description

    @property
    def task(self) -> int:
        return self.env.unwrapped.task


if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point=toy_env.PushEnv,
                       max_episode_steps=toy_env.EnvConfig.max_steps,
                       additional_wrappers=(gymnasium.envs.registration.WrapperSpec(
                           "TaskText", f"{__name__}:TaskText", {}),))
