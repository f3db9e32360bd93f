"""Speed of the toy world on one thread: physics steps/s, env steps/s with rendering, renderer frames/s,
expert demos/s through generate_dataset, and resets/s.

The speed target of data generation lives here, not in a test (a loaded machine is not a bug): 100 demos
in under 6 s, i.e. at least DEMOS_PER_S_TARGET demos/s; the last line says whether it is met.

    python benchmarks/bench_env.py
"""
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one thread, like every process on this machine
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import toy_data  # noqa: E402
import toy_env  # noqa: E402
import toy_scene  # noqa: E402

DEMOS_PER_S_TARGET = 100 / 6.0


def rate(fn, n, repeats=3):
    """Best of `repeats` runs of n calls, in calls per second (the best run is the least disturbed)."""
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        for i in range(n):
            fn(i)
        best = min(best, time.perf_counter() - t)
    return n / best


def main():
    sys.stdout.reconfigure(line_buffering=True)  # each line as it is measured, through a pipe (| tee) too
    print("bench_env: one thread; each figure is the best of 3 timed runs, printed as it is measured")
    cfg = toy_env.EnvConfig(terminate_on_any=False, max_steps=10**9)
    env = toy_env.PushEnv(cfg)
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (20_000, 2)).astype(np.float32)
    print(f"physics steps/s (control steps of {cfg.substeps} substeps, no render): "
          f"{rate(lambda i: env._physics_step(actions[i]), 20_000):10.0f}")
    print(f"env.step/s with a {cfg.image_size}x{cfg.image_size} observation:            "
          f"{rate(lambda i: env.step(actions[i]), 5_000):10.0f}")
    state = env.get_state()
    for size in (32, 64, 256):
        n = 20_000 if size < 256 else 1_000
        print(f"renderer frames/s at {size:3d}x{size:<3d}:                          "
              f"{rate(lambda i: toy_scene.render(state, cfg, size), n):10.0f}")
    print(f"resets/s (layout sampling, space build, first frame):       "
          f"{rate(lambda i: env.reset(seed=i), 2_000):10.0f}")
    n_demos = 500
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        data = toy_data.generate_dataset(toy_env.EnvConfig(), n_demos, horizon=8, seed=0, cache_dir=tmp,
                                        progress=True)  # a bar on stderr while the demos are generated
        dt = time.perf_counter() - t
    print(f"expert demos/s (generate_dataset, {n_demos} demos, {len(data['task'])} samples):    "
          f"{n_demos / dt:10.0f}   ({dt:.1f} s in all, {len(data['task']) / n_demos:.1f} steps/demo)")
    print(f"target >= {DEMOS_PER_S_TARGET:.1f} demos/s (100 demos in 6 s): "
          f"{'met' if n_demos / dt >= DEMOS_PER_S_TARGET else 'NOT MET'}")


if __name__ == "__main__":
    main()
