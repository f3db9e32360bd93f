"""The tier that runs against the real LeRobot (0.4.4, installed as docs/lerobot.md's recipe says, with
`pip install -e ecosystem/lerobot_plugin`); every test skips, saying so, where LeRobot is not installed.
What the other tests check against literals read off LeRobot's source, these check against LeRobot's
own code: its make_env and add_envs_task hand the policy the world's words, and its eval rollout hands
them on; its loader and factory take our export and act as export.LeRobotPolicy does; its statistics
are what docs/lerobot.md says (count-weighted quantiles, an image std from wrapped uint8 squares), and its
own dataset writer's stats.json on our frames is what those two make of them; the command lines of
docs/lerobot.md run as written. NOTE: the whole file is of the slow tier (`python -m pytest -m slow`),
as the tests needing LeRobot are; in the main environment, without LeRobot, each skips."""
import io
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

import toy_data
import toy_env
import toy_scene
import train
from ecosystem import export, lerobot_format
from runconfig import RunConfig

pytestmark = pytest.mark.slow

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOC = os.path.join(ROOT, "docs", "lerobot.md")
CFG = RunConfig(mode="baseline", regime="ambiguous", steps=1, n_demos=4, ema=0.0)
COMMANDS = ("pip ", "lerobot-train ", "lerobot-eval ")


def doc_lines() -> list[str]:
    """Every line of docs/lerobot.md's "LeRobot's own commands" block, in order, backslash continuations
    joined as a shell joins them."""
    text = open(DOC).read()
    block = text[text.index("<!-- lerobot-commands -->"):text.index("<!-- /lerobot-commands -->")]
    lines = (ln.strip() for ln in re.sub(r"\\\n\s*", "", block).splitlines()[1:])
    return [ln for ln in lines if ln]


def doc_commands() -> list[list[str]]:
    """The pip and LeRobot command lines of that block, in order, split as a shell would."""
    return [shlex.split(line) for line in doc_lines() if line.startswith(COMMANDS)]


def words_of(seeds: list[int]) -> list[str]:
    """The instructions of the bare world (no LeRobot, no wrapper) reset with `seeds`."""
    words = []
    for s in seeds:
        bare = toy_env.PushEnv(regime="ambiguous")
        bare.reset(seed=s)
        words.append(bare.task_description)
    return words


def lerobot():
    pytest.importorskip("lerobot", reason="LeRobot is not installed (docs/lerobot.md: the install recipe)")
    pytest.importorskip("lerobot_policy_langforce",
                        reason="the plugin is not installed (pip install -e ecosystem/lerobot_plugin)")


def test_make_env_and_add_envs_task_hand_on_the_worlds_words():
    lerobot()
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import add_envs_task, check_env_attributes_and_types, preprocess_observation
    from ecosystem.lerobot_policy import LangForceEnv
    env = make_env(LangForceEnv(regime="ambiguous"), n_envs=2)["langforce"][0]
    obs, _ = env.reset(seed=[3, 4])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # its "does not have 'task_description' and 'task'" warning
        check_env_attributes_and_types(env)
    got = add_envs_task(env, preprocess_observation(obs))
    assert got["task"] == words_of([3, 4]) and all(got["task"])
    assert got["observation.environment_state"].shape == (2, toy_env.EnvConfig().n_objects * toy_scene.OBJECT_DIM)


def test_lerobots_eval_rollout_hands_the_policy_its_instruction(tmp_path, monkeypatch):
    lerobot()
    monkeypatch.chdir(tmp_path)
    from lerobot.envs.factory import make_env, make_env_pre_post_processors
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.scripts.lerobot_eval import rollout
    from ecosystem.lerobot_policy import LangForceEnv
    export.export(train.make_policy(CFG), CFG, "out")
    policy = get_policy_class("langforce").from_pretrained("out")
    seen = []
    inner = policy.inner.select_action
    monkeypatch.setattr(policy.inner, "select_action", lambda b: seen.append(list(b["task"])) or inner(b))
    env_cfg = LangForceEnv(regime="ambiguous", episode_length=6)
    env = make_env(env_cfg, n_envs=2)["langforce"][0]
    pre, post = make_pre_post_processors(policy.config, pretrained_path="out")
    env_pre, env_post = make_env_pre_post_processors(env_cfg, policy.config)
    rollout(env, policy, env_pre, env_post, pre, post, seeds=[3, 4])
    assert seen and seen[0] == words_of([3, 4])


