"""Rollout videos: record_episode plays closed_loop's scene i, the GIF holds every frame at the env's fps,
and --video N writes N episodes of every split for each method."""
import dataclasses

import numpy as np
import pytest
from PIL import Image, ImageSequence

import evaluate
from ecosystem import lerobot_format
from machinery import flags, folders, report, videos
import toy_data
import toy_env
import train
from runconfig import RunConfig

CFG = RunConfig(mode="baseline", regime="ambiguous", pretrain=False, steps=2, batch_size=8, n_demos=4, eval_episodes=1,
                      cmi_scenes=0, render_size=64)


pytestmark = pytest.mark.usefixtures("in_tmp")


@pytest.fixture
def policy():
    return train.make_policy(CFG).eval()


def test_record_episode_i_starts_on_closed_loops_scene_i_and_runs_as_the_rollout(policy):
    for i in (0, 2):
        ep = videos.record_episode(policy, CFG, "train", episode=i)
        env = toy_env.PushEnv(CFG.env_config("train"), render_mode="rgb_array")
        env.reset(seed=toy_data.eval_seeds(0, 3)[i])
        assert np.array_equal(ep["frames"][0], env.render()) and ep["words"] == env.task_description
    # episode 0, alone with closed_loop's noise seed: as long as the batched rollout of that scene alone
    ref = evaluate.rollout(evaluate.policy_fn(policy, seed=toy_data.SEEDS["closed_loop_noise"]), CFG.env_config("train"),
                           n_episodes=1, n_action_steps=CFG.n_action_steps, obs=CFG.obs)[0]
    ep = videos.record_episode(policy, CFG, "train")
    assert len(ep["frames"]) - 1 == ref["steps"] and ep["info"]["success"] == ref["success"]
    with pytest.raises(ValueError, match="episode=-1"):
        videos.record_episode(policy, CFG, "train", episode=-1)


def test_the_gif_holds_every_frame_side_by_side_at_the_envs_fps(tmp_path):
    rng = np.random.default_rng(0)
    a = [np.full((64, 64, 3), c, np.uint8) for c in (0, 80, 160, 240)]       # 4 flat grey frames
    b = [rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)[:, :, [0, 0, 0]] for _ in range(2)]  # 2 grey noise
    fps = toy_env.PushEnv.metadata["render_fps"]
    path = report.gif([("left", a, "success"), ("right", b, "no task done")], "title", str(tmp_path / "x.gif"),
                      fps, key="a key\nline two")
    frames, durations = [], []
    for f in ImageSequence.Iterator(Image.open(path)):
        frames.append(np.asarray(f.convert("RGB")))
        durations.append(f.info["duration"])
    # a frame per step of the longer episode at 1 / fps, then its outcome held for a second (Pillow
    # writes identical frames once, for their summed duration)
    assert len(frames) == 4 and durations == [1000 // fps] * 3 + [1000 // fps * (1 + fps)]
    pad, head = 6, 2 * 16 + 6
    assert frames[0].shape[1] == 2 * 64 + 3 * pad
    for t in range(4):
        left = frames[t][head:head + 64, pad:pad + 64].astype(int)
        right = frames[t][head:head + 64, 2 * pad + 64:2 * pad + 128].astype(int)
        assert np.abs(left - a[t]).max() <= 2                              # greys survive the palette
        assert np.abs(right - b[min(t, 1)]).mean() <= 2                    # the shorter one holds its last frame


@pytest.mark.slow
def test_video_writes_n_episodes_of_every_split_for_each_method():
    out = "runs/v"
    for m in ("baseline", "vision_only"):
        cfg = dataclasses.replace(CFG, mode=m)
        train.train_policy(cfg, folders.run_folder(cfg, out))
    videos.write_videos(CFG, ["baseline", "vision_only"], 0, out, 1, train.load_policy)
    import glob
    got = sorted(glob.glob(f"{out}/videos/*.gif"))
    assert got == sorted(f"{out}/videos/{m}_s0_{s}_0.gif" for m in ("baseline", "vision_only") for s in toy_env.SPLITS)
    if lerobot_format.video_available():  # beside each GIF, the mp4 as LeRobot's evaluation names it: the same frames
        mp4s = sorted(glob.glob(f"{out}/videos/*/eval_episode_*.mp4"))
        assert mp4s == sorted(f"{out}/videos/{m}_s0_{s}/eval_episode_0.mp4" for m in ("baseline", "vision_only")
                              for s in toy_env.SPLITS)
        frames, times = lerobot_format.read_mp4(mp4s[0])
        assert frames.shape[1:] == (64, 64, 3) and np.allclose(times, np.arange(len(frames)) / 10)
    assert flags.parse_args(["--video", "2", "--out", out]).video == 2
