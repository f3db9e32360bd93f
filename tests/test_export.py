"""export.py: the files round-trip the weights (the EMA's where kept, the tied embedding tied again); config.json
and the processor files carry LeRobot's fields (the literals below are read off huggingface/lerobot v0.4.4, commit
8fff0fde7c79f23a93d845d1a50e985de01f8b8a, not off export.py); the PreTrainedPolicy-style wrapper's loss, optimiser
groups and cameras; in a plain gymnasium loop it takes the batched evaluation's actions."""
import dataclasses
import json

import gymnasium
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import evaluate
from ecosystem import export
import toy_data
import toy_env
import toy_scene
import train
from runconfig import RunConfig

CFG = RunConfig(mode="baseline", regime="ambiguous", pretrain=False, steps=6, batch_size=8, n_demos=4,
                eval_episodes=1, cmi_scenes=0, ema=0.9)

# LeRobot's literals: configs/types.py (FeatureType, NormalizationMode), configs/policies.py (PreTrainedConfig's
# fields), utils/constants.py (the pipelines' default names), processor/*.py (the steps' registry names and
# get_config keys), processor/pipeline.py (the state file's name), normalize_processor.py (QUANTILES reads q01, q99)
FEATURE_TYPES = {"STATE", "VISUAL", "ENV", "ACTION", "REWARD", "LANGUAGE"}
NORMALIZATION_MODES = {"MIN_MAX", "MEAN_STD", "IDENTITY", "QUANTILES", "QUANTILE10"}
PRETRAINED_CONFIG_FIELDS = {"n_obs_steps", "input_features", "output_features", "device", "use_amp", "use_peft",
                            "push_to_hub", "repo_id", "private", "tags", "license", "pretrained_path"}
PREPROCESSOR_STEPS = ["rename_observations_processor", "to_batch_processor", "device_processor",
                      "normalizer_processor"]
POSTPROCESSOR_STEPS = ["unnormalizer_processor", "device_processor"]
STEP_CONFIG_KEYS = {"rename_observations_processor": {"rename_map"}, "to_batch_processor": set(),
                    "device_processor": {"device", "float_dtype"},
                    "normalizer_processor": {"eps", "features", "norm_map"},
                    "unnormalizer_processor": {"eps", "features", "norm_map"}}
