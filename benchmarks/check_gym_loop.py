"""The batched evaluation against a plain gymnasium loop, for one trained policy (prints figures; not a test).

    python benchmarks/check_gym_loop.py runs/ambiguous/ambiguous_rho0/baseline_s0 [--episodes 100]

evaluate.rollout steps many envs in lockstep and feeds the policy batches; a user's loop makes one env with
gymnasium.make("LangForcePush-v0", ...) and calls the policy's `act` on one observation at a time. Both
must give the same success rate, or the batched figures would drift from what the env does. The loop runs
on scenes the evaluation never uses (toy_data.SEEDS['gym_loop_check']), the batched
evaluation on the same scenes and on its usual ones, each with a 95% Wilson interval: the three should
overlap. Sampling noise differs between the two paths (one generator draws for a batch, the other for one
observation), so they agree in distribution, not episode by episode.
"""
import argparse
import math
import os
import sys

import gymnasium
import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import toy_data  # noqa: E402
from evaluate import policy_fn, rollout  # noqa: E402
from toy_data import to_model_inputs  # noqa: E402
from runconfig import RunConfig  # noqa: E402
from train import load_policy  # noqa: E402

UNUSED_BASE = toy_data.SEEDS["gym_loop_check"]  # a base seed of toy_data.eval_seeds that no measure uses


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    p, d = k / n, 1 + z * z / n
    mid, half = (p + z * z / (2 * n)) / d, z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, mid - half), min(1.0, mid + half)


def gym_loop(policy, cfg: RunConfig, seeds: list[int]) -> list[bool]:
    """One env, one observation at a time, the way a gymnasium user would run the policy."""
    env = gymnasium.make("LangForcePush-v0", **vars(cfg.env_config()) | dict(split="train"))
    gen, out = torch.Generator().manual_seed(0), []
    for s in seeds:
        obs, info = env.reset(seed=s)
        done = False
        while not done:
            x, ids, mask, state = to_model_inputs(obs[cfg.obs][None], obs["instruction"][None], obs["agent"][None])
            chunk = policy.act(x, ids, mask, state=state, generator=gen)[0].numpy()
            for a in chunk[:cfg.n_action_steps]:
                obs, _, term, trunc, info = env.step(a)
                if (done := term or trunc):
                    break
        out.append(bool(info["success"]))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(prog="check_gym_loop.py", description=__doc__.split("\n")[0])
    p.add_argument("run", help="a run folder of train.py (holds checkpoint.pt)")
    p.add_argument("--episodes", type=int, default=100, help="episodes per measurement")
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    path = os.path.join(args.run, "checkpoint.pt")
    if not os.path.exists(path):
        p.error(f"no checkpoint.pt in {args.run!r}")
    torch.set_num_threads(1)
    try:
        policy, cfg = load_policy(path)
    except ValueError as e:
        p.error(str(e))
    seeds = toy_data.eval_seeds(UNUSED_BASE, args.episodes)
    rows = [("gymnasium loop, unused scenes", gym_loop(policy, cfg, seeds))]
    for name, base in (("batched evaluate, same scenes", UNUSED_BASE), ("batched evaluate, its own scenes", 0)):
        ep = rollout(policy_fn(policy, seed=1), cfg.env_config("train"), args.episodes, seed=base,
                     n_action_steps=cfg.n_action_steps, obs=cfg.obs)
        rows.append((name, [e["success"] for e in ep]))
    print(f"{cfg.name} ({cfg.regime}), {args.episodes} episodes each:")
    for name, ok in rows:
        lo, hi = wilson(sum(ok), len(ok))
        print(f"  {name:34s} success {np.mean(ok):.2f}  95% interval [{lo:.2f}, {hi:.2f}]")
    intervals = [wilson(sum(ok), len(ok)) for _, ok in rows]
    overlap = max(lo for lo, _ in intervals) <= min(hi for _, hi in intervals)
    print(f"  the intervals {'overlap' if overlap else 'DO NOT overlap: the batched evaluation drifts from the env'}")


if __name__ == "__main__":
    main()
