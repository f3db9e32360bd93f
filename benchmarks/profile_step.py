"""Where a training step's time goes: torch.profiler over the main job's step, op class by op class, against
the FLOPs of each class and this machine's fp32 matmul peak (prints figures; not a test).

    python benchmarks/profile_step.py [--modes baseline,langforce] [--steps 10] [--threads 1]

Per mode: the policy and seeded random batch of `bench_model.build("main", mode, 64)` (the main job's
policy, batch 64), a few warm-up steps, then the median wall time of `--steps` steps (loss, backward,
AdamW: `bench_model.step_fn`) without the profiler, then the same steps under torch.profiler. The profile's
ATen ops are grouped into classes by name (`CLASSES`, first match wins). A class's share is its self CPU
time over the profiled step's wall time (which holds the profiler's own cost); its GFLOP/s, the FLOPs that
torch.utils.flop_counter counts for its ops (matmuls and attention; an elementwise op counts 0, so its rate
is blank) over that self time. "outside ATen" is the profiled step's wall time less every op's self time:
Python, the autograd engine's bookkeeping, dispatch and the profiler's cost (an upper figure). A figure
taken beside another job is not a timing of the step alone: say so.
"""
import argparse
import os
import sys
import time

import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_model import ATTENTION_FLOPS, build, matmul_peak, median, step_fn  # noqa: E402
from langforce import MODES  # noqa: E402  (bench_model put the repository on the path)

# (class, name fragments of the ATen ops in it); an op's class is the first whose fragment its name holds
CLASSES = (
    ("matmul", ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::linear", "aten::matmul")),
    ("attention", ("scaled_dot_product", "flash_attention", "softmax")),
    ("norm", ("layer_norm", "rms_norm")),
    ("optimizer", ("_foreach", "addcdiv", "addcmul", "lerp")),
    ("random", ("randn", "rand", "normal_", "uniform_", "bernoulli")),
    ("reduction", ("sum", "mean", "logsumexp", "nll_loss", "amax", "amin", "norm", "cumsum")),
    ("copy, index, layout", ("copy", "clone", "cat", "stack", "index", "gather", "scatter", "embedding",
                             "contiguous", "_to_copy", "where", "masked", "repeat", "pad")),
    ("allocation, views", ("empty", "zeros", "ones", "full", "fill_", "zero_", "view", "reshape", "expand",
                           "permute", "transpose", "aten::t", "as_strided", "select", "slice", "squeeze",
                           "unbind", "split", "chunk", "detach", "alias", "unfold", "narrow")),
    ("elementwise", ("aten::",)),
)


def op_class(name: str) -> str | None:
    """The class of a profiled op name; None for what is not an ATen op (the autograd engine's and the
    optimizer's labels, whose self time is bookkeeping)."""
    for cls, fragments in CLASSES:
        if any(f in name for f in fragments):
            return cls
    return None


def flops_by_class(step) -> dict[str, float]:
    """FLOPs of one step's forward and backward per class (torch.utils.flop_counter, as bench_model counts)."""
    with FlopCounterMode(display=False, custom_mapping=ATTENTION_FLOPS) as counter:
        step()
    out = {}
    for op, n in counter.get_flop_counts()["Global"].items():
        cls = op_class("aten::" + str(op).split(".")[1])
        out[cls] = out.get(cls, 0) + n
    return out


def profile_mode(mode: str, batch: int, steps: int, peak: float) -> str:
    policy, data = build("main", mode, batch)
    step = step_fn(policy, data)
    for _ in range(3):
        step()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    wall = median(times)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        profiled = (time.perf_counter() - t0) / steps
    self_ms, calls, largest = {}, {}, {}
    for e in sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total):
        cls = op_class(e.key) if e.key.startswith("aten::") else None
        if cls is not None:
            self_ms[cls] = self_ms.get(cls, 0.0) + e.self_cpu_time_total / 1e3 / steps
            calls[cls] = calls.get(cls, 0) + e.count // steps
            largest.setdefault(cls, e.key[len("aten::"):])
    flops = flops_by_class(step)
    total_flops = sum(flops.values())
    lines = [f"{mode}: step {1e3 * wall:.1f} ms (median of {steps}, unprofiled), {total_flops / 1e9:.2f} GFLOP "
             f"counted, {total_flops / wall / 1e9:.1f} GFLOP/s = {100 * total_flops / wall / peak:.0f}% of the "
             f"matmul peak; profiled {1e3 * profiled:.1f} ms a step (the profiler's own cost included)",
             f"  {'class':<22}{'ms/step':>9}{'% step':>8}{'ops/step':>10}{'GFLOP':>8}{'GFLOP/s':>9}"
             f"{'% peak':>8}  largest op"]
    for cls, _ in CLASSES:
        if cls not in self_ms:
            continue
        ms, f = self_ms[cls], flops.get(cls, 0)
        rate = f"{f / (ms / 1e3) / 1e9:9.1f}{100 * f / (ms / 1e3) / peak:7.0f}%" if f else f"{'':9}{'':8}"
        share = 100 * ms / 1e3 / profiled
        lines.append(f"  {cls:<22}{ms:9.2f}{share:7.0f}%{calls[cls]:10d}{f / 1e9:8.3f}{rate}  {largest[cls]}")
    outside = 1e3 * profiled - sum(self_ms.values())
    lines.append(f"  {'outside ATen':<22}{outside:9.2f}{100 * outside / 1e3 / profiled:7.0f}%")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(prog="profile_step.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--modes", default="baseline,langforce", help="comma-separated modes of langforce.MODES")
    p.add_argument("--batch", type=int, default=64, help="batch size B (the main job's: 64)")
    p.add_argument("--steps", type=int, default=10, help="timed and profiled steps per mode, after warm-up")
    p.add_argument("--threads", type=int, default=1, help="torch threads (processes x threads <= cores)")
    args = p.parse_args(argv)
    for flag in ("batch", "steps", "threads"):
        if getattr(args, flag) < 1:
            p.error(f"--{flag} must be >= 1, got {getattr(args, flag)}")
    for mode in args.modes.split(","):
        if mode not in MODES:
            p.error(f"--modes: {mode!r} is not a mode; one of {', '.join(MODES)}")
    torch.set_num_threads(args.threads)
    peak = matmul_peak()
    print(f"threads {args.threads}, batch {args.batch}; fp32 matmul peak (1024 x 1024 torch.mm) "
          f"{peak / 1e9:.1f} GFLOP/s")
    for mode in args.modes.split(","):
        print("\n" + profile_mode(mode, args.batch, args.steps, peak))


if __name__ == "__main__":
    main()
