"""runs.py: the results folders of a command, and many runs in parallel processes.

A command (train.py, claims.py) trains many runs, one folder each (`run_folder`), and writes every file
atomically (`atomic_write`: a temporary file, then a rename), so an interrupted command never leaves half
a file. `--resume` reuses what a folder holds only if it was made with the same settings (`load_stored`
compares the whole stored config, field by field). A folder belongs to one command at a time (`Lock`:
a lock file holding its pid, taken atomically), and without --resume a folder that holds results of other
settings is refused, or moved aside with --overwrite (`check_foreign`), so no result is lost without a
word. Every JSON file is strict JSON (`strict`: NaN and inf written as null), which any parser reads.
`run_parallel` runs jobs in one-thread processes (processes x threads <= the machine's cores: small models
do not scale across threads, docs/notes.md); on Ctrl-C the runs in flight checkpoint and stop.

A checkpoint holds everything a run needs to continue exactly where an uninterrupted run would be
(`Trainee`: weights, optimizer, EMA, every rank's random streams, the data order, the log). This file
knows runs by their folders, files and configs as stored; what a run does is the caller's function
(train.run_one), so nothing here imports the training code.
"""
import contextlib
import json
import math
import multiprocessing as mp
import os
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field

import torch

import distributed


# -----------------------------------------------------------------------------
# files

