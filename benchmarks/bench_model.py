"""What a training step and an action cost, per mode: time, FLOPs, the LangForce / baseline ratios and the
fraction of this machine's fp32 matmul peak (prints figures and whether each goal is met; not a test).

    python benchmarks/bench_model.py [--threads 1] [--batch 64] [--steps 20] [--skip-processes]

Two configurations, the same random batch for every mode:
- main  the main job's policy (runconfig.RunConfig defaults: object tokens, N_v = 6, D = 64, 2 layers, batch 64);
- vlm   a VLM's proportions: N_v = 128 vision tokens against K + L = 8 + 12, and a stand-in VLM (D = 256,
        4 layers) whose FLOPs are many times the head's, as a 4B VLM's are against a 100M head.
Per mode: the median time of a training step (loss, backward, AdamW) and of `act` (one backbone pass, 4
Euler steps of the head), and the FLOPs of the step's forward and backward counted by
torch.utils.flop_counter.FlopCounterMode (matmuls, convolutions and attention; elementwise work is not
counted), split into backbone and head. "langforce-2pass" is LangForce with LangForceConfig.shared_prefix
False, the two full backbone passes of the reference (and of the public code).

The arithmetic behind the goals: LangForce's extra work over the "queries" mode is the prior suffix
[Q, l] (its K + L tokens, attending to the cached prefix) and a second pass of the head, so its ratio to
the baseline approaches (N_v + 2 (K + L)) / (N_v + L) as the backbone outgrows the head.
Then the batch at which the main config's LangForce step reaches 20% of the matmul peak, and one
throughput run as 1 process x 2 threads against 2 processes x 1 thread.
"""
import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time

import torch
from torch.utils import flop_counter
from torch.utils.flop_counter import FlopCounterMode

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import toy_scene  # noqa: E402
from langforce import MODES, LangForceConfig, LangForcePolicy  # noqa: E402
from tiny_vlm import TinyVLM  # noqa: E402
from runconfig import RunConfig  # noqa: E402
from train import head_config, vlm_config  # noqa: E402

ARMS = MODES + ("langforce-2pass",)
L = toy_scene.MAX_INSTR_LEN  # 12 instruction slots, 5 to 12 real words


def build(config: str, arm: str, batch: int):
    """A policy of `arm` in `config` and a seeded random batch (images, ids, mask, actions, state)."""
    cfg = RunConfig(mode=arm.split("-")[0])
    vlm = vlm_config(cfg)
    if config == "vlm":
        vlm = dataclasses.replace(vlm, n_objects=128, d_model=256, n_layers=4, n_heads=8)
    torch.manual_seed(0)
    method = LangForceConfig(mode=cfg.mode, n_queries=cfg.n_queries, shared_prefix=arm != "langforce-2pass")
    policy = LangForcePolicy(TinyVLM(vlm), method, head_config(cfg, vlm.d_model))
    g = torch.Generator().manual_seed(1)
    mask = torch.arange(L)[None] < torch.randint(5, L + 1, (batch, 1), generator=g)
    ids = torch.randint(1, vlm.vocab_size, (batch, L), generator=g).masked_fill(~mask, 0)
    objects = torch.rand(batch, vlm.n_objects, vlm.object_dim, generator=g) * 2 - 1
    head = policy.head.cfg
    actions = torch.rand(batch, head.horizon, head.action_dim, generator=g) * 2 - 1
    return policy, (objects, ids, mask, actions, torch.rand(batch, 2, generator=g) * 2 - 1)


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2]


# CPU attention runs as aten._scaled_dot_product_flash_attention_for_cpu, which FlopCounterMode in torch 2.13
# leaves uncounted: count it as the other attention kernels are counted
aten = torch.ops.aten
ATTENTION_FLOPS = {
    aten._scaled_dot_product_flash_attention_for_cpu: lambda q, k, v, *a, **kw: flop_counter.sdpa_flop_count(q, k, v),
    aten._scaled_dot_product_flash_attention_for_cpu_backward:
        lambda g, q, k, v, *a, **kw: flop_counter.sdpa_backward_flop_count(g, q, k, v),
}


def count(fn) -> int:
    with FlopCounterMode(display=False, custom_mapping=ATTENTION_FLOPS) as counter:
        fn()
    return counter.get_total_flops()


def flops(policy, batch) -> tuple[int, int]:
    """(backbone, head) FLOPs of one loss forward and backward. The head's share is counted apart by replaying
    each call of head.loss that the step made, on its condition, with the same backward."""
    calls, head_loss = [], policy.head.loss

    def recording(actions, cond, **kw):
        calls.append((actions, cond.detach().requires_grad_(cond.requires_grad), kw))
        return head_loss(actions, cond, **kw)

    policy.head.loss = recording
    total = count(lambda: policy.loss(*batch)["total"].backward())
    del policy.head.loss  # the class's method again
    head = count(lambda: [head_loss(a, c, **kw).backward() for a, c, kw in calls])
    policy.zero_grad(set_to_none=True)
    return total - head, head


