"""Nothing lost, nothing silent: a results folder belongs to one command at a time and is never overwritten
with other settings without a word; every file written is strict JSON; every fault a user can cause or
meet is one line naming the value and what to do, with a non-zero exit status."""
import json
import re
import os
import subprocess
import sys

import pytest
import torch

from commands import TINY, usage_error
import pretrain
import toy_data
import train
from machinery import flags, folders
from runconfig import RunConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RUN = "x/scratch_deterministic_rho0/baseline_s0"


pytestmark = pytest.mark.usefixtures("in_tmp")


def refuse_nan(name):
    raise ValueError(f"not strict JSON: {name}")


def strict_load(path):
    return json.loads(open(path).read(), parse_constant=refuse_nan)


def command(*argv, script="train.py"):
    """A command line run as a user runs it: its exit status and the last line it wrote to stderr."""
    r = subprocess.run([sys.executable, os.path.join(ROOT, script), *argv], capture_output=True, text=True)
    lines = r.stderr.strip().splitlines()
    return r.returncode, lines[-1] if lines else ""


# -----------------------------------------------------------------------------
# strict JSON

def test_json_files_are_strict_with_null_for_a_missing_figure():
    folders.save_json(dict(a=float("nan"), b=[float("inf"), 1.5, (2, -float("inf"))], c=True, d=3), "f.json")
    assert strict_load("f.json") == dict(a=None, b=[None, 1.5, [2, None]], c=True, d=3)


# -----------------------------------------------------------------------------
# one command per folder

@pytest.mark.slow
def test_a_folder_belongs_to_one_command_at_a_time():
    with folders.Lock("x"):
        assert open("x/.lock").read().split()[0] == str(os.getpid())
        with pytest.raises(folders.FolderError, match=rf"^x is in use by process {os.getpid()} \(.*\): wait for it "
                                                   r"to end, or give another --out$"):
            folders.Lock("x").__enter__()
        code, line = command(*TINY, "--out", "x")
        assert code == 1 and line.startswith(f"train.py: error: x is in use by process {os.getpid()} (")
    assert not os.path.exists("x/.lock")  # released on exit


@pytest.mark.slow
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


@pytest.mark.slow
def test_results_of_other_settings_are_refused_or_moved_aside_with_overwrite_and_every_json_is_strict(capsys):
    train.main(TINY + ["--out", "x", "--data-dir", "dd"])
    assert os.listdir("dd") and all(f.startswith("push_") for f in os.listdir("dd")) and not os.path.exists("data")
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


# -----------------------------------------------------------------------------
# faults: one line naming the value and what to do, a non-zero exit status, nothing written lost

