"""The exported policy as a policy type of LeRobot itself (optional: needs LeRobot installed).

    import ecosystem.lerobot_policy                      # registers the type "langforce" with LeRobot
    from lerobot.policies.factory import get_policy_class
    policy = get_policy_class("langforce").from_pretrained("exported/baseline_s0")

`LangForceConfig` is a PreTrainedConfig registered as "langforce" (the `type` in export.py's config.json): its
fields are those export.lerobot_config writes beyond PreTrainedConfig's own. `LangForcePolicy` is a
PreTrainedPolicy around export.LeRobotPolicy; LeRobot's factory finds it by the config's class name
(LangForceConfig -> LangForcePolicy, same module), and its pre/post processors from the folder's
policy_preprocessor.json / policy_postprocessor.json. model.safetensors holds the LangForcePolicy's own keys
(export.py writes them), so loading fills the inner policy. LeRobot's command-line tools import plugins only
from installed distributions named lerobot_policy_*; this repository is not one, so import this module in
Python first. Written against huggingface/lerobot v0.4.4 (docs/lerobot.md); not run here, where LeRobot cannot
be installed (tests/test_export.py skips its test without it).
"""
from dataclasses import dataclass, field

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.optim.optimizers import AdamWConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from safetensors.torch import load_model

import train
from runconfig import RunConfig
from ecosystem import export


@PreTrainedConfig.register_subclass(export.POLICY_TYPE)
@dataclass
class LangForceConfig(PreTrainedConfig):
    chunk_size: int = 8      # T, the actions of one chunk (RunConfig.horizon)
    n_action_steps: int = 4  # the actions of each chunk executed before the next
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {k: NormalizationMode(v) for k, v in export.NORMALIZATION.items()})
    langforce: dict = field(default_factory=dict)  # RunConfig.saved(): what the policy is built from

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
        want = export.policy_features(RunConfig(**self.langforce))
        got = ({k: {"type": f.type.value, "shape": list(f.shape)} for k, f in feats.items()}
               for feats in (self.input_features, self.output_features))
        if tuple(got) != want:
            raise ValueError(f"features {self.input_features}, {self.output_features}: the policy reads {want}")


class LangForcePolicy(PreTrainedPolicy):
    config_class = LangForceConfig
    name = export.POLICY_TYPE

    def __init__(self, config: LangForceConfig, **kwargs):
        super().__init__(config)
        cfg = RunConfig(**config.langforce)
        self.inner = export.LeRobotPolicy(train.make_policy(cfg, device=config.device), cfg)

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        load_model(model.inner.policy, model_file, strict=strict, device=map_location)
        return model

    def _save_pretrained(self, save_directory) -> None:
        export.export(self.inner.policy, self.inner.cfg, str(save_directory))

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