def step_fn(policy, batch):
    """One training step (loss, backward, AdamW) of `policy` on `batch`, as a closure."""
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)

    def step():
        loss = policy.loss(*batch)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return step


def act_fn(policy, batch):
    images, ids, mask, _, state = batch
    return lambda: policy.act(images, ids, mask, state=state, generator=torch.Generator().manual_seed(0))


def median_times(fns: dict, steps: int, warmup: int = 3) -> dict:
    """Median seconds of each closure, timed round-robin (one call of each in turn), so that a change of the
    machine's load in the middle of the run falls on every arm alike."""
    times = {k: [] for k in fns}
    for i in range(warmup + steps):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            if i >= warmup:
                times[k].append(time.perf_counter() - t0)
    return {k: median(v) for k, v in times.items()}


def matmul_peak() -> float:
    """FLOP/s of a 1024 x 1024 fp32 torch.mm loop at torch's current thread count (the best of 5 medians)."""
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    best = 0.0
    for _ in range(5):
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            torch.mm(a, b)
            times.append(time.perf_counter() - t0)
        best = max(best, 2 * 1024 ** 3 / median(times))
    return best


def goal(text: str, met: bool) -> str:
    return f"  goal {text}: {'met' if met else 'NOT met'}"


def bench_config(config: str, batch: int, steps: int, peak: float) -> dict:
    rows = {}
    print(f"\n[{config}] batch {batch}")
    print(f"  {'arm':16s} {'params':>8s} {'step ms':>8s} {'GFLOP':>7s} {'backbone':>8s} {'head':>6s} {'% peak':>6s}"
          f" {'act ms':>7s} {'act GFLOP':>9s}")
    built = {arm: build(config, arm, batch) for arm in ARMS}
    t_step = median_times({arm: step_fn(*built[arm]) for arm in ARMS}, steps)
    t_act = median_times({arm: act_fn(*built[arm]) for arm in ARMS}, 3 * steps)  # an action is ~5x cheaper
    for arm, (policy, data) in built.items():
        fb, fh = flops(policy, data)
        f_act = count(act_fn(policy, data))
        rows[arm] = dict(step=t_step[arm], act=t_act[arm], flops=fb + fh, backbone=fb, head=fh, act_flops=f_act)
        n = sum(p.numel() for p in policy.parameters())
        print(f"  {arm:16s} {n / 1e3:7.0f}k {1e3 * t_step[arm]:8.1f} {(fb + fh) / 1e9:7.2f} {fb / 1e9:8.2f} "
              f"{fh / 1e9:6.2f} {100 * (fb + fh) / t_step[arm] / peak:5.1f}% {1e3 * t_act[arm]:7.1f} {f_act / 1e9:9.3f}")
    lf, base, two, q = rows["langforce"], rows["baseline"], rows["langforce-2pass"], rows["queries"]
    r_time, r_flops, r_act = lf["step"] / base["step"], lf["flops"] / base["flops"], lf["act"] / base["act"]
    print(f"  LangForce / baseline: training time {r_time:.2f}, FLOPs {r_flops:.2f}; act time {r_act:.2f}, "
          f"FLOPs {lf['act_flops'] / base['act_flops']:.2f}")
    print(f"  LangForce / queries (the same acting branch): act time {lf['act'] / q['act']:.2f}, "
          f"FLOPs {lf['act_flops'] / q['act_flops']:.2f}")
    print(f"  shared prefix / two full passes: training time {lf['step'] / two['step']:.2f}, "
          f"FLOPs {lf['flops'] / two['flops']:.2f}")
    print(f"  backbone / head training FLOPs (baseline) {base['backbone'] / base['head']:.1f}")
    return dict(rows=rows, time_ratio=r_time, flop_ratio=r_flops, act_ratio=r_act, act_vs_queries=lf["act"] / q["act"])


def qwen_shared_against_two_passes(steps: int) -> None:
    """The LangForce step on the tiny random Qwen3-VL: transformers' key-value cache over the vision block
    against two full passes (and the baseline), time and FLOPs."""
    try:
        from ecosystem.qwen3vl import Qwen3VLBackbone
    except ImportError:
        print("\n[qwen3vl-tiny] skipped: transformers is not installed")
        return
    cfg = RunConfig()
    built = {}
    for arm in ("baseline", "langforce", "langforce-2pass"):
        backbone = Qwen3VLBackbone.tiny_random(list(toy_scene.VOCAB), image_size=64, seed=0)  # N_v = 4
        method = LangForceConfig(mode=arm.split("-")[0], shared_prefix=arm != "langforce-2pass")
        policy = LangForcePolicy(backbone, method, head_config(cfg, backbone.d_model))
        _, (_, ids, mask, actions, state) = build("main", arm, 16)
        built[arm] = policy, (torch.rand(16, 3, 64, 64, generator=torch.Generator().manual_seed(2)), ids, mask,
                              actions, state)
    t = median_times({arm: step_fn(*b) for arm, b in built.items()}, steps)
    f = {arm: sum(flops(*b)) for arm, b in built.items()}
    print("\n[qwen3vl-tiny] batch 16, 64 x 64 images (N_v = 4 + 2), the LangForce step")
    for arm in built:
        print(f"  {arm:16s} {1e3 * t[arm]:7.1f} ms {f[arm] / 1e9:6.3f} GFLOP")
    print(f"  shared prefix / two full passes: time {t['langforce'] / t['langforce-2pass']:.2f}, "
          f"FLOPs {f['langforce'] / f['langforce-2pass']:.2f}; LangForce / baseline: time "
          f"{t['langforce'] / t['baseline']:.2f}, FLOPs {f['langforce'] / f['baseline']:.2f}")


