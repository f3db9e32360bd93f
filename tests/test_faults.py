"""Nothing lost, nothing silent: a results folder belongs to one command at a time and is never overwritten
with other settings without a word; every file written is strict JSON; every fault a user can cause or
meet is one line naming the value and what to do, with a non-zero exit status."""
import json
import math
import os
import subprocess
import sys

import pytest
import torch

import runs
import train

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--steps", "2", "--n-demos", "2", "--eval-episodes", "2", "--methods", "baseline", "--seeds", "0",
        "--workers", "1", "--lr", "0.001", "--cue-strength", "1.0"]
RUN = "x/deterministic_rho0/baseline_s0"


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # data/ and runs/ stay inside the test's folder


def refuse_nan(name):
    raise ValueError(f"not strict JSON: {name}")


def strict_load(path):
    return json.loads(open(path).read(), parse_constant=refuse_nan)


def command(*argv, script="train.py"):
    """A command line run as a user runs it: its exit status and the last line it wrote to stderr."""
    r = subprocess.run([sys.executable, os.path.join(ROOT, script), *argv], capture_output=True, text=True)
    lines = r.stderr.strip().splitlines()
    return r.returncode, lines[-1] if lines else ""


def usage_error(argv, capsys) -> str:
    with pytest.raises(SystemExit) as e:
        train.parse_args(argv)
    assert e.value.code == 2
    return capsys.readouterr().err.strip().splitlines()[-1]


# -----------------------------------------------------------------------------
# strict JSON

def test_json_files_are_strict_with_null_for_a_missing_figure():
    runs.save_json(dict(a=float("nan"), b=[float("inf"), 1.5, (2, -float("inf"))], c=True, d=3), "f.json")
    assert strict_load("f.json") == dict(a=None, b=[None, 1.5, [2, None]], c=True, d=3)


# -----------------------------------------------------------------------------
# one command per folder

def test_a_folder_belongs_to_one_command_at_a_time():
    with runs.Lock("x"):
        assert open("x/.lock").read().split()[0] == str(os.getpid())
        with pytest.raises(runs.FolderError, match=rf"^x is in use by process {os.getpid()} \(.*\): wait for it "
                                                   r"to end, or give another --out$"):
            runs.Lock("x").__enter__()
        code, line = command(*TINY, "--out", "x")
        assert code == 1 and line.startswith(f"train.py: error: x is in use by process {os.getpid()} (")
    assert not os.path.exists("x/.lock")  # released on exit


def test_a_stale_lock_is_named_with_what_to_do():
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()  # its pid names no process now
    os.makedirs("x")
    open("x/.lock", "w").write(f"{gone.pid} train.py --out x\n")
    code, line = command(*TINY, "--out", "x")
    assert code == 1
    assert line == (f"train.py: error: x/.lock is stale: process {gone.pid} (train.py --out x) that took it is no "
                    f"longer running; if no other command uses this folder, delete x/.lock and run again (with "
                    f"--resume to continue)")


def test_results_of_other_settings_are_refused_or_moved_aside_with_overwrite_and_every_json_is_strict(capsys):
    train.main(TINY + ["--out", "x"])
    written = [os.path.join(d, f) for d, _, fs in os.walk("x") for f in fs if f.endswith(".json")]
    assert len(written) == 3  # the summary, the run's metrics and its seconds
    for path in written:
        strict_load(path)
    summary = strict_load("x/metrics.json")
    assert summary["summary"]["baseline"]["id_success"][1] is None  # one seed: no interval
    train.main(TINY + ["--out", "x", "--resume"])  # the report reads the nulls back
    assert strict_load("x/metrics.json") == summary

    before = open(f"{RUN}/metrics.json").read()
    assert usage_error(TINY + ["--out", "x", "--lr", "0.002"], capsys) == (
        f"train.py: error: {RUN} holds the results of other settings (lr 0.001 there, 0.002 now): give another "
        f"--out, or --overwrite to move them aside")
    assert open(f"{RUN}/metrics.json").read() == before
    assert usage_error(TINY + ["--out", "x", "--resume", "--overwrite"], capsys).endswith(
        "--resume keeps stored results and --overwrite moves them aside: give one of them")
    train.main(TINY + ["--out", "x", "--lr", "0.002", "--overwrite"])
    assert f"--overwrite: moved {RUN} (other settings: lr 0.001 there, 0.002 now) to {RUN}.old1" in \
        capsys.readouterr().out
    assert open(f"{RUN}.old1/metrics.json").read() == before
    assert strict_load(f"{RUN}/metrics.json")["config"]["lr"] == 0.002
