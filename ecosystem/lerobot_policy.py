"""This project as types of LeRobot itself (optional: needs LeRobot installed): the policy type
"langforce" and the env type "langforce".

    import ecosystem.lerobot_policy                      # registers both with LeRobot
    from lerobot.policies.factory import get_policy_class
    policy = get_policy_class("langforce").from_pretrained("exported/baseline_s0")

`LangForceConfig` is a PreTrainedConfig registered as "langforce" (the `type` in export.py's
config.json): its fields are those export.lerobot_config writes beyond PreTrainedConfig's own, the
run's RunConfig under `langforce`. `LangForcePolicy` is a PreTrainedPolicy around
export.LeRobotPolicy; LeRobot's factory finds it by the config's class name (LangForceConfig ->
LangForcePolicy, same module), and a new policy's pre/post processors by
`make_langforce_pre_post_processors` in this module (a loaded one's from the folder's
policy_preprocessor.json / policy_postprocessor.json). model.safetensors holds the LangForcePolicy's
own keys (export.py writes them, and so does `_save_pretrained`), so loading fills the inner policy.
Built, it checks that the features it reads are among LeRobot's (`validate_features`).
`LangForceEnv` is an EnvConfig registered as "langforce": `make_env` builds
gym_langforce/LangForcePush-v0 (package gym_langforce, ecosystem/lerobot_plugin) with its
gym_kwargs, the world's settings it names.

LeRobot's command lines import plugins only from installed distributions named lerobot_policy_*:
ecosystem/lerobot_plugin is one (docs/lerobot.md, "LeRobot's own commands"). Written against and run
with huggingface/lerobot v0.4.4 (tests/test_lerobot_installed.py, slow, which skips without it).
NOTE: LeRobot does not compare the env's world settings with the policy's; they must agree.
"""
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.optim.optimizers import AdamWConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.processor import (AddBatchDimensionProcessorStep, DeviceProcessorStep,
                               NormalizerProcessorStep, PolicyAction, PolicyProcessorPipeline,
                               RenameObservationsProcessorStep, UnnormalizerProcessorStep)
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from safetensors.torch import load_model, save_model

import toy_env
import toy_scene
import train
from runconfig import RunConfig
from ecosystem import export, lerobot_format


@PreTrainedConfig.register_subclass(export.POLICY_TYPE)
@dataclass
class LangForceConfig(PreTrainedConfig):
    chunk_size: int = 8      # T, the actions of one chunk (RunConfig.horizon)
    n_action_steps: int = 4  # the actions of each chunk executed before the next
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {k: NormalizationMode(v) for k, v in export.NORMALIZATION.items()})
    # RunConfig.saved(): what the policy is built from. On LeRobot's command line a JSON object,
    # e.g. --policy.langforce='{"mode": "langforce", "regime": "ambiguous"}'; RunConfig's defaults
    # elsewhere.
    langforce: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        super().__post_init__()
        cfg = RunConfig(**self.langforce)  # an unknown key is refused here, naming it
        if (self.chunk_size, self.n_action_steps) != (cfg.horizon, cfg.n_action_steps):
            raise ValueError(f"chunk_size={self.chunk_size}, n_action_steps={self.n_action_steps}: "
                             f"the policy's RunConfig has horizon={cfg.horizon}, n_action_steps="
                             f"{cfg.n_action_steps}; set them in --policy.langforce (the two pairs "
                             f"must agree)")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list:
        return list(range(self.chunk_size))  # a training sample's action: this frame's and the next T - 1

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=RunConfig(**self.langforce).lr, weight_decay=0.01)  # train.py's AdamW

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        """The features the policy reads (its RunConfig's, export.policy_features) must be among
        LeRobot's inputs with those types and shapes, and the action its output; a dataset's extra
        features (an image beside the object rows) are left unread. LangForcePolicy calls it, as
        LeRobot's own policies do."""
        def plain(feats: dict) -> dict:
            return {k: {"type": f.type.value, "shape": list(f.shape)} for k, f in feats.items()}
        reads, acts = export.policy_features(RunConfig(**self.langforce))
        have, out = plain(self.input_features), plain(self.output_features)
        wrong = sorted(k for k, v in reads.items() if have.get(k) != v)
        if wrong or out != acts:
            raise ValueError(f"input features {have}, output features {out}: the policy reads "
                             f"{reads} "
                             f"and writes {acts} ({wrong or 'action'} missing or of another shape; "
                             f"--policy.langforce sets the world it is built for)")