def batch_for_peak(peak: float, steps: int) -> None:
    """The main config's LangForce step at growing batches: the fraction of the matmul peak it reaches."""
    print("\n[main] LangForce step against the batch size")
    for batch in (64, 256, 1024):
        policy, data = build("main", "langforce", batch)
        f = sum(flops(policy, data))
        t = median_times({0: step_fn(policy, data)}, max(3, steps // 4))[0]
        print(f"  batch {batch:5d}: {1e3 * t:7.1f} ms, {f / t / 1e9:6.1f} GFLOP/s = {100 * f / t / peak:5.1f}% of peak")
        if f / t >= 0.2 * peak:
            print(f"  20% of the matmul peak reached at batch {batch}")
            return
    print("  20% of the matmul peak not reached up to batch 1024")


def throughput(threads: int, steps: int) -> float:
    """Samples per second of the main config's LangForce step in this process (the --worker role)."""
    torch.set_num_threads(threads)
    policy, data = build("main", "langforce", 64)
    return 64 / median_times({0: step_fn(policy, data)}, steps)[0]


def processes_against_threads(steps: int) -> None:
    print("\n[main] LangForce training throughput: 1 process x 2 threads against 2 processes x 1 thread")
    cmd = lambda t: [sys.executable, __file__, "--worker", str(t), "--steps", str(steps)]
    one = json.loads(subprocess.run(cmd(2), capture_output=True, text=True, check=True).stdout)
    procs = [subprocess.Popen(cmd(1), stdout=subprocess.PIPE, text=True) for _ in range(2)]
    two = [json.loads(p.communicate()[0]) for p in procs]
    print(f"  1 x 2 threads: {one:6.0f} samples/s;  2 x 1 thread: {sum(two):6.0f} samples/s "
          f"({two[0]:.0f} + {two[1]:.0f}); ratio {sum(two) / one:.2f}")


def main(argv=None):
    p = argparse.ArgumentParser(prog="bench_model.py", description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=1, help="torch threads (processes x threads <= cores)")
    p.add_argument("--batch", type=int, default=64, help="batch size B of the main config (the main job's: 64)")
    p.add_argument("--steps", type=int, default=20, help="timed steps per arm, after warm-up")
    p.add_argument("--skip-processes", action="store_true", help="leave out the processes-against-threads run")
    p.add_argument("--worker", type=int, default=0, help=argparse.SUPPRESS)  # internal: one throughput process
    args = p.parse_args(argv)
    for flag in ("threads", "batch", "steps"):  # an empty budget times nothing (and has no median)
        if getattr(args, flag) < 1:
            p.error(f"--{flag} must be >= 1, got {getattr(args, flag)}")
    if args.worker:
        print(json.dumps(throughput(args.worker, args.steps)))
        return
    torch.set_num_threads(args.threads)
    peak = matmul_peak()
    print(f"threads {args.threads}; fp32 matmul peak (1024 x 1024 torch.mm) {peak / 1e9:.1f} GFLOP/s")
    main_cfg = bench_config("main", args.batch, args.steps, peak)
    vlm = bench_config("vlm", 8, max(3, args.steps // 2), peak)
    print("\ngoals")
    print(goal(f"(a) at a VLM's proportions, LangForce / baseline training time <= 1.25 ({vlm['time_ratio']:.2f})",
               vlm["time_ratio"] <= 1.25))
    off = main_cfg["time_ratio"] / main_cfg["flop_ratio"] - 1
    print(goal(f"(b) at the main config, time ratio within 10% of the FLOP ratio ({main_cfg['time_ratio']:.2f} "
               f"against {main_cfg['flop_ratio']:.2f}: {100 * off:+.0f}%)", abs(off) <= 0.10))
    for name, r in (("main", main_cfg), ("vlm", vlm)):  # acting runs one branch: no dual-branch cost at all
        print(goal(f"(c) {name}: act time against the same acting branch (mode queries) 1.00 +- 0.05 "
                   f"({r['act_vs_queries']:.2f}), against the baseline <= 1.05 ({r['act_ratio']:.2f})",
                   abs(r["act_vs_queries"] - 1) <= 0.05 and r["act_ratio"] <= 1.05))
    lf = main_cfg["rows"]["langforce"]
    frac = lf["flops"] / lf["step"] / peak
    print(goal(f"(d) main config at >= 20% of the matmul peak ({100 * frac:.1f}%)", frac >= 0.2))
    batch_for_peak(peak, args.steps)
    qwen_shared_against_two_passes(args.steps)
    if not args.skip_processes:
        processes_against_threads(args.steps)


if __name__ == "__main__":
    main()
