"""Many runs of a command in parallel one-thread processes, and what stops them: Ctrl-C and faults.

`run_parallel` runs jobs in one-thread processes (processes x threads <= the machine's cores: small models
do not scale across threads, docs/notes.md); on Ctrl-C the runs in flight checkpoint and stop
(`stop_requested`). `run_guarded` keeps one diverged run from ending the others. What a run does is the
caller's function (train.run_one), so nothing here imports the training code.
"""
import contextlib
import multiprocessing as mp
import signal
import sys
import threading
import time

from machinery import distributed


class RunFault(Exception):
    """A fault that every run of the command would meet (the model cannot be loaded): the command ends
    with its one line."""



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