def test_lerobots_loader_and_factory_act_as_the_wrapper_does(tmp_path, monkeypatch):
    lerobot()
    monkeypatch.chdir(tmp_path)
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.utils import preprocess_observation
    from lerobot.policies.factory import get_policy_class, make_policy, make_pre_post_processors
    from ecosystem.lerobot_policy import LangForceEnv
    export.export(train.make_policy(CFG), CFG, "out")
    conf = PreTrainedConfig.from_pretrained("out")
    conf.pretrained_path = "out"
    made = make_policy(conf, env_cfg=LangForceEnv(regime="ambiguous"))
    loaded = get_policy_class("langforce").from_pretrained("out")
    ours = export.LeRobotPolicy.from_pretrained("out")
    pre, post = make_pre_post_processors(loaded.config, pretrained_path="out")
    env = toy_env.PushEnv(CFG.env_config(), obs_type="environment_state_agent_pos")
    o, _ = env.reset(seed=2)
    batch = {**preprocess_observation({k: v[None] for k, v in o.items()}), "task": [env.task_description]}
    want = ours.select_action(export.lerobot_batch(o, env.task_description))
    for p in (made, loaded):
        p.reset()
        p.inner.reset(seed=ours.generator.initial_seed())
        torch.testing.assert_close(post(p.select_action(pre(dict(batch)))), want, rtol=0, atol=0)
    with pytest.raises(ValueError, match="the task '' is no instruction"):
        loaded.select_action(pre({**batch, "task": [""]}))


def test_the_policy_refuses_features_it_cannot_read_and_leaves_extra_ones_unread():
    lerobot()
    from lerobot.configs.types import FeatureType, PolicyFeature
    from ecosystem.lerobot_policy import LangForceConfig, LangForcePolicy
    n = CFG.n_objects * toy_scene.OBJECT_DIM
    feats = {"observation.state": PolicyFeature(FeatureType.STATE, (toy_env.AGENT_DIM,)),
             "observation.environment_state": PolicyFeature(FeatureType.ENV, (n,)),
             "observation.image": PolicyFeature(FeatureType.VISUAL, (3, 32, 32))}  # as a dataset's
    act = {"action": PolicyFeature(FeatureType.ACTION, (toy_env.ACTION_DIM,))}
    conf = LangForceConfig(langforce=CFG.saved(), input_features=feats, output_features=act)
    assert LangForcePolicy(conf).inner.cfg == CFG  # the image beside the object rows: left unread
    for bad in ({**feats, "observation.environment_state": PolicyFeature(FeatureType.ENV, (n - 11,))},
                {k: v for k, v in feats.items() if k != "observation.environment_state"}):
        conf.input_features = bad
        with pytest.raises(ValueError, match=r"\['observation.environment_state'\] missing or of another"):
            LangForcePolicy(conf)


def test_lerobots_aggregate_takes_the_count_weighted_mean_of_episode_quantiles():
    lerobot()
    from lerobot.datasets.compute_stats import aggregate_feature_stats, get_feature_stats
    rng = np.random.default_rng(0)
    eps = [rng.normal(m, 1, (n, 2)) for m, n in ((0.0, 40), (5.0, 10))]
    stats = [get_feature_stats(x, axis=0, keepdims=False) for x in eps]
    agg = aggregate_feature_stats(stats)
    n = np.array([len(x) for x in eps], float)
    for q in ("q01", "q10", "q50", "q90", "q99"):
        np.testing.assert_allclose(agg[q], (np.stack([s[q] for s in stats]) * n[:, None]).sum(0) / n.sum())
    # not the envelope, and not the pooled data's quantiles
    assert np.all(agg["q01"] > np.minimum(stats[0]["q01"], stats[1]["q01"]))
    assert np.abs(agg["q90"] - np.quantile(np.concatenate(eps), 0.9, 0)).max() > 0.5


def test_lerobots_image_std_of_uint8_frames_wraps_and_ours_is_numpys():
    """LeRobot 0.4.4's RunningQuantileStats squares the frames in their own dtype; uint8 squares wrap mod
    256, so its image std is wrong while mean, min, max and the histogram quantiles are right."""
    lerobot()
    from lerobot.datasets.compute_stats import get_feature_stats
    from ecosystem import lerobot_format
    frames = np.stack([toy_env.PushEnv(regime="ambiguous").reset(seed=s)[0]["pixels"] for s in range(30)])
    chw = frames.transpose(0, 3, 1, 2)                                                   # (30, 3, H, W) uint8
    theirs = {k: np.ravel(v) / 255 for k, v in get_feature_stats(chw, (0, 2, 3), True).items() if k != "count"}
    exact = frames.reshape(-1, 3) / 255.0
    ours = lerobot_format._stats(frames, image=True)  # what stats.json and the export's normalisers hold
    np.testing.assert_allclose(theirs["mean"], exact.mean(0), rtol=1e-9)
    np.testing.assert_allclose(np.ravel(ours["std"]), exact.std(0), rtol=1e-12)
    assert np.abs(theirs["std"] - exact.std(0)).max() > 0.05  # the wrapped squares
    floats = {k: np.ravel(v) / 255 for k, v in get_feature_stats(chw.astype(np.float64), (0, 2, 3), True).items()
              if k != "count"}
    np.testing.assert_allclose(floats["std"], exact.std(0), rtol=1e-9)  # the same code on floats is right
    for q in ("q01", "q50", "q99"):  # histogram estimates: within a bin of 5000 over [0, 1], plus a grey level
        np.testing.assert_allclose(theirs[q], np.quantile(exact, int(q[1:]) / 100, 0), atol=1 / 5000 + 1 / 255)


