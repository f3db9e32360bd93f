"""The episodes a command shows after its runs: one scene side by side (the filmstrip) and --video's GIFs
(and mp4s as LeRobot's evaluation writes them, with PyAV installed).

The policies come back from their checkpoints through the caller's `load_policy` (train.load_policy), so
nothing here imports the training code.
"""
import dataclasses
import os

import evaluate
import toy_env
from ecosystem import lerobot_format
from machinery import report
from machinery.folders import run_folder

GIF_KEY = "dark disc: the agent; grey discs: the goal zones; the other disc: the cue mark on the floor"


def cue_said(ep: dict) -> str:
    return f"the cue says {ep['cue'][0]} block to {ep['cue'][1]} goal" if ep["cue"] else "no cue"


def write_videos(base, methods: list[str], seed: int, out: str, n: int, load_policy) -> None:
    """--video N: the first n closed-loop episodes of every split, of each method's run of `seed`, as GIFs
    in out/videos, played at the env's render_fps."""
    for m in methods:
        policy, cfg = load_policy(os.path.join(run_folder(dataclasses.replace(base, mode=m, seed=seed), out),
                                               "checkpoint.pt"))
        for split, i in ((s, i) for s in toy_env.SPLITS for i in range(n)):
            ep = evaluate.record_episode(policy, cfg, split, episode=i)
            report.gif([(f"{m}, seed {seed}", ep["frames"], ep["outcome"])], f'"{ep["words"]}"',
                       os.path.join(out, "videos", f"{m}_s{seed}_{split}_{i}.gif"),
                       toy_env.PushEnv.metadata["render_fps"], key=f"split {split}, episode {i}: {cue_said(ep)}")
            if lerobot_format.video_available():  # and as LeRobot's evaluation names its videos (PyAV, optional)
                mp4 = os.path.join(out, "videos", f"{m}_s{seed}_{split}", f"eval_episode_{i}.mp4")
                lerobot_format.write_mp4(ep["frames"], mp4, toy_env.PushEnv.metadata["render_fps"])
    gifs_only = "" if lerobot_format.video_available() else \
        f" (GIFs only; mp4s too after {lerobot_format.VIDEO_INSTALL})"
    print(f"wrote {n} episode(s) of each split of each method to {out}/videos{gifs_only}", flush=True)


def show_episodes(base, methods: list[str], seed: int, out: str, video: int, load_policy) -> None:
    """The filmstrip of one scene for the pair of methods that shows the regime's point (the collapse on
    ambiguous scenes, where the words are all there is; the shortcut on counterfactual ones), as a GIF too
    with --video, then --video's GIFs of every method."""
    pair, split = (("baseline", "vision_only"), "train") if base.regime == "ambiguous" else \
        (("baseline", "langforce"), "cf_both")
    if set(pair) <= set(methods):
        rows = []
        for m in pair:
            folder = run_folder(dataclasses.replace(base, mode=m, seed=seed), out)
            ep = evaluate.record_episode(*load_policy(os.path.join(folder, "checkpoint.pt")), split)
            rows.append((m, ep["frames"], ep["outcome"]))
        what = cue_said(ep) if split.startswith("cf_") else \
            f"regime {base.regime}: the cue {'tells' if base.regime == 'deterministic' else 'does not tell'} the task"
        report.filmstrip(rows, f'Episode of split {split}: the words say "{ep["words"]}"; {what}',
                         os.path.join(out, f"{split}_filmstrip.png"), key=ep["key"])
        if video:  # the same episode as a video, side by side
            report.gif(rows, f'the words: "{ep["words"]}"', os.path.join(out, f"{split}_side_by_side.gif"),
                       toy_env.PushEnv.metadata["render_fps"], key=f"split {split}, {what}\n{GIF_KEY}")
    if video:
        write_videos(base, methods, seed, out, video, load_policy)
