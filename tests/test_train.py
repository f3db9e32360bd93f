"""train.py: seeded end to end, resumable to the same numbers, atomic outputs, clear errors."""
import dataclasses
import json
import math
import os

import numpy as np
import pytest
import torch

import train

TINY = train.RunConfig(mode="langforce", regime="ambiguous", steps=12, batch_size=8, n_demos=6,
                       eval_episodes=2, cmi_states=1)


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # data/ and runs/ caches stay inside the test's folder


def test_same_seed_same_metrics():
    a = train.run_one((TINY, "runs/a", False, None))
    b = train.run_one((TINY, "runs/b", False, None))
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)  # NaN-aware: "NaN" == "NaN"
    assert open("runs/a/metrics.json").read() == open("runs/b/metrics.json").read()
    # every loss term is logged separately, and the LLR is really non-zero
    assert {"fm_post", "fm_prior", "llr", "nll_post", "nll_prior", "total"} <= set(a["log"][0])
    assert all(e["llr"] != 0 and math.isfinite(e["llr"]) for e in a["log"])


def test_resume_ends_where_an_uninterrupted_run_ends():
    cfg = dataclasses.replace(TINY, steps=10)
    whole = train.train(cfg, "runs/whole", log_every=2, ckpt_every=100)
    train.train(cfg, "runs/cut", stop_after=4, log_every=2, ckpt_every=100)       # interrupted after 4 steps
    assert torch.load("runs/cut/checkpoint.pt", weights_only=True)["step"] == 4
    resumed = train.train(cfg, "runs/cut", resume=True, log_every=2, ckpt_every=100)
    for (k, p), q in zip(whole.state_dict().items(), resumed.state_dict().values()):
        torch.testing.assert_close(p, q, rtol=0, atol=0, equal_nan=True, msg=k)
    log_whole = torch.load("runs/whole/checkpoint.pt", weights_only=True)["log"]
    assert torch.load("runs/cut/checkpoint.pt", weights_only=True)["log"] == log_whole
    assert not [f for f in os.listdir("runs/cut") if ".tmp" in f]  # atomic writes leave no temporary file


def test_mean_ci_is_the_t_interval():
    x = [0.2, 0.4, 0.9]
    mean, half = train.mean_ci(x)
    assert mean == pytest.approx(0.5)
    assert half == pytest.approx(4.303 * np.std(x, ddof=1) / math.sqrt(3))
    assert math.isnan(train.mean_ci([0.3])[1])


def test_captions_are_true_of_the_scene():
    import toy_env
    images, captions = train.caption_dataset(toy_env.EnvConfig(regime="ambiguous"), 5, seed=3)
    env = toy_env.PushEnv(toy_env.EnvConfig(regime="ambiguous"))
    for s, cap in zip(toy_env.eval_seeds(3, 5), captions):
        env.reset(seed=s)
        st, words = env.get_state(), toy_env.detokenize(cap).split()
        for i in range(0, len(words), 4):  # "the <colour> block <goal>"
            b = toy_env.BLOCK_NAMES.index(words[i + 1])
            dists = [np.hypot(*(st.blocks[b, :2] - g)) for g in st.goals]
            assert toy_env.GOAL_NAMES[int(np.argmin(dists))] == words[i + 3]


@pytest.mark.parametrize("argv,needle", [(["--rho", "1.5"], "1.5"), (["--methods", "baseline,magic"], "magic"),
                                         (["--workers", "4"], "4"), (["--seeds", "a,b"], "a,b"),
                                         (["--ambiguous", "--rho", "0.1"], "exclusive")])
def test_bad_flags_name_the_bad_value(argv, needle, capsys):
    with pytest.raises(SystemExit):
        train.parse_args(argv)
    assert needle in capsys.readouterr().err


def test_bad_config_names_the_bad_value():
    with pytest.raises(ValueError, match="teleport"):
        train.RunConfig(mode="teleport")
    with pytest.raises(ValueError, match="model-id"):
        train.RunConfig(backbone="qwen3vl")
    with pytest.raises(ValueError, match="n_action_steps 9"):
        train.RunConfig(n_action_steps=9)


@pytest.mark.parametrize("follow", ["words", "scene"])
def test_intent_scores_an_oracle_that_follows_the_words_or_the_scene(follow):
    import toy_env
    cfg = dataclasses.replace(TINY, regime="deterministic", eval_episodes=8)
    env = toy_env.PushEnv(cfg.env_config("cf_both"))
    seeds = toy_env.eval_seeds(0, cfg.eval_episodes)
    infos = [env.reset(seed=s)[1] for s in seeds]
    chunks = np.stack([train.expert_chunk(env, s, info["task" if follow == "words" else "cue_task"], cfg.horizon)
                       for s, info in zip(seeds, infos)])
    got = train.intent(lambda images, agent, instr: chunks, cfg, "cf_both")
    if follow == "words":  # the instructed task beats every other task, the cue's included
        assert got["intent_cf_both_words"] == 1.0 and got["intent_cf_both_scene"] == 0.0
    else:
        assert got["intent_cf_both_scene"] == 1.0 and got["intent_cf_both_words"] < 0.5


def test_a_nan_loss_stops_training_with_the_terms_named(monkeypatch):
    from langforce import LangForcePolicy
    real = LangForcePolicy.loss

    def poisoned(self, *args, **kw):
        terms = real(self, *args, **kw)
        return {**terms, "total": terms["total"] * float("nan")}

    monkeypatch.setattr(LangForcePolicy, "loss", poisoned)
    with pytest.raises(FloatingPointError, match=r"loss is nan at step 0: .*fm_post="):
        train.train(TINY, "runs/nan")