def test_a_device_this_machine_lacks_is_refused_when_the_flags_are_read(capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    assert usage_error(["--device", "cuda"], capsys) == (
        f"train.py: error: --device cuda: torch {torch.__version__} here has no CUDA (torch.cuda.is_available() is "
        f"False): use --device cpu, or install the CUDA build of torch (docs/install.md)")
    assert not os.path.exists("data")  # refused before anything starts


@pytest.mark.slow
def test_ctrl_c_checkpoints_the_runs_in_flight_and_prints_the_resume_line():
    """A terminal's Ctrl-C reaches every process of the group: here the parent and its two spawned workers.
    The signal is sent once both runs have written their first checkpoint (step 250), so both are in flight."""
    import signal
    import time
    argv = ["--steps", "100000", "--batch-size", "2", "--n-demos", "2", "--eval-episodes", "2", "--methods",
            "baseline", "--seeds", "0,1", "--workers", "2", "--out", "x", "--no-pretrain"]
    p = subprocess.Popen([sys.executable, os.path.join(ROOT, "train.py"), *argv], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    ckpts = [f"x/scratch_deterministic_rho0/baseline_s{s}/checkpoint.pt" for s in (0, 1)]
    while not all(os.path.exists(c) for c in ckpts) and p.poll() is None:
        time.sleep(0.2)
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate()
    assert p.returncode == 130, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    steps = [torch.load(c, weights_only=True)["step"] for c in ckpts]
    assert lines[-2] == (f"interrupted: saved baseline_s0 at step {steps[0]} of 100000 ({ckpts[0]}), baseline_s1 at "
                         f"step {steps[1]} of 100000 ({ckpts[1]})")
    assert lines[-1] == "to continue: python train.py " + " ".join(argv) + " --resume"
    assert min(steps) >= 250 and not os.path.exists("x/.lock")


@pytest.mark.slow
def test_a_diverged_run_is_reported_and_the_others_finish(monkeypatch, capsys):
    real = train.train_policy

    def diverge_seed_1(cfg, *a, **kw):
        if cfg.seed == 1:
            raise FloatingPointError(f"{cfg.name}: loss is nan at step 1: total=nan")
        return real(cfg, *a, **kw)

    monkeypatch.setattr(train, "train_policy", diverge_seed_1)
    assert train.main([a if a != "0" else "0,1" for a in TINY] + ["--out", "x"]) == 1
    out, err = capsys.readouterr()
    assert ("  baseline_s1 DIVERGED, stopped, left out of the report; the other runs go on: baseline_s1: loss is nan "
            "at step 1: total=nan (a lower --lr than 0.001 may train)") in out.splitlines()
    assert err.strip().splitlines()[-1] == "1 of 2 runs diverged and are left out: baseline_s1"
    assert [r["config"]["seed"] for r in strict_load("x/metrics.json")["runs"]] == [0]


@pytest.mark.parametrize("content, said", [
    (b"", "EOFError: no data"),
    (bytes(range(256)) * 4, "UnpicklingError: it holds objects other than tensors and plain values"),
    (b"PK\x03\x04" + b"\x00" * 60, "RuntimeError: "),
])
def test_an_unreadable_checkpoint_is_named_with_what_to_do(content, said, capsys):
    os.makedirs("r")
    open("r/checkpoint.pt", "wb").write(content)
    todo = "train that run again, or give the checkpoint.pt of another"
    with pytest.raises(ValueError) as e:
        train.load_policy("r/checkpoint.pt")
    assert str(e.value).startswith(f"r/checkpoint.pt cannot be read ({said}")
    assert str(e.value).endswith(f"it is truncated, corrupt or not a checkpoint of train.py: {todo}")
    assert "weights_only" not in str(e.value)
    code, line = command("r", script="benchmarks/check_gym_loop.py")
    assert code == 2 and line == f"check_gym_loop.py: error: {e.value}"


def test_a_stored_config_with_unknown_or_missing_keys_loads_with_a_warning_naming_them():
    import runconfig
    stored = RunConfig(lr=0.002).saved()
    del stored["ema"]
    with pytest.warns(UserWarning) as seen:
        cfg = runconfig.from_stored(stored | dict(old_knob=3), "r/checkpoint.pt")
    assert cfg == RunConfig(lr=0.002)
    assert [str(w.message) for w in seen] == [
        "r/checkpoint.pt: ignoring stored settings this version does not know: old_knob",
        "r/checkpoint.pt: stored config lacks ema: taking the defaults"]
    with pytest.raises(ValueError, match=r"^r/checkpoint.pt: its stored config is refused by this version: lr must "), \
            pytest.warns(UserWarning):
        runconfig.from_stored(stored | dict(lr=-1.0), "r/checkpoint.pt")
    json.dump(dict(config=stored), open("m.json", "w"))
    with pytest.warns(UserWarning, match="^--config m.json lacks ema: those take the flags' defaults$"):
        assert flags.parse_args(["--config", "m.json"]).base == RunConfig(lr=0.002)


# -----------------------------------------------------------------------------
# data and inputs validated where they enter

def test_the_data_folder_is_checked_when_the_flags_are_read(capsys):
    open("dd", "w").write("a file where a folder should be")  # (as root, a read-only folder is writable)
    line = usage_error(["--data-dir", "dd"], capsys)
    assert line.startswith("train.py: error: data folder dd cannot hold the datasets (")
    assert line.endswith("): give another with --data-dir")


def test_a_cached_dataset_is_checked_for_every_key_dtype_shape_and_finite_value():
    import numpy as np
    import toy_env
    cfg = toy_env.EnvConfig()
    data = toy_data.generate_dataset(cfg, 2, horizon=8, cache_dir="c", progress=False)
    path, = [os.path.join("c", f) for f in os.listdir("c")]
    for change, why in [(lambda d: d.pop("actions"), "lacks actions"),
                        (lambda d: d.update(extra=np.zeros(1)), "holds unknown extra"),
                        (lambda d: d["actions"].__setitem__((0, 0, 0), np.nan), "actions holds NaN or inf"),
                        (lambda d: d.update(actions=d["actions"].astype(np.float64)),
                         f"actions is float64 {data['actions'].shape}, expected float32"),
                        (lambda d: d.update(task=d["task"][:-1]), "pixels is uint8"),
                        (lambda d: d.update(episode_seed=d["episode_seed"][:1]), "episode_seed is int64 (1,)")]:
        bad = {k: v.copy() for k, v in data.items()}
        change(bad)
        np.savez_compressed(path, **bad)
        with pytest.warns(UserWarning, match=rf"^dataset cache {path} is not a dataset of these settings \({re.escape(why)}"):
            again = toy_data.generate_dataset(cfg, 2, horizon=8, cache_dir="c", progress=False)
        assert again.keys() == data.keys() and all((again[k] == data[k]).all() for k in data)


def test_a_full_data_folder_costs_the_cache_not_the_data(monkeypatch):
    import numpy as np
    import toy_env

    def full(*a, **kw):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", full)
    with pytest.warns(UserWarning, match=r"^dataset cache c/push_\w+.npz cannot be written \(OSError: \[Errno 28\] No "
                                         r"space left on device\); the data are used uncached and generated again next "
                                         r"time: free space there, or choose another folder \(train.py --data-dir\)$"):
        data = toy_data.generate_dataset(toy_env.EnvConfig(), 2, horizon=8, cache_dir="c", progress=False)
    assert len(data["episode_seed"]) == 2 and os.listdir("c") == []


@pytest.mark.parametrize("options, message", [
    (dict(task=1.5), "reset option task must be an int in [0, 4), got float 1.5"),
    (dict(task="2"), "reset option task must be an int in [0, 4), got str '2'"),
    (dict(task=True), "reset option task must be an int in [0, 4), got bool True"),
    (dict(split=3), "reset option split must be a str, one of ("),
    (["cf_both"], "reset options must be a dict such as {'split': 'cf_both', 'task': 2} or None, got list ['cf_both']"),
])
def test_reset_options_of_the_wrong_type_are_refused_naming_the_option_and_type(options, message):
    import numpy as np
    import toy_env
    env = toy_env.PushEnv()
    with pytest.raises(TypeError) as e:
        env.reset(seed=0, options=options)
    assert str(e.value).startswith(message)
    assert env.reset(seed=0, options=dict(task=np.int64(2)))[1]["task"] == 2  # numpy ints are ints


def policy_and_batch():
    import dataclasses
    from backbones import TINY
    case = dataclasses.replace(TINY, head=dataclasses.replace(TINY.head, state_dim=2))  # the agent as state
    images, ids, mask, actions = case.batch()
    return case.policy("langforce"), images, ids, mask, actions, torch.rand(len(images), 2) * 2 - 1


def test_loss_and_act_refuse_what_they_would_compute_silently():
    policy, images, ids, mask, actions, state = policy_and_batch()
    with pytest.raises(ValueError, match=r"^empty batch: v has shape \(0, 3, 16, 16\) \(B = 0\); give at least"):
        policy.loss(images[:0], ids[:0], mask[:0], actions[:0], state=state[:0])
    with pytest.raises(ValueError, match=r"^empty batch"):
        policy.act(images[:0], ids[:0], mask[:0], state=state[:0])
    nan_state = state.clone()
    nan_state[1, 0] = float("nan")
    for call in (lambda: policy.loss(images, ids, mask, actions, state=nan_state),
                 lambda: policy.act(images, ids, mask, state=nan_state)):
        with pytest.raises(ValueError, match=r"^state holds NaN or inf in sample 1$"):
            call()
    pad_as_word = ids.clone()
    pad_as_word[0, 0] = 0  # the pad id under a True mask
    with pytest.raises(ValueError, match=r"^pad id 0 under a True instr_mask in sample 0: mark pads False"):
        policy.loss(images, pad_as_word, mask, actions, state=state)
    with pytest.raises(ValueError, match=r"^actions must be a float chunk \(B, T, A\), got shape \(4, 8\) dtype torch.float32$"):
        policy.loss(images, ids, mask, actions.flatten(1), state=state)


def test_float64_actions_and_states_are_cast_as_float64_images_are():
    policy, images, ids, mask, actions, state = policy_and_batch()
    torch.manual_seed(0)
    want = policy.loss(images, ids, mask, actions, state=state)
    torch.manual_seed(0)
    got = policy.loss(images.double(), ids, mask, actions.double(), state=state.double())
    assert {k: v.dtype for k, v in got.items()} == {k: v.dtype for k, v in want.items()}
    for k in want:
        torch.testing.assert_close(got[k], want[k], equal_nan=True, msg=k)


@pytest.mark.slow
def test_a_hub_id_that_cannot_be_reached_offline_says_so_in_one_line():
    pytest.importorskip("transformers")
    env = dict(os.environ, HF_HUB_OFFLINE="1", HF_HOME=os.path.abspath("hf"))  # an empty cache
    r = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "--backbone", "qwen3vl", "--obs", "pixels",
                        "--model-id", "Qwen/Qwen3-VL-4B-Instruct", "--steps", "1", "--n-demos", "1",
                        "--eval-episodes", "1", "--methods", "baseline", "--seeds", "0", "--workers", "1", "--out", "x"],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [
        "train.py: error: model_id 'Qwen/Qwen3-VL-4B-Instruct' cannot be loaded: We couldn't connect to "
        "'https://huggingface.co' to load the files, and couldn't find them in the cached files. A hub id needs the "
        "internet once, to download it into the cache (HF_HUB_OFFLINE=1 then reads it from there); or give a local "
        "folder written by save_pretrained"]


def test_an_unreadable_pretraining_cache_is_made_again_with_a_warning(monkeypatch):
    cfg = RunConfig(pretrain=True)
    monkeypatch.setenv("LANGFORCE_DATA_DIR", "dd")
    path = pretrain.pretrain_backbone(cfg, steps=1, n_scenes=4)
    assert path.startswith(os.path.join("dd", "pretrained", "pretrain_"))  # the data folder holds it
    whole = open(path, "rb").read()
    open(path, "wb").write(whole[:len(whole) // 2])
    with pytest.warns(UserWarning, match=rf"^{re.escape(path)} cannot be read \(.*; pretraining it again$"):
        assert pretrain.pretrain_backbone(cfg, steps=1, n_scenes=4) == path
    assert open(path, "rb").read() == whole
