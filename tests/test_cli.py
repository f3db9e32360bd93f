"""The command lines (train.py, benchmarks/): bad input refused before anything starts, as a one-line usage
error naming it (exit status 2); --resume only with the same settings; --quick's budgets yield to explicit
flags; a diverged run stopped, or left out of the means; tables without "-0.00"."""
import dataclasses
import io
import math
import os
import re
import sys

import numpy as np
import pytest

from commands import TINY, usage_error
from machinery import flags, report
import train
from runconfig import RunConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
pytestmark = pytest.mark.usefixtures("in_tmp")


# -----------------------------------------------------------------------------
# bad values: usage errors before anything starts

@pytest.mark.parametrize("argv, message", [
    (["--steps", "0"], "steps must be >= 1, got 0"),
    (["--batch-size", "0"], "batch_size must be >= 1, got 0"),
    (["--n-demos", "0"], "n_demos must be >= 1, got 0"),
    (["--eval-episodes", "0"], "eval_episodes must be >= 1, got 0"),
    (["--n-queries", "0"], "n_queries (K) must be an integer >= 1, got 0"),
    (["--cue-strength", "-1"], "cue_strength=-1.0 must be in [0, 1]"),
    (["--lam", "2"], "lam (lambda) must lie in [0, 1], got 2.0"),
    (["--beta", "nan"], "beta must be finite and >= 0, got nan"),
    (["--backbone", "foo"], "backbone must be 'tiny', 'qwen3vl-tiny' or 'qwen3vl', got 'foo'"),
    (["--seeds", "-1"], "seed must be in [0, 999), got -1"),
    (["--lr", "0"], "lr must be finite and > 0, got 0.0"),
    (["--eval-every", "-1"], "eval_every must be >= 0 (0: off), got -1"),
    (["--seeds", "0,0"], "--seeds 0,0 repeats 0"),
    (["--seeds", "1,2,1,2,3"], "--seeds 1,2,1,2,3 repeats 1, 2"),
    (["--methods", "baseline,baseline"], "--methods baseline,baseline repeats baseline"),
    (["--backbone", "qwen3vl", "--obs", "pixels", "--model-id", "/nonexistent"],
     "model_id '/nonexistent' names no folder: expected a folder written by save_pretrained (a hub id reads 'org/name')"),
    (["--backbone", "qwen3vl", "--obs", "pixels", "--model-id", "./weights"],
     "model_id './weights' names no folder: expected a folder written by save_pretrained (a hub id reads 'org/name')"),
    (["--backbone", "qwen3vl", "--obs", "pixels", "--model-id", "Qwen/Qwen3-VL-4B-Instruct", "--resize-to", "-3"],
     "resize_to must be a positive multiple of 32 (Qwen3-VL's patch 16 x merge 2), or 0 to keep the images' side, "
     "got -3"),
    (["--backbone", "qwen3vl", "--obs", "pixels", "--model-id", "Qwen/Qwen3-VL-4B-Instruct", "--resize-to", "48"],
     "resize_to must be a positive multiple of 32 (Qwen3-VL's patch 16 x merge 2), or 0 to keep the images' side, "
     "got 48"),
    (["--resize-to", "-3"], "resize_to applies to backbone 'qwen3vl' only, got -3 with backbone 'tiny'"),
])
def test_a_bad_value_is_a_usage_error_before_anything_starts(argv, message, capsys):
    assert usage_error(argv, capsys) == f"train.py: error: {message}"
    assert os.listdir(".") == []  # no data, no run folder: nothing started


def test_model_id_reads_a_path_as_a_folder_and_org_name_as_a_hub_id(capsys):
    open("weights.bin", "w").close()
    assert usage_error(["--backbone", "qwen3vl", "--obs", "pixels", "--model-id", "weights.bin"], capsys) == \
        ("train.py: error: model_id 'weights.bin' is a file, not a folder written by save_pretrained "
         "(a hub id reads 'org/name')")
    os.mkdir("saved")
    for model_id in ("saved", "Qwen/Qwen3-VL-4B-Instruct"):  # accepted; nothing is loaded while parsing
        args = flags.parse_args(["--backbone", "qwen3vl", "--obs", "pixels", "--model-id", model_id, "--resize-to", "64"])
        assert args.base.model_id == model_id and args.base.resize_to == 64


