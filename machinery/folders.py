"""The results folders of a command: atomic files, strict JSON, readable checkpoints, one command a folder.

A command (train.py, claims.py) trains many runs, one folder each (`run_folder`), and writes every file
atomically (`atomic_write`: a temporary file, then a rename), so an interrupted command never leaves half
a file. `--resume` reuses what a folder holds only if it was made with the same settings (`load_stored`
compares the whole stored config, field by field). A folder belongs to one command at a time (`Lock`),
and without --resume a folder that holds results of other settings is refused, or moved aside with
--overwrite (`refuse_other_results`), so no result is lost without a word. Every JSON file is strict JSON
(`strict`: NaN and inf written as null), which any parser reads.
"""
import dataclasses
import hashlib
import json
import math
import os
import sys
import tempfile

import torch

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


def refuse_other_results(jobs: list[tuple[dict, str]], overwrite: bool = False) -> None:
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
        refuse_other_results(runs)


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


def command_folder(base, default, name: str, quick: dict) -> str:
    """A command's default results folder: runs/<name>, then every setting of its runs (but the method and
    the seed) that differs from `default`, so that commands of other settings never share a folder; with
    --quick (`quick`: the settings it sets) "_quick" stands for those it sets. A long tail becomes a hash of it."""
    changed = [f"{k}-{v}" for k, v in sorted(dataclasses.asdict(base).items())
               if k not in ("mode", "seed", "regime", "rho") and v != quick.get(k, getattr(default, k))]
    tail = "_".join(changed).replace(os.sep, "-")
    if len(tail) > 60:
        tail = hashlib.sha1(tail.encode()).hexdigest()[:10]
    return os.path.join("runs", "_".join([name] + ([tail] if tail else []) + (["quick"] if quick else [])))


def run_folder(cfg, out_dir: str) -> str:
    """One run's folder: it names the regime, rho, a from-scratch backbone and cfg.name; --resume compares the
    rest."""
    return os.path.join(out_dir, ("" if cfg.pretrain else "scratch_") + f"{cfg.regime}_rho{cfg.rho:g}", cfg.name)
