"""study.py: what the project's two studies share (claims.py, the shortcut; generalisation.py, what the VLM
knew): a run's result file, the check that a stored file is a run of this study, the commit of each file as
its run ends, the statistics over seeds that their verdicts read, and the seeds of a command line.

A study is a set of runs (arm, rho, seed), each one RunConfig (the study's `run_config`), each with one small
result file (`result_record`) under the study's folder; a run whose file is there is skipped, so a study
resumes where it stopped, across sessions and machines, and `git log -- FOLDER` shows the order they ran in.
"""
import dataclasses
import glob
import json
import math
import os
import subprocess
import sys
import time

import numpy as np

import runconfig
from machinery import folders, report


def result_record(arm: str, rho: float, seed: int, metrics: dict, seconds: dict | None = None) -> dict:
    """What a result file holds: the run's config and every scalar measure, the ID success curve, its times."""
    curve = [(e["step"], e["id_success"]) for e in metrics.get("log", []) if e.get("id_success") is not None]
    scalars = {k: v for k, v in metrics.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    return dict(arm=arm, rho=rho, seed=seed, config=metrics["config"], measures=scalars, curve=curve,
                seconds=seconds)


def load_results(results: str) -> list[dict]:
    return [json.load(open(p)) for p in sorted(glob.glob(os.path.join(results, "*_rho*_s*.json")))]


def pending(runs, path_of, config_of) -> list[tuple[str, float, int]]:
    """The runs (arm, rho, seed) whose result file, path_of(*run), is not there yet. A file there made with
    other settings than config_of(*run) is refused (ValueError naming it): a study's settings are fixed, so
    it is a result of another study."""
    todo = []
    for run in runs:
        path = path_of(*run)
        if not os.path.exists(path):
            todo.append(run)
            continue
        stored, want = runconfig.from_stored(json.load(open(path))["config"], path), config_of(*run)
        # compared as configs, value by value: a default that changes later leaves a stored run the same run
        if stored != want:
            diff = folders.config_diff(dataclasses.asdict(stored), dataclasses.asdict(want))
            raise ValueError(f"{path} holds a run of other settings ({diff}): move it aside, or give this study's "
                             f"arms, rhos and seeds")
    return todo


def commit_file(path: str, message: str, tries: int = 20) -> None:
    """git add + commit of one file; another worker's commit holding the index lock is waited for."""
    for _ in range(tries):
        add = subprocess.run(["git", "add", path], capture_output=True, text=True)
        done = add.returncode == 0 and subprocess.run(["git", "commit", "-q", "-m", message, "--", path],
                                                       capture_output=True, text=True).returncode == 0
        if done:
            return
        time.sleep(3)
    print(f"could not commit {path}: commit it by hand", file=sys.stderr, flush=True)


def parse_seeds(text: str) -> tuple[int, ...]:
    """'0-7' or '0,3,5' (or both, comma-separated) -> the seeds, refused naming a bad part."""
    seeds = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        if not (lo.isdigit() and (not hi or hi.isdigit())) or (hi and int(hi) < int(lo)):
            raise ValueError(f"seeds: {part!r} is not a seed or a range lo-hi")
        seeds += range(int(lo), int(hi or lo) + 1)
    return tuple(seeds)


def add_run_flags(p) -> None:
    """The flags of a study's command line beside its arms, rhos and seeds."""
    p.add_argument("--dry-run", action="store_true",
                   help="list the runs asked for, done or to run, and stop")
    p.add_argument("--commit", action="store_true",
                   help="git-commit each result file as its run finishes")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="parallel one-thread processes, at most the machine's cores "
                        "(default: 2 where there are 2)")


def runs_asked(args, run_config, plan, pending, first_rho: float) -> tuple[list, list]:
    """The runs that --arms, --rho and --seeds ask for, and those of them not yet run; an unknown arm or a
    rho that is not a fraction raises ValueError (from `run_config`) before anything runs."""
    arms = args.arms.split(",") if args.arms else None
    for arm in arms or ():
        run_config(arm, first_rho, 0)
    rhos = tuple(float(r) for r in args.rho.split(",")) if args.rho else None
    for rho in rhos or ():
        run_config("baseline", rho, 0)
    runs = plan(arms, rhos, parse_seeds(args.seeds) if args.seeds else None)
    return runs, pending(runs)


def median_seconds(records: list[dict], arms) -> str:
    """The measured time of one run, per arm: the median over its result files of their "seconds" (data,
    training and evaluation; one thread, the other core busy with another run, or with more)."""
    per_arm = {arm: [sum(r["seconds"].values()) for r in records if r["arm"] == arm and r.get("seconds")]
               for arm in arms}
    medians = [f"{arm} {np.median(s):.0f} s ({len(s)} run{'s' * (len(s) > 1)})" for arm, s in per_arm.items() if s]
    return ("medians of the study's result files: " + ", ".join(medians) + " (one thread, the other core busy)"
            if medians else "no run measured yet")


def better(a: list[float], b: list[float], gain: float, min_seeds: int, more_seeds: int,
           id_drop: float | None = None, id_kept: float = math.inf, sign: float = 1.0) -> tuple[str, str]:
    """The pre-registered rule of both studies: mean(a) - mean(b) >= gain (sign -1: mean(b) - mean(a), a rate
    that should fall) with the 95% Welch interval of the difference above 0 (and, given id_drop, b's mean ID
    success minus a's at most id_kept) passes; an interval that straddles 0 with fewer than more_seeds seeds
    on a side is undecided; fewer than min_seeds: not decidable. Returns (verdict, the numbers)."""
    if min(len(a), len(b)) < min_seeds:
        return "not decidable: too few seeds", f"{len(a)} and {len(b)} seeds < {min_seeds}"
    d, lo, hi = report.welch(a, b) if sign > 0 else report.welch(b, a)
    detail = f"diff {d:+.3f} [{lo:+.3f}, {hi:+.3f}] (Welch, n {len(a)} vs {len(b)})"
    detail += "" if id_drop is None else f"; ID success {-id_drop:+.3f}"
    if lo > 0 and d >= gain and (id_drop is None or id_drop <= id_kept):
        return "passes", detail
    if lo <= 0 <= hi and lo < hi and min(len(a), len(b)) < more_seeds:
        return f"undecided: the interval straddles 0; run seeds to {more_seeds}", detail
    why = "interval not above 0" if lo <= 0 else f"gain < {gain}" if d < gain else f"ID success drops > {id_kept}"
    return f"fails ({why})", detail