STATS = {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
# Actions of two paths that run the same network on the same inputs differ only where float32 sums are taken in
# another order (another memory layout of the image, another kernel). Measured: 6e-8 (one ulp of values in
# [0.5, 1)) on another machine; the bound allows a hundred float32 ulps of the action scale (1), and is far below
# the env's resolution of an action (a pixel of the 32-pixel image is 0.06 in [-1, 1]).
ACTION_ATOL = 100 * float(np.finfo(np.float32).eps)


pytestmark = pytest.mark.usefixtures("in_tmp")


def test_export_of_a_checkpoint_holds_the_ema_weights_and_loads_back():
    train.train_policy(CFG, "run")
    ck = torch.load("run/checkpoint.pt", weights_only=True)
    export.export_checkpoint("run/checkpoint.pt", "out")
    assert json.load(open("out/config.json"))["langforce"] == json.loads(json.dumps(CFG.saved()))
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


@pytest.mark.parametrize("obs", ["objects", "pixels"])
def test_the_folder_holds_lerobots_policy_config_and_processors(obs):
    cfg = dataclasses.replace(CFG, obs=obs, steps=1)
    export.export(train.make_policy(cfg), cfg, "out")
    conf = json.load(open("out/config.json"))
    assert conf["type"] == "langforce" and set(conf) - {"type"} - PRETRAINED_CONFIG_FIELDS == {
        "normalization_mapping", "chunk_size", "n_action_steps", "langforce"}
    v = ("observation.environment_state", "ENV", [cfg.n_objects * toy_scene.OBJECT_DIM]) if obs == "objects" else \
        ("observation.image", "VISUAL", [3, 32, 32])  # LeRobot's dataset_to_policy_features: (h, w, c) -> (c, h, w)
    assert conf["input_features"] == {"observation.state": {"type": "STATE", "shape": [2]}, v[0]: {"type": v[1],
                                                                                                   "shape": v[2]}}
    assert conf["output_features"] == {"action": {"type": "ACTION", "shape": [2]}}
    assert set(conf["normalization_mapping"]) <= FEATURE_TYPES
    assert set(conf["normalization_mapping"].values()) <= NORMALIZATION_MODES
    assert (conf["chunk_size"], conf["n_action_steps"]) == (cfg.horizon, cfg.n_action_steps)
    # the statistics, against numpy over the very arrays the run trains on
    data = train.training_data(cfg)
    arrays = {"observation.state": data["agent"], "action": data["actions"][:, 0],
              "observation.environment_state": data["objects"].reshape(len(data["agent"]), -1),
              "observation.image": data["pixels"].reshape(-1, 3) / 255.0}
    for name, steps, features in (("policy_preprocessor", PREPROCESSOR_STEPS, {**conf["input_features"],
                                                                               **conf["output_features"]}),
                                  ("policy_postprocessor", POSTPROCESSOR_STEPS, conf["output_features"])):
        pipe = json.load(open(f"out/{name}.json"))
        assert pipe["name"] == name and [s["registry_name"] for s in pipe["steps"]] == steps
        for i, step in enumerate(pipe["steps"]):
            assert set(step["config"]) == STEP_CONFIG_KEYS[step["registry_name"]]
            if "normalizer" not in step["registry_name"]:
                assert "state_file" not in step
                continue
            assert step["config"]["features"] == features and step["config"]["norm_map"] == conf[
                "normalization_mapping"]
            assert step["state_file"] == f"{name}_step_{i}_{step['registry_name']}.safetensors"
            state = load_file(f"out/{step['state_file']}")
            assert set(state) == {f"{k}.{s}" for k in features for s in STATS}
            for k in features:
                x = arrays[k].astype(np.float64)
                for s, want in (("q01", np.quantile(x, 0.01, 0)), ("q99", np.quantile(x, 0.99, 0)),
                                ("mean", x.mean(0)), ("min", x.min(0))):
                    np.testing.assert_allclose(state[f"{k}.{s}"].numpy().ravel(), want, rtol=1e-6, atol=1e-7,
                                               err_msg=f"{k}.{s}")


def test_load_names_a_folder_without_the_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="model.safetensors|config.json"):
        export.load(str(tmp_path))


@pytest.mark.slow
@pytest.mark.parametrize("obs", ["objects", "pixels"])
def test_a_plain_gymnasium_loop_takes_the_batched_evaluations_actions(obs):
    """The batched evaluation of one scene alone, and a user's loop over gymnasium.make's env with the wrapper.

    The user's loop executes the evaluation's recorded actions (so both see the same observations, by
    construction: the env is deterministic), and at every step the wrapper's own action must be those within
    ACTION_ATOL: both draw the same noise (one generator, seeded alike, drawing chunks of the same shape) but
    may round differently, the wrapper taking LeRobot's contiguous image where evaluate permutes in place.
    Steps and success are then the evaluation's exactly, since the same actions ran."""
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
        want = np.concatenate(executed)
        o, info = env.reset(seed=toy_data.eval_seeds(base, 1)[0])
        lerobot_policy.reset(seed=base + toy_data.SEEDS["closed_loop_noise"])
        got, done = [], False
        while not done:
            got.append(lerobot_policy.select_action(export.lerobot_batch(o, env.unwrapped.task_description))[0])
            o, _, term, trunc, info = env.step(want[len(got) - 1])
            done = term or trunc
        assert len(got) == ref["steps"] and info["is_success"] == ref["success"]
        np.testing.assert_allclose(torch.stack(got).numpy(), want[:len(got)], rtol=0, atol=ACTION_ATOL)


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