def test_an_unwritable_out_is_refused_before_anything_starts(capsys):
    open("file", "w").close()
    assert usage_error(["--out", "file/out"], capsys) == \
        "train.py: error: --out file/out cannot hold the results: [Errno 20] Not a directory: 'file/out'"
    assert os.listdir(".") == ["file"]


def test_workers_are_capped_at_the_machines_cores(monkeypatch, capsys):
    monkeypatch.setattr(os, "cpu_count", lambda: 3)
    assert flags.parse_args(["--workers", "3"]).workers == 3
    assert usage_error(["--workers", "4"], capsys) == \
        "train.py: error: --workers must be between 1 and 3 (the cores of this machine), got 4"
    assert usage_error(["--workers", "0"], capsys) == \
        "train.py: error: --workers must be between 1 and 3 (the cores of this machine), got 0"


# -----------------------------------------------------------------------------
# --quick

def test_quick_sets_its_budgets_only_where_no_flag_was_given():
    runs = lambda args: [(c.mode, c.seed) for c in args.cfgs]
    q = flags.parse_args(["--quick"])
    assert (q.base.steps, q.base.n_demos, q.base.eval_episodes, q.base.pretrain_steps) == (60, 40, 8, 100)
    assert runs(q) == [("baseline", 0), ("langforce", 0)]
    q = flags.parse_args(["--quick", "--steps", "5", "--seeds", "3,4", "--eval-episodes", "3"])
    assert (q.base.steps, q.base.n_demos, q.base.eval_episodes) == (5, 40, 3)
    assert runs(q) == [("baseline", 3), ("baseline", 4), ("langforce", 3), ("langforce", 4)]
    q = flags.parse_args(["--quick", "--methods", "vision_only", "--n-demos", "7"])
    assert (q.base.steps, q.base.n_demos) == (60, 7) and runs(q) == [("vision_only", 0)]


def test_ambiguous_holds_out_two_phrasings_unless_a_flag_says_otherwise():
    """The main job post-trains on template 0 only, so that its evaluation asks for the others."""
    p = lambda *argv: flags.parse_args(list(argv)).base.paraphrase
    assert p("--ambiguous") == 0 and p("--ambiguous", "--quick") == 0
    assert p("--ambiguous", "--paraphrase", "-1") == -1 and p("--ambiguous", "--paraphrase", "2") == 2
    assert p("--quick") == p() == RunConfig().paraphrase == -1
    out = flags.parse_args(["--ambiguous", "--paraphrase", "-1"]).out
    assert out == os.path.join("runs", "ambiguous_paraphrase--1")  # the folder names what differs from the job


def test_default_folders_differ_wherever_the_settings_differ():
    """Two commands of the README must not share a results folder (the second would be refused): the default
    --out names every setting in which the runs differ from the defaults, and nothing else."""
    out = lambda *argv: flags.parse_args(list(argv)).out
    assert out("--quick") == os.path.join("runs", "deterministic_quick")
    assert out("--ambiguous") == os.path.join("runs", "ambiguous")
    qwen = out("--backbone", "qwen3vl-tiny", "--obs", "pixels", "--quick")
    assert qwen == os.path.join("runs", "deterministic_backbone-qwen3vl-tiny_obs-pixels_quick")
    assert out("--quick", "--steps", "61") != out("--quick") != out("--quick", "--lr", "0.003")
    assert out("--methods", "baseline") == out("--seeds", "3") == os.path.join("runs", "deterministic")
    long = out(*[a for k in ("lr", "n-layers", "head-depth", "n-demos", "eval-episodes", "n-action-steps")
                 for a in (f"--{k}", "3")])
    assert len(os.path.basename(long)) == len("deterministic_") + 10  # a hash of the long tail


def test_help_states_what_quick_sets(capsys):
    with pytest.raises(SystemExit) as e:
        flags.parse_args(["--help"])
    assert e.value.code == 0
    text = " ".join(capsys.readouterr().out.split()).replace("- ", "-")  # argparse wraps the lines, at hyphens too
    assert ("sets --steps 60, --n-demos 40, --eval-episodes 8, --seeds 0, --methods baseline,langforce, "
            "--pretrain-steps 100, --max-steps 20, except the flags given explicitly") in text
    assert ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in flags.QUICK.items()) in text


