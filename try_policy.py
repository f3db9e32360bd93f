"""try_policy.py: a trained policy on a scene, with the words you type.

    python try_policy.py runs/ambiguous/baseline_s0/checkpoint.pt \
        "push the blue block to the left goal"
    python try_policy.py EXPORTED_FOLDER \
        "slide the red block all the way into the right zone" --scene 3

Any phrasing the vocabulary allows (an unknown word is refused, and the vocabulary listed); the
words must name one block of the scene (by its colour) and one goal. The policy acts in closed loop
on the scene (`--scene` N: the N-th scene of the evaluation's fixed set, `--split` which split's),
exactly as videos.record_episode plays it; the command prints the scene and what the policy did,
and writes the rollout as a GIF. A policy is a run's checkpoint.pt (train.py writes one per run) or
a folder that ecosystem/export.py wrote.
"""
import argparse
import os
import sys

import torch

import toy_env
import toy_scene
from ecosystem import export
from machinery import report, videos
from train import load_policy


def load(path: str):
    """(policy, RunConfig) of a checkpoint.pt or of an exported folder."""
    if os.path.isdir(path):
        return export.load(path)
    if os.path.isfile(path):
        return load_policy(path)
    raise FileNotFoundError(f"{path}: neither a run's checkpoint.pt nor a folder written by "
                            "ecosystem/export.py")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="try_policy.py", description=__doc__.split("\n\n")[0])
    p.add_argument("policy", help="a run's checkpoint.pt, or a folder ecosystem/export.py wrote")
    p.add_argument("words", help=f"the instruction, e.g. \"push the blue block to the left goal\" "
                                 f"(words: {' '.join(toy_scene.VOCAB[1:])})")
    p.add_argument("--scene", type=int, default=0,
                   help="which scene of the evaluation's fixed set (0, 1, ...)")
    p.add_argument("--split", default="train",
                   help=f"the split the scene comes from, one of "
                        f"{', '.join(toy_env.SPLITS + toy_env.HELD_OUT_SPLITS)}")
    p.add_argument("--out", default="try_policy.gif", help="the GIF of the rollout")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    try:
        policy, cfg = load(args.policy)
        cfg.env_config(args.split)  # a split this world does not have is refused here
        ep = videos.record_episode(policy, cfg, args.split, episode=args.scene, words=args.words)
    except (ValueError, FileNotFoundError) as e:
        p.error(str(e))
    print(f"scene {args.scene} of split {args.split}: blocks {', '.join(ep['blocks'])}; the words: "
          f"\"{ep['words']}\""
          + (f"; the cue says {' block to '.join(ep['cue'])} goal" if ep["cue"] else ""))
    print(f"the policy {ep['outcome']} in {len(ep['frames']) - 1} steps "
          f"(success {ep['info']['success']})")
    report.gif([(cfg.mode, ep["frames"], ep["outcome"])], f'"{ep["words"]}"', args.out,
               toy_env.PushEnv.metadata["render_fps"])
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
