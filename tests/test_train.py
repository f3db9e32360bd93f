"""train.py: seeded end to end, resumable to the same numbers, atomic outputs, clear errors."""
import dataclasses
import json
import math
import os

import numpy as np
import pytest
import torch

from machinery import flags, report
import pretrain
import toy_scene
import train
from runconfig import RunConfig

TINY = RunConfig(mode="langforce", regime="ambiguous", pretrain=False, steps=12, batch_size=8, n_demos=6,
                       eval_episodes=2, cmi_scenes=1)


pytestmark = pytest.mark.usefixtures("in_tmp")


@pytest.mark.slow
def test_same_seed_same_metrics(capsys):
    a = train.run_one((TINY, "runs/a", False))
    # the printed words score says what it is, beside its value
    assert f"words score {a['words_score']:.2f} (the task choice with no cue and against the cue, chance 0.5)" \
        in capsys.readouterr().out
    b = train.run_one((TINY, "runs/b", False))
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)  # NaN-aware: "NaN" == "NaN"
    assert open("runs/a/metrics.json").read() == open("runs/b/metrics.json").read()
    # every loss term is logged separately, and the LLR is really non-zero
    assert {"fm_post", "fm_prior", "llr", "nll_post", "nll_prior", "total"} <= set(a["log"][0])
    assert all(e["llr"] != 0 and math.isfinite(e["llr"]) for e in a["log"])


def test_resume_ends_where_an_uninterrupted_run_ends():
    cfg = dataclasses.replace(TINY, steps=10)
    whole = train.train_policy(cfg, "runs/whole", log_every=2, ckpt_every=100)
    train.train_policy(cfg, "runs/cut", stop_after=4, log_every=2, ckpt_every=100)       # interrupted after 4 steps
    assert torch.load("runs/cut/checkpoint.pt", weights_only=True)["step"] == 4
    resumed = train.train_policy(cfg, "runs/cut", resume=True, log_every=2, ckpt_every=100)
    for (k, p), q in zip(whole.state_dict().items(), resumed.state_dict().values()):
        torch.testing.assert_close(p, q, rtol=0, atol=0, equal_nan=True, msg=k)
    log_whole = torch.load("runs/whole/checkpoint.pt", weights_only=True)["log"]
    assert torch.load("runs/cut/checkpoint.pt", weights_only=True)["log"] == log_whole
    assert not [f for f in os.listdir("runs/cut") if ".tmp" in f]  # atomic writes leave no temporary file


def test_other_instructions_are_the_scenes_other_tasks_in_the_same_words():
    cfg = RunConfig()
    names = toy_scene.task_names(cfg)
    instr = np.stack([toy_scene.encode_instruction(toy_scene.instruction_text(names[task], paraphrase))
                      for task in range(len(names)) for paraphrase in range(len(toy_scene.TEMPLATES))])
    others = train.other_instructions(instr, cfg)
    assert others.shape == (len(instr), len(names) - 1, instr.shape[1])
    for ids, alts in zip(instr, others):
        own = toy_scene.parse_instruction(ids, cfg)
        assert sorted(toy_scene.parse_instruction(a, cfg) for a in alts) == [t for t in range(len(names)) if t != own]
        for a in alts:  # the same template: only the block and the goal word change
            text, alt = toy_scene.detokenize(ids).split(), toy_scene.detokenize(a).split()
            assert len(alt) == len(text)
            assert all(w == x or {w, x} <= set(toy_scene.BLOCK_NAMES) or {w, x} <= set(toy_scene.GOAL_NAMES)
                       for w, x in zip(text, alt))  # a block word for a block word, a goal word for a goal word


def test_the_counterfactual_contrast_trains_through_train_policy():
    """cf_weight > 0: train_policy hands each batch's other instructions to the loss (which refuses to run
    without them), and logs the contrast's cross-entropy."""
    cfg = dataclasses.replace(TINY, steps=4, cf_weight=0.1)
    train.train_policy(cfg, "runs/cf", log_every=2, ckpt_every=100)
    log = torch.load("runs/cf/checkpoint.pt", weights_only=True)["log"]
    assert len(log) == 2 and all(math.isfinite(e["cf_ce"]) and e["cf_ce"] > 0 for e in log)


def test_mean_ci_is_the_t_interval():
    x = [0.2, 0.4, 0.9]
    mean, half = report.mean_ci(x)
    assert mean == pytest.approx(0.5)
    assert half == pytest.approx(4.303 * np.std(x, ddof=1) / math.sqrt(3), rel=1e-4)  # t_0.975 at 2 dof: 4.3027
    assert math.isnan(report.mean_ci([0.3])[1])


@pytest.mark.parametrize("df, t", [(1, 12.706), (2, 4.303), (5, 2.571), (9, 2.262), (10, 2.228), (11, 2.201),
                                   (20, 2.086), (30, 2.042), (60, 2.000), (100, 1.984), (1000, 1.962)])
def test_the_t_quantile_holds_for_any_number_of_seeds(df, t):
    # the tabulated two-sided 95% values (t_0.975); the table stopped at 9 dof and fell back to 1.96
    assert report.t_quantile(0.975, df) == pytest.approx(t, abs=5e-4)
    assert report.mean_ci(list(range(df + 1)))[1] == pytest.approx(
        report.t_quantile(0.975, df) * np.std(range(df + 1), ddof=1) / math.sqrt(df + 1))


