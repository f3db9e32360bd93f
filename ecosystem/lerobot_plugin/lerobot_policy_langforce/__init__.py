"""The LeRobot plugin of this project: LeRobot's command lines import every installed distribution
whose name starts with lerobot_policy_ (utils/import_utils.register_third_party_plugins) before they
parse their flags, and this one registers, by importing them, the policy type "langforce" and the env
type "langforce" (ecosystem/lerobot_policy.py) and the world gym_langforce/LangForcePush-v0
(gym_langforce).

    lerobot-train --policy.type=langforce --dataset.repo_id=local/push --dataset.root=DATASET ...
    lerobot-eval --policy.path=EXPORT --env.type=langforce ...

(docs/lerobot.md gives the full command lines.) NOTE: imported for what importing does; nothing here
is meant to be called.
"""
import gym_langforce  # first: the repository on sys.path, the world registered with gymnasium
from ecosystem import lerobot_policy  # the policy and the env config registered with LeRobot

__all__ = ["gym_langforce", "lerobot_policy"]