# -----------------------------------------------------------------------------
# --resume, end to end on the smallest run

@pytest.mark.slow
def test_resume_refuses_stored_runs_made_with_other_settings(capsys):
    train.main(TINY + ["--out", "x"])
    first = capsys.readouterr().out
    assert "exact H(l|v) = 0.000 nats" in open("x/results.md").read()  # deterministic: no "-0.000"
    train.main(TINY + ["--out", "x", "--resume"])  # the same settings: the stored results
    table = lambda out: [line for line in out.splitlines() if line.startswith("|")]
    assert table(capsys.readouterr().out) == table(first)

    run = "x/scratch_deterministic_rho0/baseline_s0"
    assert usage_error(TINY + ["--out", "x", "--resume", "--lr", "0.5", "--cue-strength", "0.5"], capsys) == (
        f"train.py: error: --resume: {run}/metrics.json was made with other settings: cue_strength 1.0 there, "
        "0.5 now; lr 0.001 there, 0.5 now. Give another --out, or run without --resume to redo it")
    os.remove(f"{run}/metrics.json")  # as if interrupted: only the checkpoint is left
    assert usage_error(TINY + ["--out", "x", "--resume", "--eval-every", "1"], capsys) == (
        f"train.py: error: --resume: {run}/checkpoint.pt was made with other settings: eval_every 1000 there, "
        "1 now. Give another --out, or run without --resume to redo it")

    data = open(f"{run}/checkpoint.pt", "rb").read()
    open(f"{run}/checkpoint.pt", "wb").write(data[:len(data) // 2])
    line = usage_error(TINY + ["--out", "x", "--resume"], capsys)
    assert line.startswith(f"train.py: error: {run}/checkpoint.pt cannot be read (RuntimeError: ")
    assert line.endswith("it is truncated, corrupt or not a checkpoint of train.py: delete it to redo that run, "
                         "or run without --resume")


# -----------------------------------------------------------------------------
# divergence

def test_a_diverging_run_stops_with_train_py_naming_the_step_and_every_term(capsys):
    # lr 1e6: the loss at step 1 is still finite, its gradient is not; unchecked, the NaN weights of that
    # step ended the run in the head's "cond contains NaN or inf"
    assert train.main(TINY + ["--lr", "1e6", "--steps", "3"]) == 1
    out, err = capsys.readouterr()
    assert re.search(r"  baseline_s0 DIVERGED, stopped, left out of the report; the other runs go on: baseline_s0: "
                     r"gradient norm is inf at step 1: total=[-0-9.e+]+, fm_post=[-0-9.e+]+, fm_prior=nan, llr=nan, "
                     r"nll_post=.* \(a lower --lr than 1e\+06 may train\)\n", out)
    assert err.strip().splitlines()[-1] == "every run diverged (baseline_s0): nothing to report"


def fake_run(seed, cmi_frac=0.1, fm_final=0.5, fm_first=1.0, **metrics):
    return dict(config=dataclasses.asdict(RunConfig(mode="baseline", seed=seed)), log=[dict(fm_post=fm_first)],
                fm_post_final=fm_final, cmi_frac=cmi_frac, **metrics)


def test_impossible_figures_mark_a_run_diverged_and_out_of_the_means():
    assert report.divergence(fake_run(0)) == ""
    assert report.divergence(fake_run(0, cmi_frac=-0.09)) == ""  # within the estimator's error
    assert report.divergence(fake_run(0, cmi_frac=float("nan"))) == ""  # not measured
    assert report.divergence(fake_run(0, cmi_frac=-22783.0, fm_final=1.7e11)) == \
        "I(l;a|v)/log n = -2.278e+04 < -0.1; final FM 1.7e+11 > 2 x the first logged 1"
    runs = [fake_run(0, id_success=0.2), fake_run(1, id_success=0.4), fake_run(2, cmi_frac=-0.5, id_success=0.9),
            fake_run(3, fm_final=2.5, id_success=0.9)]
    s = report.summarise(runs)["baseline"]
    assert s["n_seeds"][0] == 2 and s["n_diverged"][0] == 2
    assert s["id_success"][0] == pytest.approx(0.3)
    assert s["id_success"][1] == pytest.approx(12.706 * np.std([0.2, 0.4], ddof=1) / math.sqrt(2), rel=1e-4)
    header, rule, row = report.results_table(report.summarise(runs)).splitlines()
    assert header.startswith("| method | seeds | diverged | ID choice |") and row.startswith("| baseline | 2 | 2 | ")
    cells = lambda line: re.split(r"(?<!\\)\|", line)[1:-1]  # markdown: an escaped \| stays inside its cell
    assert len(cells(header)) == len(cells(rule)) == len(cells(row)) == 3 + len(report.TABLE)
    assert cells(header)[-2:] == [" NLL l\\|v ", " I(l;a\\|v)/log n "]


def test_tables_print_zero_without_a_sign():
    assert [report.num(x) for x in (-0.0, -0.004, 0.004, -0.006, 1.5)] == ["0.00", "0.00", "0.00", "-0.01", "1.50"]
    assert report.num(-0.0004, 3) == "0.000"
    s = report.summarise([fake_run(0, id_success=-0.003), fake_run(1, id_success=0.001)])  # mean -0.001
    row = report.results_table(s).splitlines()[-1]
    cells = [c.strip() for c in row.strip("|").split("|")]  # (the values hold no |)
    assert cells[3 + [k for k, _ in report.TABLE].index("id_success")] == "0.00 ± 0.03"
    assert "-0.00" not in row


# -----------------------------------------------------------------------------
# benchmarks

def load_bench(name):
    import importlib.util
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, "benchmarks", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("argv, message", [(["--steps", "0"], "--steps must be >= 1, got 0"),
                                           (["--batch", "0"], "--batch must be >= 1, got 0"),
                                           (["--threads", "0"], "--threads must be >= 1, got 0")])
def test_bench_model_refuses_empty_budgets(argv, message, capsys):
    assert usage_error(argv, capsys, parse=load_bench("bench_model").main) == f"bench_model.py: error: {message}"


@pytest.mark.parametrize("argv, message", [(["--steps", "0"], "--steps must be >= 1, got 0"),
                                           (["--modes", "baseline,ours"], "--modes: 'ours' is not a mode; one of ")])
def test_profile_step_refuses_empty_budgets_and_unknown_modes(argv, message, capsys):
    assert usage_error(argv, capsys, parse=load_bench("profile_step").main).startswith(
        f"profile_step.py: error: {message}")


def test_the_profiles_flops_all_fall_in_the_matmul_and_attention_classes():
    """Every FLOP the counter finds in a LangForce step is put in a class that a FLOP rate is read for, and
    none is lost: the classes' sum is the step's total as bench_model counts it."""
    profile_step, bench_model = load_bench("profile_step"), load_bench("bench_model")
    policy, batch = bench_model.build("main", "langforce", 4)
    step = bench_model.step_fn(policy, batch)
    by_class = profile_step.flops_by_class(step)
    assert set(by_class) == {"matmul", "attention"}
    assert sum(by_class.values()) == bench_model.count(step)


def test_bench_env_shows_progress_at_once_even_through_a_pipe(monkeypatch):
    """Through a pipe, stdout is block-buffered: unless the script asks for line buffering, its header
    would reach the reader only at exit, minutes later. Here stdout is such a buffered stream, and the
    first measurement checks what has reached the bytes underneath (no clock: the order decides)."""
    bench, raw = load_bench("bench_env"), io.BytesIO()
    monkeypatch.setattr(sys, "stdout", io.TextIOWrapper(raw, encoding="utf-8"))
    seen = []

    def first_measurement(fn, n, repeats=3):
        seen.append(raw.getvalue().decode())
        raise KeyboardInterrupt  # stop before any real work

    monkeypatch.setattr(bench, "rate", first_measurement)
    with pytest.raises(KeyboardInterrupt):
        bench.main()
    assert seen and seen[0].startswith("bench_env:"), "the header was still in the buffer"


def test_the_command_lines_of_ci_are_valid():
    lines = [line.split("#")[0].split() for line in open(os.path.join(ROOT, ".ci", "run"))]
    runs = [words[2:] for words in lines if words[:2] == ["python", "train.py"]]
    assert len(runs) == 2
    for argv in runs:
        flags.parse_args(argv)  # exits with a usage error if CI's run would fail at once
