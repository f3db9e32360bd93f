"""pretrain.py and the measures of what post-training keeps: the grounding targets against the scene, the
cache (its key, a corrupt file, two commands at once), the readout fit and the language's floor."""
import dataclasses
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import evaluate
import pretrain
import toy_data
import toy_env
import toy_scene
import train
from runconfig import RunConfig
from machinery import flags

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WORLD = toy_env.EnvConfig(regime="ambiguous")


def named_xy(state, words: list[str], arena: float) -> tuple[np.ndarray, np.ndarray]:
    """The (x, y) in [-1, 1] of the block and the goal the words name, read off the simulator's state."""
    b = next(toy_scene.BLOCK_NAMES.index(w) for w in words if w in toy_scene.BLOCK_NAMES)
    g = next(toy_scene.GOAL_NAMES.index(w) for w in words if w in toy_scene.GOAL_NAMES)
    return state.blocks[b, :2] * 2 / arena - 1, state.goals[g] * 2 / arena - 1


def test_each_word_points_at_the_object_it_names_in_the_scene():
    env, rng = toy_env.PushEnv(WORLD), np.random.default_rng(0)
    states, rows = [], []
    for s in toy_data.eval_seeds(5, 12):
        env.reset(seed=s)
        states.append(env.get_state())
        rows.append(toy_scene.object_features(states[-1], WORLD))
    instr = toy_data.free_instructions(WORLD, 12, rng)
    got = toy_data.grounding_targets(np.stack(rows), instr, WORLD.n_blocks)
    for state, ids, at, target in zip(states, instr, got["at"], got["target"]):
        words = toy_scene.detokenize(ids).split()
        block, goal = named_xy(state, words, WORLD.arena)
        # float32 rows of float64 positions: 1e-6 is a few float32 ulps of numbers in [-1, 1]
        np.testing.assert_allclose(target, np.concatenate([block, goal, block, goal]), atol=1e-6)
        assert words[at[0]] in toy_scene.BLOCK_NAMES and words[at[1]] in toy_scene.GOAL_NAMES
        assert at[2] == len(words) - 1


def test_every_template_and_task_is_drawn_independently_of_the_scene():
    instr = toy_data.free_instructions(WORLD, 1200, np.random.default_rng(1))
    texts = [toy_scene.detokenize(i) for i in instr]
    expected = {toy_scene.instruction_text(t, p) for t in toy_scene.task_names(WORLD) for p in range(3)}
    assert set(texts) == expected
    counts = np.array([texts.count(t) for t in sorted(expected)])
    assert abs(counts - 100).max() < 40  # 12 strings, 100 expected each: 4 binomial sds is 38


def test_moved_scenes_move_the_agent_and_blocks_but_not_the_goals_and_both_views_agree():
    base_views, base = toy_data.grounding_scenes(WORLD, 6, seed=3, obs="objects", moved=0.0)
    _, moved = toy_data.grounding_scenes(WORLD, 6, seed=3, obs="objects", moved=1.0)
    pixels, pixel_rows = toy_data.grounding_scenes(WORLD, 6, seed=3, obs="pixels", moved=1.0)
    np.testing.assert_array_equal(base_views, base)
    goals = slice(1 + WORLD.n_blocks, 1 + WORLD.n_blocks + WORLD.n_goals)
    np.testing.assert_array_equal(moved[:, goals], base[:, goals])
    assert (np.abs(moved[:, :1 + WORLD.n_blocks, toy_data.XY] - base[:, :1 + WORLD.n_blocks, toy_data.XY]) > 1e-3).all()
    np.testing.assert_array_equal(pixel_rows, moved)
    assert pixels.shape == (6, WORLD.image_size, WORLD.image_size, 3) and pixels.dtype == np.uint8


def test_the_readout_fit_recovers_a_linear_map():
    x = torch.randn(200, 5, generator=torch.Generator().manual_seed(0))
    w, bias = torch.randn(5, 3, generator=torch.Generator().manual_seed(1)), torch.tensor([0.5, -1.0, 2.0])
    fit = evaluate._ridge(x, x @ w + bias)
    # the ridge term 1e-3 against x1.T @ x1 of order 200 biases the fit by about 1e-5
    torch.testing.assert_close(fit.float(), torch.cat([w, bias[None]]), atol=1e-4, rtol=0)