def test_the_t_quantile_holds_at_other_levels():
    assert report.t_quantile(0.995, 1) == pytest.approx(63.657, abs=1e-3)
    assert report.t_quantile(0.9995, 1) == pytest.approx(636.619, abs=1e-3)
    assert report.t_quantile(0.6, 5) == pytest.approx(0.2672, abs=1e-4)
    assert report.betainc(2.0, 3.0, 0.4) == pytest.approx(0.5248)  # 1 - sum_{j<2} C(4, j) 0.4^j 0.6^(4-j)
    with pytest.raises(ValueError, match="t_quantile needs 0.5 < q < 1 and df > 0, got q=0.4, df=3"):
        report.t_quantile(0.4, 3)


@pytest.mark.parametrize("argv,needle", [(["--rho", "1.5"], "1.5"), (["--methods", "baseline,magic"], "magic"),
                                         (["--seeds", "a,b"], "a,b"), (["--ambiguous", "--rho", "0.1"], "exclusive")])
def test_bad_flags_name_the_bad_value(argv, needle, capsys):
    with pytest.raises(SystemExit):
        flags.parse_args(argv)
    assert needle in capsys.readouterr().err


def test_bad_config_names_the_bad_value():
    with pytest.raises(ValueError, match="teleport"):
        RunConfig(mode="teleport")
    with pytest.raises(ValueError, match="model-id"):
        RunConfig(backbone="qwen3vl")
    with pytest.raises(ValueError, match="n_action_steps 9"):
        RunConfig(n_action_steps=9)


def test_a_nan_loss_stops_training_with_the_terms_named(monkeypatch):
    from langforce import LangForcePolicy
    real = LangForcePolicy.loss

    def poisoned(self, *args, **kw):
        terms = real(self, *args, **kw)
        return {**terms, "total": terms["total"] * float("nan")}

    monkeypatch.setattr(LangForcePolicy, "loss", poisoned)
    with pytest.raises(FloatingPointError, match=r"loss is nan at step 0: .*fm_post="):
        train.train_policy(TINY, "runs/nan")


def test_ema_follows_its_schedule_and_resumes_exactly():
    """The evaluated weights are e_t = d_t e_(t-1) + (1 - d_t) w_t with d_t = min(ema, 1 - (1 + t)^-0.75),
    e_0 the initial weights: recomputed here from the raw weights of each step's checkpoint. An EMA run
    resumed after step 2 ends with the EMA of an uninterrupted one, to the bit."""
    cfg = dataclasses.replace(TINY, steps=3, ema=0.5)
    ema = {k: v.clone() for k, v in train.make_policy(cfg).state_dict().items()}
    for t in (1, 2, 3):
        train.train_policy(cfg, "runs/steps", resume=t > 1, stop_after=t, log_every=1, ckpt_every=100)
        ck = torch.load("runs/steps/checkpoint.pt", weights_only=True)
        d = min(0.5, 1.0 - (1.0 + t) ** -0.75)
        for name, p in dict(train.make_policy(cfg).named_parameters()).items():
            ema[name] = d * ema[name] + (1 - d) * ck["model"][name]
            torch.testing.assert_close(ck["ema"][name], ema[name], rtol=1e-6, atol=1e-7, msg=f"step {t} {name}")
    whole = train.train_policy(cfg, "runs/whole", log_every=1, ckpt_every=100)
    for (k, p), q in zip(whole.state_dict().items(), ck["ema"].values()):
        torch.testing.assert_close(p, q, rtol=0, atol=0, equal_nan=True, msg=k)


def test_eval_every_gives_a_curve_point_at_each_multiple_whatever_log_every():
    """A learning-curve point at every multiple of eval_every, also where it is not a logging step; the
    logged means still cover every step once (the sums of the per-step terms are the same)."""
    cfg = dataclasses.replace(TINY, steps=6, eval_every=3)
    train.train_policy(cfg, "runs/curve", log_every=2, ckpt_every=100)
    log = torch.load("runs/curve/checkpoint.pt", weights_only=True)["log"]
    assert [e["step"] for e in log if "id_success" in e] == [3, 6]
    assert [e["step"] for e in log] == [2, 3, 4, 6]
    train.train_policy(dataclasses.replace(cfg, eval_every=0), "runs/flat", log_every=1, ckpt_every=100)
    per_step = [e["fm_post"] for e in torch.load("runs/flat/checkpoint.pt", weights_only=True)["log"]]
    spans = [(0, 2), (2, 3), (3, 4), (4, 6)]
    for e, (a, b) in zip(log, spans):
        assert e["fm_post"] == pytest.approx(np.mean(per_step[a:b]), rel=1e-6)


@pytest.mark.slow  # the pretraining draws its 4096 scenes
def test_train_policy_starts_from_the_pretrained_backbone_whenever_the_config_says_so():
    """cfg.pretrain alone decides: the backbone after one step at a negligible rate is the cached
    pretrained one, read back from its file here; with pretrain=False it is the seed's fresh init."""
    cfg = dataclasses.replace(TINY, mode="baseline", pretrain=True, pretrain_steps=3, steps=1,
                              backbone_lr=1e-12, ema=0.0)
    trained = train.train_policy(cfg, "runs/grounded").backbone.state_dict()
    pretrained = torch.load(pretrain.pretrain_backbone(cfg), weights_only=True)  # the cache: found, not redone
    fresh = train.make_policy(dataclasses.replace(cfg, pretrain=False)).backbone.state_dict()
    assert trained.keys() == pretrained.keys()
    moved = [k for k in pretrained if pretrained[k].is_floating_point() and not torch.equal(pretrained[k], fresh[k])]
    assert moved  # the pretraining changed the weights, so the comparison below can tell the two apart
    for k, v in pretrained.items():
        torch.testing.assert_close(trained[k], v, rtol=0, atol=1e-9, msg=k)
    scratch = train.train_policy(dataclasses.replace(cfg, pretrain=False), "runs/scratch").backbone.state_dict()
    assert not all(torch.allclose(scratch[k], pretrained[k]) for k in moved)
