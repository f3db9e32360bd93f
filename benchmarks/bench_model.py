"""Parameter count and training-step time of the default policy in each mode (prints figures; not a test).

    python benchmarks/bench_model.py [--threads 1] [--batch 64] [--steps 20]
"""
import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from dit import DiTConfig  # noqa: E402
from langforce import MODES, LangForceConfig  # noqa: E402
from tiny_vlm import VLMConfig, build_policy  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(prog="bench_model.py", description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=1, help="torch threads (processes x threads <= cores)")
    p.add_argument("--batch", type=int, default=64, help="batch size B")
    p.add_argument("--steps", type=int, default=20, help="timed steps after 3 warm-up steps")
    args = p.parse_args(argv)
    for flag in ("threads", "batch", "steps"):  # an empty budget times nothing (and has no median)
        if getattr(args, flag) < 1:
            p.error(f"--{flag} must be >= 1, got {getattr(args, flag)}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    vlm, head = VLMConfig(vocab_size=20, max_instr_len=12), DiTConfig(state_dim=2, depth=2)
    B, L = args.batch, 12
    images = torch.rand(B, 3, vlm.image_size, vlm.image_size)
    mask = torch.arange(L)[None] < torch.randint(5, L + 1, (B, 1))
    ids = torch.randint(1, vlm.vocab_size, (B, L)).masked_fill(~mask, 0)
    actions, state = torch.rand(B, head.horizon, head.action_dim) * 2 - 1, torch.rand(B, 2) * 2 - 1
    print(f"threads {args.threads}, batch {B}, N_v {vlm.n_vision}, L {L}, K 8")
    for mode in MODES:
        policy = build_policy(vlm, LangForceConfig(mode=mode), head)
        opt = torch.optim.AdamW(policy.parameters(), lr=1e-3)
        times = []
        for i in range(args.steps + 3):
            t0 = time.perf_counter()
            loss = policy.loss(images, ids, mask, actions, state=state)["total"]
            opt.zero_grad()
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        policy.act(images, ids, mask, state=state)
        act = time.perf_counter() - t0
        times = sorted(times[3:])
        n = sum(p.numel() for p in policy.parameters())
        print(f"{mode:12s} {n / 1e3:7.1f}k params  train step median {1e3 * times[len(times) // 2]:6.1f} ms "
              f"(min {1e3 * times[0]:.1f})  act (4 Euler steps) {1e3 * act:.1f} ms")


if __name__ == "__main__":
    main()