def test_the_language_floor_is_log_templates_times_tasks_per_instruction():
    torch.manual_seed(0)  # the untrained LM's NLL below varies by 0.1 with its init (2.95-3.05 over seeds)
    backbone = train.make_backbone(RunConfig())
    m = evaluate.kept_measures(backbone, RunConfig(regime="ambiguous"), n_scenes=30)
    instr = toy_data.free_instructions(WORLD, 30, np.random.default_rng(toy_data.SEEDS["probe_test"]))
    tokens = (instr != toy_scene.PAD_ID).sum()
    assert m["lm_nll_floor"] == pytest.approx(30 * math.log(12) / tokens, rel=1e-12)
    # an untrained LM: about uniform over the vocabulary, far above the floor
    assert m["lm_nll_token"] == pytest.approx(math.log(len(toy_scene.VOCAB)), abs=0.1)


def test_the_cache_key_follows_every_setting_that_changes_the_weights():
    cfg, p = RunConfig(), pretrain.PretrainConfig()
    key = pretrain.cache_key(cfg, p)
    assert pretrain.cache_key(dataclasses.replace(cfg, mode="langforce", seed=3, steps=7), p) == key
    for other in (dataclasses.replace(cfg, obs="pixels"), dataclasses.replace(cfg, d_model=32),
                  dataclasses.replace(cfg, cue_strength=0.5), dataclasses.replace(cfg, n_layers=3)):
        assert pretrain.cache_key(other, p) != key
    assert pretrain.cache_key(cfg, dataclasses.replace(p, steps=5)) != key
    assert pretrain.cache_key(cfg, dataclasses.replace(p, lm_weight=0.0)) != key


def test_a_corrupt_cache_is_made_again_with_a_warning(tmp_path):
    cfg = RunConfig()
    path = pretrain.pretrain_backbone(cfg, cache_dir=str(tmp_path), steps=2, n_scenes=8)
    whole = open(path, "rb").read()
    open(path, "wb").write(b"not a checkpoint")
    with pytest.warns(UserWarning, match="cannot be read .*; pretraining it again$"):
        assert pretrain.pretrain_backbone(cfg, cache_dir=str(tmp_path), steps=2, n_scenes=8) == path
    assert open(path, "rb").read() == whole  # seeded: the same weights again


@pytest.mark.slow
def test_two_commands_at_once_pretrain_once_and_both_read_it(tmp_path):
    code = ("import sys; sys.path.insert(0, %r); import torch; torch.set_num_threads(1); import pretrain; "
            "from runconfig import RunConfig; print('PATH', pretrain.pretrain_backbone(RunConfig(), cache_dir=%r, "
            "steps=60, n_scenes=64))" % (ROOT, str(tmp_path)))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env=env) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [e for _, e in outs]
    paths = {line.split(" ", 1)[1] for o, _ in outs for line in o.splitlines() if line.startswith("PATH ")}
    assert len(paths) == 1
    trained = [o for o, _ in outs if "pretrain step" in o]
    assert len(trained) == 1  # one pretrained, the other waited on the lock and read its file
    torch.load(paths.pop(), weights_only=True)


@pytest.mark.slow
def test_pretraining_grounds_the_words_and_learns_the_language(tmp_path):
    cfg = RunConfig(regime="ambiguous")
    backbone = train.make_backbone(cfg)
    before = evaluate.kept_measures(backbone, cfg, n_scenes=128)
    backbone.load_state_dict(torch.load(pretrain.pretrain_backbone(cfg, str(tmp_path), steps=300, n_scenes=1024),
                                        weights_only=True))
    after = evaluate.kept_measures(backbone, cfg, n_scenes=128)
    # held-out scenes: the readout's error falls well below predicting the mean, the LM's NLL near its floor
    assert after["grounding_mse"] < 0.1 * after["grounding_chance"] < before["grounding_mse"]
    assert after["lm_nll_token"] < after["lm_nll_floor"] + 0.1 < before["lm_nll_token"]


def test_pretraining_is_the_default_of_the_stand_in_and_skipped_for_a_qwen3vl():
    assert RunConfig().pretrain and train.pretrains(RunConfig())
    assert not train.pretrains(RunConfig(pretrain=False))
    assert not train.pretrains(RunConfig(backbone="qwen3vl-tiny", obs="pixels"))
    assert flags.parse_args(["--no-pretrain"]).base.pretrain is False