class LangForcePolicy(PreTrainedPolicy):
    config_class = LangForceConfig
    name = export.POLICY_TYPE

    def __init__(self, config: LangForceConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        cfg = RunConfig(**config.langforce)
        self.inner = export.LeRobotPolicy(train.make_policy(cfg, device=config.device), cfg)

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        load_model(model.inner.policy, model_file, strict=strict, device=map_location)
        return model

    def _save_pretrained(self, save_directory: Path) -> None:
        """config.json as LeRobot dumps it and the inner LangForcePolicy's weights under their own
        keys (what export.py writes, so either folder loads either way); LeRobot saves the
        processors itself."""
        self.config._save_pretrained(save_directory)
        save_model(self.inner.policy, str(Path(save_directory) / export.WEIGHTS))

    def get_optim_params(self):
        return self.inner.get_optim_params()

    def reset(self):
        self.inner.reset()

    def forward(self, batch):
        return self.inner(batch)

    def predict_action_chunk(self, batch, **kwargs):
        return self.inner.predict_action_chunk(batch)

    def select_action(self, batch, **kwargs):
        return self.inner.select_action(batch)


def make_langforce_pre_post_processors(config: LangForceConfig, dataset_stats: dict | None = None):
    """A new policy's pipelines, the steps export.py writes (LeRobot's factory calls this by the
    type's name for a policy type it does not know): rename, batch, device, normaliser;
    unnormaliser, device (cpu)."""
    features = {**config.input_features, **config.output_features}
    pre = [RenameObservationsProcessorStep(rename_map={}), AddBatchDimensionProcessorStep(),
           DeviceProcessorStep(device=config.device),
           NormalizerProcessorStep(features=features, norm_map=config.normalization_mapping,
                                   stats=dataset_stats, device=config.device)]
    post = [UnnormalizerProcessorStep(features=config.output_features,
                                      norm_map=config.normalization_mapping, stats=dataset_stats),
            DeviceProcessorStep(device="cpu")]
    return (PolicyProcessorPipeline[dict[str, Any], dict[str, Any]](steps=pre,
                                                                    name=export.PREPROCESSOR),
            PolicyProcessorPipeline[PolicyAction, PolicyAction](
                steps=post, name=export.POSTPROCESSOR, to_transition=policy_action_to_transition,
                to_output=transition_to_policy_action))


@EnvConfig.register_subclass("langforce")
@dataclass
class LangForceEnv(EnvConfig):
    """The pushing world for LeRobot's make_env: gym id gym_langforce/<task>, the package
    gym_langforce. The world's settings are toy_env.EnvConfig's of the same names; they must be the
    policy's (its config.json's "langforce" holds them), which LeRobot does not check. NOTE:
    render_mode "rgb_array", so that lerobot-eval's eval_episode_{n}.mp4 has frames (LeRobot's
    PushtEnv default too)."""
    task: str | None = "LangForcePush-v0"
    fps: int = toy_env.EnvConfig.control_hz
    episode_length: int = toy_env.EnvConfig.max_steps
    obs_type: str = "environment_state_agent_pos"  # or "pixels_agent_pos"
    render_mode: str = "rgb_array"
    regime: str = toy_env.EnvConfig.regime
    rho: float = toy_env.EnvConfig.rho
    action: str = toy_env.EnvConfig.action
    n_blocks: int = toy_env.EnvConfig.n_blocks
    n_goals: int = toy_env.EnvConfig.n_goals
    split: str = toy_env.EnvConfig.split
    image_size: int = toy_env.EnvConfig.image_size
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=lambda: {
        "action": "action", "agent_pos": "observation.state",
        "environment_state": "observation.environment_state", "pixels": lerobot_format.IMAGE_KEY})

    def __post_init__(self) -> None:
        world = toy_env.EnvConfig(**self.world())  # its checks name a bad setting
        self.features = {
            "action": PolicyFeature(type=FeatureType.ACTION, shape=(toy_env.ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(toy_env.AGENT_DIM,))}
        if self.obs_type == "environment_state_agent_pos":
            self.features["environment_state"] = PolicyFeature(
                type=FeatureType.ENV, shape=(world.n_objects * toy_scene.OBJECT_DIM,))
        elif self.obs_type == "pixels_agent_pos":
            self.features["pixels"] = PolicyFeature(type=FeatureType.VISUAL,
                                                    shape=(world.image_size, world.image_size, 3))
        else:
            raise ValueError(f"obs_type={self.obs_type!r}: LeRobot's preprocess_observation reads "
                             f"'environment_state_agent_pos' or 'pixels_agent_pos'")

    def world(self) -> dict:
        return dict(regime=self.regime, rho=self.rho, action=self.action, n_blocks=self.n_blocks,
                    n_goals=self.n_goals, split=self.split, image_size=self.image_size,
                    max_steps=self.episode_length)

    @property
    def gym_kwargs(self) -> dict:
        return {"obs_type": self.obs_type, "render_mode": self.render_mode,
                "max_episode_steps": self.episode_length, **self.world()}
