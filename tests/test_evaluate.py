"""evaluate.py: the measures against what an oracle must score, and the captions against the scene."""
import numpy as np
import pytest

import toy_env
from evaluate import EvalConfig, caption_dataset, expert_chunk, intent


def test_captions_are_true_of_the_scene():
    images, captions = caption_dataset(toy_env.EnvConfig(regime="ambiguous"), 5, seed=3)
    env = toy_env.PushEnv(toy_env.EnvConfig(regime="ambiguous"))
    for s, cap in zip(toy_env.eval_seeds(3, 5), captions):
        env.reset(seed=s)
        st, words = env.get_state(), toy_env.detokenize(cap).split()
        for i in range(0, len(words), 4):  # "the <colour> block <goal>"
            b = toy_env.BLOCK_NAMES.index(words[i + 1])
            dists = [np.hypot(*(st.blocks[b, :2] - g)) for g in st.goals]
            assert toy_env.GOAL_NAMES[int(np.argmin(dists))] == words[i + 3]


@pytest.mark.parametrize("follow", ["words", "scene"])
def test_intent_scores_an_oracle_that_follows_the_words_or_the_scene(follow):
    cfg = EvalConfig(regime="deterministic", eval_episodes=8)
    env = toy_env.PushEnv(cfg.env_config("cf_both"))
    seeds = toy_env.eval_seeds(0, cfg.eval_episodes)
    infos = [env.reset(seed=s)[1] for s in seeds]
    chunks = np.stack([expert_chunk(env, s, info["task" if follow == "words" else "cue_task"], cfg.horizon)
                       for s, info in zip(seeds, infos)])
    got = intent(lambda images, agent, instr: chunks, cfg, "cf_both")
    if follow == "words":  # the instructed task beats every other task, the cue's included
        assert got["intent_cf_both_words"] == 1.0 and got["intent_cf_both_scene"] == 0.0
    else:
        assert got["intent_cf_both_scene"] == 1.0 and got["intent_cf_both_words"] < 0.5


def test_bad_config_names_the_bad_value():
    with pytest.raises(ValueError, match="n_action_steps 9"):
        EvalConfig(n_action_steps=9)
    with pytest.raises(ValueError, match="eval_episodes"):
        EvalConfig(eval_episodes=0)