def atomic_write(path: str, write) -> None:
    """Write through a temporary file and rename, so an interrupted run never leaves half a file."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    write(tmp)
    os.replace(tmp, path)


def strict(obj):
    """obj with every NaN or infinite float as None (null), tuples as lists: strict JSON, which Python's
    json would otherwise write as the bare NaN that other parsers (JavaScript's JSON.parse) refuse. A
    missing figure reads null, and the readers (report.py) take None as "not measured"."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict(v) for v in obj]
    return obj


def save_json(obj, path: str) -> None:
    text = json.dumps(strict(obj), indent=1, sort_keys=True, allow_nan=False)
    atomic_write(path, lambda p: open(p, "w").write(text))


def check_writable(out_dir: str) -> None:
    """Create `out_dir` and write a file in it, so that a folder which cannot hold the results fails now,
    not at the first checkpoint (raises OSError)."""
    os.makedirs(out_dir, exist_ok=True)
    fd, probe = tempfile.mkstemp(dir=out_dir, prefix=".write_probe")
    os.close(fd)
    os.remove(probe)


def load_stored(path: str, want: dict, device: str = "cpu"):
    """A run's metrics.json or checkpoint.pt, for --resume: refused (ValueError) if it cannot be read, or
    if it was made with settings other than `want` (the config as the run stores it, compared field by
    field)."""
    todo = "delete it to redo that run, or run without --resume"
    if path.endswith(".json"):
        try:
            stored = json.load(open(path))
        except (OSError, ValueError) as e:
            raise ValueError(f"{path} cannot be read ({type(e).__name__}: {e}); it is truncated or corrupt: "
                             f"{todo}") from e
    else:
        stored = read_checkpoint(path, todo, device)
    diff = config_diff(stored.get("config", {}), want)
    if diff:
        raise ValueError(f"--resume: {path} was made with other settings: {diff}. Give another --out, "
                         f"or run without --resume to redo it")
    return stored


def read_checkpoint(path: str, todo: str, device: str = "cpu", keys: tuple = ()) -> dict:
    """torch.load(path) of a checkpoint this code wrote (weights_only: plain values and tensors only), or a
    ValueError naming the file and `todo`, what the user can do about it. Any failure counts (a missing,
    empty, truncated or foreign file, pickle errors included), and torch's own message is cut to its first
    line, never passed on whole: for a file that is not plain tensors it advises loading with
    weights_only=False, which would run whatever code the file holds. `keys`: what it must hold."""
    try:
        ck = torch.load(path, weights_only=True, map_location=device)
    except Exception as e:  # noqa: BLE001 -- every way a file can fail to be a checkpoint
        said = "it holds objects other than tensors and plain values" if "weights_only" in str(e) else \
            str(e).strip().splitlines()[0] if str(e).strip() else "no data"
        raise ValueError(f"{path} cannot be read ({type(e).__name__}: {said}); it is truncated, corrupt or not "
                         f"a checkpoint of train.py: {todo}") from None
    if keys and not (isinstance(ck, dict) and set(keys) <= set(ck)):
        raise ValueError(f"{path} is not a checkpoint of train.py (it holds no {' and '.join(keys)}): {todo}")
    return ck


def config_diff(have: dict, want: dict) -> str:
    """The fields in which a stored config `have` differs from `want`, 'k x there, y now; ...' ('' if none)."""
    want = strict(want)  # as metrics.json holds it (tuples as lists, NaN as None)
    return "; ".join(f"{k} {have.get(k, '(absent)')!r} there, {want.get(k, '(absent)')!r} now"
                     for k in sorted(want.keys() | have.keys()) if have.get(k, "(absent)") != want.get(k, "(absent)"))


def check_resumable(want: dict, run_dir: str) -> None:
    """Refuse (ValueError) stored results in `run_dir` that --resume could not use as they are."""
    for name in ("metrics.json", "checkpoint.pt"):
        if os.path.exists(os.path.join(run_dir, name)):
            load_stored(os.path.join(run_dir, name), want)


class RunFault(Exception):
    """A fault that every run of the command would meet (the model cannot be loaded): the command ends
    with its one line."""


class FolderError(ValueError):
    """A results folder this command may not write: taken by another command, or holding other results."""


def other_settings(want: dict, run_dir: str) -> str:
    """'' if `run_dir` holds no results made with settings other than `want`; else the fields that differ.
    A file that cannot be read is no result: redoing the run replaces it."""
    for name in ("metrics.json", "checkpoint.pt"):
        path = os.path.join(run_dir, name)
        if os.path.exists(path):
            try:
                stored = json.load(open(path)) if name.endswith(".json") else read_checkpoint(path, "")
                diff = config_diff(stored.get("config", {}), want)
            except (OSError, ValueError, AttributeError):  # unreadable, or not a run's: no result to keep
                continue
            if diff:
                return diff
    return ""


def check_foreign(jobs: list[tuple[dict, str]], overwrite: bool = False) -> None:
    """Without --resume, before a command writes: refuse (FolderError) a run folder of `jobs` ((saved config,
    folder) pairs) that holds the results of other settings, naming the fields that differ, since the
    command would overwrite them; with `overwrite`, move each such folder aside to <folder>.old<N> (and say
    so) instead."""
    for want, run_dir in jobs:
        diff = other_settings(want, run_dir)
        if not diff:
            continue
        if not overwrite:
            raise FolderError(f"{run_dir} holds the results of other settings ({diff}): give another --out, "
                              f"or --overwrite to move them aside")
        n = 1
        while os.path.exists(f"{run_dir}.old{n}"):
            n += 1
        os.replace(run_dir, f"{run_dir}.old{n}")
        print(f"--overwrite: moved {run_dir} (other settings: {diff}) to {run_dir}.old{n}", flush=True)


def check_folders(runs: list[tuple[dict, str]], out: str, data: str, resume: bool, overwrite: bool) -> None:
    """Before anything starts (ValueError naming the folder and what to do): the output and data folders
    writable; under --resume every stored run of (saved config, run folder) made with the same settings;
    without it, none made with others, unless `overwrite` moves them aside."""
    for folder, what in ((out, f"--out {out} cannot hold the results"),
                         (data, f"data folder {data} cannot hold the datasets")):
        try:  # a dataset is generated whole before it is written: a folder that cannot hold it fails now
            check_writable(folder)
        except OSError as e:
            raise ValueError(f"{what} ({e}): give another with --data-dir" if folder == data else f"{what}: {e}") from e
    if resume and overwrite:
        raise ValueError("--resume keeps stored results and --overwrite moves them aside: give one of them")
    for want, run_dir in runs if resume else ():
        check_resumable(want, run_dir)
    if not resume and not overwrite:  # nothing of other settings overwritten without a word
        check_foreign(runs)


class Lock:
    """A results folder belongs to one command at a time: `with Lock(out_dir):` creates out_dir/.lock
    atomically (O_CREAT | O_EXCL: of two commands started together, exactly one gets it), holding the pid
    and the command line, and removes it on exit, Ctrl-C included. A lock whose process has gone (killed,
    the machine restarted) is stale: refused too, naming the file to delete, since only the user knows
    that no command on another machine writes the folder. Raises FolderError when the folder is taken."""
    NAME = ".lock"

    def __init__(self, out_dir: str):
        self.path = os.path.join(out_dir, self.NAME)

    def __enter__(self):
        os.makedirs(os.path.dirname(self.path), exist_ok=True)
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            raise FolderError(self._held()) from None
        with os.fdopen(fd, "w") as f:
            f.write(f"{os.getpid()} {' '.join(sys.argv)}\n")
        return self

    def _held(self) -> str:
        try:
            pid, _, command = open(self.path).read().strip().partition(" ")
            pid = int(pid)
        except (OSError, ValueError):
            return f"{self.path} is there but unreadable: if no command uses this folder, delete it and run again"
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return (f"{self.path} is stale: process {pid} ({command}) that took it is no longer running; if no "
                    f"other command uses this folder, delete {self.path} and run again (with --resume to continue)")
        except PermissionError:  # a process of another user holds it
            pass
        return (f"{os.path.dirname(self.path)} is in use by process {pid} ({command}): wait for it to end, or "
                f"give another --out")

    def __exit__(self, *exc):
        try:
            if open(self.path).read().split(" ")[0] == str(os.getpid()):
                os.remove(self.path)
        except OSError:
            pass
        return False


def run_folder(cfg, out_dir: str) -> str:
    """One run's folder: it names the regime, rho, a from-scratch backbone and cfg.name; --resume compares the rest."""
    return os.path.join(out_dir, ("" if cfg.pretrain else "scratch_") + f"{cfg.regime}_rho{cfg.rho:g}", cfg.name)


# -----------------------------------------------------------------------------
# a run's checkpoint

@dataclass
class Trainee:
    """Everything a checkpoint holds: the policy (and its wrapped form, whose collectives every rank joins),
    the optimizer, the EMA weights, the data order, the step, the log and the sums since its last line."""
    cfg: object                 # train.RunConfig
    policy: torch.nn.Module     # langforce.LangForcePolicy
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    ema: torch.nn.Module | None
    gen: torch.Generator
    step: int = 0
    log: list = field(default_factory=list)
    sums: dict = field(default_factory=dict)  # each loss term summed since the last log line


def resume_from(t: Trainee, path: str, device: torch.device) -> None:
    """Continue from a checkpoint: weights, optimizer, EMA, this rank's random streams, data order, log."""
    d, ck = distributed.current(), load_stored(path, t.cfg.saved(), t.cfg.device)
    rngs = ck["rng"] if isinstance(ck["rng"], list) else [dict(cpu=ck["rng"])]  # one process's, before torchrun
    if len(rngs) != d.world:
        raise ValueError(f"--resume: {path} was written by {len(rngs)} rank(s), and this run has {d.world}: "
                         f"each rank continues its own random stream, so resume with torchrun --nproc_per_node "
                         f"{len(rngs)}" + (" (or without torchrun)" if len(rngs) == 1 else ""))
    if t.cfg.fsdp:
        distributed.load_full_state(t.model, t.opt, ck["model"], ck["opt"])
    else:
        t.policy.load_state_dict(ck["model"])
        t.opt.load_state_dict(ck["opt"])
    if t.ema is not None:
        t.ema.load_state_dict(ck["ema"])
    t.step, t.log, t.sums = ck["step"], ck["log"], ck["sums"] if "sums" in ck else ck["acc"]  # "acc" before
    distributed.set_rng_state(rngs[d.rank], device)
    t.gen.set_state(ck["gen"])


def checkpoint(t: Trainee, path: str, device: torch.device) -> None:
    """Write (rank 0, atomically) what resume_from reads; every rank takes part in the collectives."""
    d = distributed.current()
    rngs = distributed.gather_rng(device)  # collectives first: every rank takes part
    weights, opt_state = distributed.full_state(t.model, t.opt) if t.cfg.fsdp else \
        (t.policy.state_dict(), t.opt.state_dict())
    if d.main:
        ck = dict(model=weights, opt=opt_state, step=t.step, log=t.log, sums=t.sums, rng=rngs, gen=t.gen.get_state(),
                  config=t.cfg.saved())
        if t.ema is not None:
            ck["ema"] = t.ema.state_dict()
        atomic_write(path, lambda p: torch.save(ck, p))
    # no rank goes on before the file is there: a rank that resumed next from an older one (or from none)
    # would run other steps than rank 0 and wait forever in a collective
    distributed.barrier()


# -----------------------------------------------------------------------------
# many runs

class Interrupted(Exception):
    """Ctrl-C: the runs in flight stopped at a step boundary after a checkpoint; the message says what
    was saved and what was not started."""


_STOP = None  # an Event, set on the first Ctrl-C: every run checks it between steps (stop_requested)


def stop_requested() -> bool:
    return _STOP is not None and _STOP.is_set()


def _worker_init(stop) -> None:
    """A worker ignores SIGINT (a terminal's Ctrl-C reaches every process of the group) and stops when the
    command's parent sets `stop`, so that it checkpoints instead of dying mid-step with a traceback."""
    global _STOP
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _STOP = stop


@contextlib.contextmanager
def stop_on_ctrl_c(stop):
    """The first Ctrl-C sets `stop` (the runs checkpoint and stop at their next step); the second stops at
    once. Only where a handler can be installed (the main thread of a process without torchrun)."""
    global _STOP
    if threading.current_thread() is not threading.main_thread() or distributed.launched():
        yield
        return

    def first(signum, frame):
        stop.set()
        signal.signal(signal.SIGINT, previous)
        print("\nCtrl-C: checkpointing the runs in flight (Ctrl-C again to stop at once, losing their last "
              "steps)", file=sys.stderr, flush=True)

    previous, _STOP = signal.signal(signal.SIGINT, first), stop
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        _STOP = None


def run_parallel(fn, jobs: list, workers: int, deadline: float | None = None) -> list:
    """fn(job) for every job, in `workers` one-thread processes (in this process if workers is 1), results
    in the order of `jobs`. With a `deadline` (a time.time() value) no job is waited for past it: the
    results of the jobs finished by then return. `fn` must be importable by name (spawned processes).
    On Ctrl-C, no job starts any more and the ones in flight return once they have checkpointed (`fn`
    checks stop_requested())."""
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    with stop_on_ctrl_c(stop):
        if workers == 1 or len(jobs) == 1:
            return [fn(j) for j in jobs]
        results = []
        # the workers start with SIGINT ignored (inherited through exec), so that a Ctrl-C while they
        # import torch, before _worker_init, does not kill them either
        handler = signal.signal(signal.SIGINT, signal.SIG_IGN) if threading.current_thread() is \
            threading.main_thread() else None
        try:
            pool = ctx.Pool(workers, initializer=_worker_init, initargs=(stop,))
        finally:
            if handler is not None:
                signal.signal(signal.SIGINT, handler)
        with pool:
            pending = [pool.apply_async(fn, (j,)) for j in jobs]
            for i, p in enumerate(pending, 1):
                left = None if deadline is None else deadline - time.time()
                if left is not None and left <= 0:
                    break
                try:
                    results.append(p.get(timeout=left))
                except mp.TimeoutError:
                    break
                if not stop.is_set():
                    print(f"[{i}/{len(jobs)}] finished", flush=True)
            if len(results) == len(jobs):  # let the workers exit on their own: terminated, they would leave
                pool.close()               # their semaphores (tqdm's lock) to the resource tracker's warning
                pool.join()
    if len(results) < len(jobs):
        print(f"deadline reached: {len(results)} of {len(jobs)} runs finished", flush=True)
    return results


def guarded(job: tuple) -> dict | None:
    """fn(args) for job = (fn, args), args[0] the run's config, with the faults that must not end the other
    runs of a command turned into a result: a run that diverged (FloatingPointError) gives
    dict(diverged=message), one stopped by Ctrl-C (or not started after it) dict(interrupted=what was saved)."""
    fn, args = job
    cfg = args[0]
    if stop_requested():
        return dict(interrupted=f"{cfg.name} not started")
    try:
        return fn(args)
    except FloatingPointError as e:
        print(f"  {cfg.name} DIVERGED, stopped, left out of the report; the other runs go on: {e} (a lower --lr "
              f"than {cfg.lr:g} may train)", flush=True)
        return dict(diverged=str(e))
    except Interrupted as e:
        return dict(interrupted=str(e))


def run_guarded(fn, jobs: list, workers: int, deadline: float | None = None) -> list:
    """run_parallel of fn over jobs (each job's first item its config), each `guarded`: a run that diverged
    is None in the results (it was reported); after Ctrl-C, Interrupted says what each run saved."""
    results = run_parallel(guarded, [(fn, j) for j in jobs], workers, deadline)
    stopped = [r["interrupted"] for r in results if r and "interrupted" in r]
    if stopped:
        done = [j[0].name for j, r in zip(jobs, results) if r and not {"interrupted", "diverged"} & set(r)]
        saved = [s for s in stopped if "not started" not in s]
        raise Interrupted("; ".join((["saved " + ", ".join(saved)] if saved else [])
                                    + [s for s in stopped if "not started" in s]
                                    + (["finished " + ", ".join(done)] if done else [])))
    return [None if r and "diverged" in r else r for r in results]