def test_observation_types_and_cameras_reach_the_same_inputs():
    cfg = dataclasses.replace(CFG, ema=0.0, steps=1)
    p = export.LeRobotPolicy(train.make_policy(cfg), cfg)
    flat, dicts = (toy_env.PushEnv(cfg.env_config(), obs_type=t) for t in ("state", "environment_state_agent_pos"))
    a, b = export.lerobot_batch(flat.reset(seed=4)[0], flat.task_description), \
        export.lerobot_batch(dicts.reset(seed=4)[0], dicts.task_description)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a if k != "task") and a["task"] == b["task"]
    pixels = dataclasses.replace(cfg, obs="pixels")
    p = export.LeRobotPolicy(train.make_policy(pixels), pixels)
    env = toy_env.PushEnv(pixels.env_config(), obs_type="pixels_agent_pos")
    batch = export.lerobot_batch(env.reset(seed=4)[0], env.task_description)
    img = batch.pop("observation.image")
    assert img.is_contiguous() and torch.equal(img[0], torch.as_tensor(env._obs()["pixels"]).permute(2, 0, 1) / 255.0)
    x, *_ = p._inputs({**batch, "observation.images.top": img})
    assert torch.equal(x, img)
    with pytest.raises(KeyError, match="one camera"):
        p._inputs({**batch, "observation.images.top": img, "observation.images.wrist": img})
    with pytest.raises(ValueError, match=r"\['put', 'bowl', 'on', 'plate'\]; the vocabulary is"):
        p._inputs({**batch, "observation.image": img, "task": ["put the bowl on the plate"]})


@pytest.mark.parametrize("action", ["target", "delta"])
def test_forward_is_the_training_loss_of_a_lerobot_batch(action):
    cfg = dataclasses.replace(CFG, ema=0.0, steps=1, action=action)
    p = export.LeRobotPolicy(train.make_policy(cfg), cfg).train()
    data = train.training_data(cfg)
    idx = np.flatnonzero(data["action_is_pad"].any(1))[:3].tolist() + [0, 1]  # rows whose chunk runs past the end
    # the batch LeRobot's loader gives: chunks padded by repeating the episode's last frame, action_is_pad
    pad = torch.as_tensor(data["action_is_pad"][idx])
    last = np.array([data["actions"][i][~data["action_is_pad"][i]][-1] for i in idx])
    actions = torch.where(pad[..., None], torch.as_tensor(last)[:, None], torch.as_tensor(data["actions"][idx]))
    batch = {"observation.state": torch.as_tensor(data["agent"][idx]),
             "observation.environment_state": torch.as_tensor(data["objects"][idx]).flatten(1),
             "task": [toy_scene.detokenize(i) for i in data["instruction"][idx]], "action": actions,
             "action_is_pad": pad}
    torch.manual_seed(0)
    loss, terms = p(batch)
    x, ids, mask, state = toy_data.to_model_inputs(data["objects"][idx], data["instruction"][idx], data["agent"][idx])
    torch.manual_seed(0)
    want = p.policy.loss(x, ids, mask, torch.as_tensor(data["actions"][idx]), state=state)
    torch.testing.assert_close(loss, want["total"], rtol=0, atol=0)
    assert terms == {k: v.item() for k, v in want.items() if not torch.isnan(v)} and "total" in terms
    loss.backward()  # a loss to train on
    groups = p.get_optim_params()
    ids_ = [id(q) for g in groups for q in g["params"]]
    assert sorted(ids_) == sorted(id(q) for q in p.parameters()) and len(set(ids_)) == len(ids_)
    torch.optim.AdamW(groups)  # takes them as LeRobot's optimiser preset does


@pytest.mark.slow  # as every test that needs LeRobot (tests/test_lerobot_installed.py)
def test_the_lerobot_registration_needs_lerobot_itself():
    pytest.importorskip("lerobot.configs.policies", reason="LeRobot is not installed")
    import ecosystem.lerobot_policy  # noqa: F401  (registers the type)
    from lerobot.configs.policies import PreTrainedConfig
    assert "langforce" in PreTrainedConfig.get_known_choices()
