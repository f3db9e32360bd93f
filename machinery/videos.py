"""The episodes a command shows after its runs: one episode played and rendered frame by frame
(`record_episode`), one scene side by side (the filmstrip) and --video's GIFs (and mp4s as LeRobot's
evaluation writes them, with PyAV installed).

The policies come back from their checkpoints through the caller's `load_policy` (train.load_policy), so
nothing here imports the training code.
"""
import dataclasses
import os

import evaluate
import toy_data
import toy_env
import toy_scene
from ecosystem import lerobot_format
from machinery import report
from machinery.folders import run_folder

GIF_KEY = "dark disc: the agent; grey discs: the goal zones; the other disc: the cue mark on the floor"


def record_episode(policy, cfg, split: str, seed: int = toy_data.SEEDS["closed_loop"],
                   episode: int = 0, words: str | None = None) -> dict:
    """Closed-loop episode `episode` of `split` (0: the scene closed_loop starts with), rendered
    frame by frame: frames (render_size, render_size, 3) uint8, the last info, the instruction's
    words, the cue's task names (None without a cue), the outcome in words, the figures' key (each
    goal's name and place, the cue's place and colour) and the blocks' colours in slot order. The
    policy runs on this scene alone, with closed_loop's noise seed: the scene is closed_loop's, the
    noise draws are not (those are shared over its batch). `words` replaces the scene's instruction
    (any phrasing of the vocabulary; success is then judged on the task they name): ValueError
    naming an unknown word, or words that name no single block of the scene and goal."""
    if episode < 0:
        raise ValueError(f"episode={episode} must be >= 0")
    act = evaluate.policy_fn(policy, seed=seed + toy_data.SEEDS["closed_loop_noise"])
    env = toy_env.PushEnv(cfg.env_config(split), render_mode="rgb_array")
    scene = toy_data.eval_seeds(seed, episode + 1)[episode]
    obs, info = env.reset(seed=scene)
    if words is not None:
        try:
            ids = toy_scene.encode_instruction(words)
        except ValueError as e:
            raise ValueError(f"{e}; the vocabulary: {' '.join(toy_scene.VOCAB[1:])}") from None
        task = toy_scene.parse_instruction(ids, env.cfg, env.colours)
        if task < 0:
            raise ValueError(f"{words!r} names no single task of this scene: name one of its "
                             f"blocks ({', '.join(toy_scene.BLOCK_NAMES[c] for c in env.colours)}) "
                             f"and one goal ({', '.join(toy_scene.GOAL_NAMES[:env.cfg.n_goals])})")
        obs, info = env.reset(seed=scene, options={"task": task})
        # every later observation carries them too
        env.instruction, obs["instruction"] = ids, ids.copy()
    frames, done = [env.render()], False
    while not done:
        chunk = act(obs[cfg.obs][None], obs["agent"][None], obs["instruction"][None])[0]
        for a in chunk[:cfg.n_action_steps]:
            obs, _, term, trunc, info = env.step(a)
            frames.append(env.render())
            if (done := term or trunc):
                break
    names = env.task_names()
    cue = names[info["cue_task"]] if info["cue_task"] >= 0 else None
    done = info["satisfied"]
    outcome = "did the instructed task" if info["success"] else \
        "did another task: {} block to {} goal".format(*names[done]) \
        + (" (the cue's)" if done == info["cue_task"] else "") if done >= 0 else \
        f"no task done in {len(frames) - 1} steps"
    side = env.cfg.arena  # the key's positions as fractions of the frame's side (x right, y down)
    key = dict(goals=[(g, x / side, y / side)
                      for g, (x, y) in zip(toy_scene.GOAL_NAMES, env.goals)],
               cue=None if cue is None else (env.cue_pos[0] / side, env.cue_pos[1] / side,
                                             tuple(c / 255 for c in env.cue_colour)))
    return dict(frames=frames, info=info, words=toy_scene.detokenize(env.instruction), cue=cue,
                outcome=outcome, key=key, blocks=[toy_scene.BLOCK_NAMES[c] for c in env.colours])


def cue_said(ep: dict) -> str:
    return f"the cue says {ep['cue'][0]} block to {ep['cue'][1]} goal" if ep["cue"] else "no cue"


def write_videos(base, methods: list[str], seed: int, out: str, n: int, load_policy) -> None:
    """--video N: the first n closed-loop episodes of every split, of each method's run of `seed`, as GIFs
    in out/videos, played at the env's render_fps."""
    for m in methods:
        policy, cfg = load_policy(os.path.join(run_folder(dataclasses.replace(base, mode=m, seed=seed), out),
                                               "checkpoint.pt"))
        for split, i in ((s, i) for s in toy_env.SPLITS for i in range(n)):
            ep = record_episode(policy, cfg, split, episode=i)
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
    """The filmstrip of one scene for the methods that show the regime's point (the collapse on ambiguous
    scenes, where the words are all there is: the baseline, LangForce and vision-only; the shortcut on
    counterfactual ones), as a GIF too with --video, then --video's GIFs of every method."""
    shown, split = (("baseline", "langforce", "vision_only"), "train") if base.regime == "ambiguous" else \
        (("baseline", "langforce"), "cf_both")
    shown = [m for m in shown if m in methods]
    if len(shown) > 1:
        rows = []
        for m in shown:
            folder = run_folder(dataclasses.replace(base, mode=m, seed=seed), out)
            ep = record_episode(*load_policy(os.path.join(folder, "checkpoint.pt")), split)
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