def frames_of(root) -> dict:
    """Our folder's frames as arrays, read off its files (the data parquet, the PNGs, tasks.parquet)."""
    import pyarrow.parquet as pq
    from PIL import Image
    t = pq.read_table(os.path.join(root, "data/chunk-000/file-000.parquet")).to_pydict()
    tasks = pq.read_table(os.path.join(root, "meta/tasks.parquet")).to_pydict()
    text = dict(zip(tasks["task_index"], tasks["task"]))
    out = {k: np.asarray(t[k], np.float32) for k in ("action", "observation.state",
                                                    "observation.environment_state")}
    out[lerobot_format.IMAGE_KEY] = np.stack([np.asarray(Image.open(io.BytesIO(im["bytes"])))
                                              for im in t[lerobot_format.IMAGE_KEY]])
    out["episode_index"] = np.asarray(t["episode_index"])
    out["task"] = [text[i] for i in t["task_index"]]
    return out


def write_as_lerobot(frames: dict, info: dict, root) -> None:
    """The same frames through LeRobot's own writer: create, add_frame, save_episode, finalize."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    keys = ("action", "observation.state", "observation.environment_state", lerobot_format.IMAGE_KEY)
    feats = {k: {**info["features"][k], "shape": tuple(info["features"][k]["shape"])} for k in keys}
    ds = LeRobotDataset.create("local/theirs", fps=info["fps"], features=feats, root=root,
                               use_videos=False)
    for e in np.unique(frames["episode_index"]):
        for i in np.flatnonzero(frames["episode_index"] == e):
            ds.add_frame({**{k: frames[k][i] for k in keys}, "task": frames["task"][i]})
        ds.save_episode()
    ds.finalize()


def test_lerobots_own_writer_on_our_frames_stores_what_its_two_steps_make_of_them(tmp_path):
    """LeRobot's reader gives our folder's frames. For the same frames LeRobot's writer and ours store the same min, max, mean and count. Its std is
    each episode's E[x^2] - E[x]^2 in the frames' dtype (uint8 squares wrap mod 256: the image std is
    wrong; float32 cancels: a constant column gets up to 4e-4), pooled exactly; ours numpy's. Its
    quantiles are the count-weighted mean of each episode's inverse-CDF quantile (within a histogram
    bin), ours the dataset's own (np.quantile). Each side computed here with numpy alone."""
    lerobot()
    cfg = toy_env.EnvConfig(regime="ambiguous")
    ours = lerobot_format.write_dataset(toy_data.generate_dataset(cfg, 3, 8, cache_dir=str(tmp_path)),
                                        cfg, tmp_path / "ours")
    frames = frames_of(ours)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    read = LeRobotDataset("local/ours", root=ours)  # LeRobot's reader on our folder: the same frames
    for i in (0, len(read) // 2, len(read) - 1):
        item = read[i]
        for k in ("action", "observation.state", "observation.environment_state"):
            np.testing.assert_array_equal(item[k].numpy(), frames[k][i], err_msg=k)
        image = (item[lerobot_format.IMAGE_KEY] * 255).round().byte().permute(1, 2, 0).numpy()
        np.testing.assert_array_equal(image, frames[lerobot_format.IMAGE_KEY][i])
        assert item["task"] == frames["task"][i]
    write_as_lerobot(frames, json.load(open(ours / "meta/info.json")), tmp_path / "theirs")
    a, b = (json.load(open(r / "meta/stats.json")) for r in (ours, tmp_path / "theirs"))
    eps = [frames["episode_index"] == e for e in np.unique(frames["episode_index"])]
    n = np.array([m.sum() for m in eps], float)  # LeRobot's count: frames, for images too
    worst, std_gap = {}, {}
    for key in ("action", "observation.state", "observation.environment_state",
                lerobot_format.IMAGE_KEY):
        image = key == lerobot_format.IMAGE_KEY
        x = frames[key].reshape(-1, 3) if image else frames[key].astype(np.float64)
        # each episode's values, uint8 pixels or float32 vectors, as LeRobot's writer hands them on
        per = [frames[key][m].reshape(-1, 3) if image else frames[key][m] for m in eps]
        scale = 255.0 if image else 1.0
        A, B = ({s: np.ravel(st[key][s]) for s in st[key]} for st in (a, b))
        for s in ("min", "max", "mean"):
            np.testing.assert_allclose(B[s], A[s], rtol=1e-6, atol=1e-6, err_msg=f"{key} {s}")
        assert A["count"] == B["count"] == [len(frames["task"])]
        np.testing.assert_allclose(A["std"], x.std(0) / scale, rtol=1e-9)
        # LeRobot's per-episode variance E[x^2] - E[x]^2 in the frames' own dtype (uint8 squares wrap
        # mod 256; float32 cancels), then its parallel pooling over episodes, in float64
        m = np.array([p.mean(0) for p in per], np.float64)
        var = np.array([np.maximum(0, (p ** 2).mean(0) - p.mean(0) ** 2) for p in per], np.float64)
        pooled = m.T @ n / n.sum()
        theirs = np.sqrt(((var + (m - pooled) ** 2).T @ n) / n.sum()) / scale
        np.testing.assert_allclose(B["std"], theirs, rtol=1e-5, atol=1e-7, err_msg=f"{key} std")
        std_gap[key] = float(np.abs(A["std"] - B["std"]).max())
        for q in lerobot_format.QUANTILES:
            s = f"q{int(q * 100):02d}"
            np.testing.assert_allclose(A[s], np.quantile(x, q, axis=0) / scale, rtol=1e-9)
            est = np.array([np.quantile(p.astype(np.float64), q, axis=0, method="inverted_cdf")
                            for p in per])
            width = np.array([(p.max(0) - p.min(0)) / 5000.0 for p in per]).T @ n / n.sum()
            assert np.all(np.abs(B[s] - est.T @ n / n.sum() / scale) <= (width + 1e-6) / scale), s
            worst[key] = max(worst.get(key, 0.0), float(np.abs(A[s] - B[s]).max()))
    print("largest difference, theirs against ours: quantiles", worst, "std", std_gap)
    assert std_gap[lerobot_format.IMAGE_KEY] > 0.1 and max(worst.values()) > 0.1  # as the docs say


def test_the_docs_command_lines_train_evaluate_and_find_the_world(tmp_path):
    """docs/lerobot.md's block as written, in a folder of its own standing for the repository's root
    (PYTHONPATH the repository, RUN a 6-step run of train.py): the plugin's pip command (checked as
    installed: it is what made this tier run), the dataset, lerobot-train of a new policy, lerobot-eval of
    its checkpoint and of export.py's folder, lerobot-train from that folder. Each exits 0, no LeRobot warning of a missing instruction
    (and the policy refuses a blank one), and each leaves what the docs say: the checkpoint, eval_info.json
    over the episodes, the eval videos (H.264, yuv420p)."""
    lerobot()
    import av
    import importlib.metadata
    lines = doc_lines()
    cmds = doc_commands()
    assert cmds[0] == ["pip", "install", "--no-deps", "-e", "ecosystem/lerobot_plugin"]
    assert importlib.metadata.distribution("lerobot_policy_langforce").metadata["Name"].startswith(
        "lerobot_policy_")
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled",
               PYTHONPATH=ROOT, OMP_NUM_THREADS="1")
    run_cfg = RunConfig(mode="baseline", regime="ambiguous", pretrain=False, steps=6, batch_size=8,
                        n_demos=4, eval_episodes=1, cmi_scenes=0)
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        train.train_policy(run_cfg, "run")
    finally:
        os.chdir(cwd)
    bindir = os.path.dirname(sys.executable)
    for line in lines[1:]:
        cmd = shlex.split(line.replace("RUN/", "run/"))
        if cmd[0] == "python":
            cmd[0] = sys.executable
        else:
            assert cmd[0] in ("lerobot-train", "lerobot-eval"), line
            cmd[0] = os.path.join(bindir, cmd[0])
        run = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True)
        assert run.returncode == 0, f"{line}\n{run.stderr[-3000:]}"
        assert "does not have 'task_description'" not in run.stderr + run.stdout, line
    out = tmp_path / "runs/lerobot"
    for folder in ("train", "finetune"):
        assert (out / folder / "checkpoints/last/pretrained_model/model.safetensors").is_file()
    for folder in ("eval", "eval_export"):
        info = json.load(open(out / folder / "eval_info.json"))
        assert info["overall"]["n_episodes"] == 2, info["overall"]
        videos = sorted((out / folder / "videos/langforce_0").iterdir())
        assert [v.name for v in videos] == ["eval_episode_0.mp4", "eval_episode_1.mp4"]
        with av.open(str(videos[0])) as c:
            s = c.streams.video[0]
            assert (s.codec_context.name, s.codec_context.pix_fmt) == ("h264", "yuv420p")
            assert sum(1 for _ in c.decode(s)) > 0
    shutil.rmtree(tmp_path / "runs")
