"""Tests of toy_env: determinism, physics bounds, the expert, the H(l|v) knob, the splits, data, evaluation."""
import math
import re
import warnings
from collections import Counter
from dataclasses import replace

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

import toy_data
import toy_env
import toy_scene
from toy_data import demo_seeds, eval_seeds, expert_action, generate_dataset
from toy_env import EnvConfig, PushEnv, instruction_entropy, task_entropy
from toy_scene import (BLOCK_COLOURS, CUE_COLOURS, FLOOR, GOAL_COLOUR, MAX_INSTR_LEN, NOVEL_CUE_COLOUR, PAD_ID,
                       TEMPLATES, VOCAB, State, detokenize, encode_instruction, instruction_text, parse_instruction,
                       render, task_names, tokenize)

CFG = EnvConfig()


def rollout(env, actions):
    return [env.step(a) for a in actions]


def inside_arena(env, tol=1.0):
    """Agent disc and every block corner within the walls, up to tol: at rest the contact slop (0.1);
    mid-push a corner may overlap a wall by one substep's travel (~3.4) before the solver resolves it."""
    cfg = env.cfg
    x, y = env.agent.position
    ok = cfg.agent_radius - tol <= x <= cfg.arena - cfg.agent_radius + tol and \
        cfg.agent_radius - tol <= y <= cfg.arena - cfg.agent_radius + tol
    for body in env.blocks:
        for shape in body.shapes:
            for v in shape.get_vertices():
                w = body.local_to_world(v)
                ok &= -tol <= w.x <= cfg.arena + tol and -tol <= w.y <= cfg.arena + tol
    return ok


def cond_entropy(pairs):
    """Plug-in H(Y | X) in nats from a list of (x, y)."""
    joint, xs, n = Counter(pairs), Counter(x for x, _ in pairs), len(pairs)
    return -sum(c / n * math.log(c / xs[x]) for (x, _), c in joint.items())


def drawn_cue(env):
    """Index of the cue colour read back from a full-contrast render's pixel at the cue centre,
    -1 for no mark, -2 for the novel colour."""
    cfg = replace(env.cfg, cue_strength=1.0)
    img = render(env.get_state(), cfg, cfg.render_size)
    x, y = (env.cue_pos * cfg.render_size / cfg.arena).astype(int)
    pix = tuple(int(v) for v in img[y, x])
    if pix == FLOOR:
        return -1
    return -2 if pix == NOVEL_CUE_COLOUR else CUE_COLOURS.index(pix)

# ---------------------------------------------------------------- vocabulary


def test_tokenize_roundtrip_unknown_word_and_lengths():
    lengths = set()
    for k, task in enumerate(task_names(CFG)):
        for p in range(len(TEMPLATES)):
            text = instruction_text(task, p)
            ids = encode_instruction(text)
            assert ids.shape == (MAX_INSTR_LEN,) and ids.dtype == np.int64
            assert detokenize(ids) == text and tokenize(text) == [i for i in ids if i != PAD_ID]
            assert parse_instruction(ids, CFG) == k
            lengths.add(len(tokenize(text)))
    assert len(lengths) == len(TEMPLATES)  # paraphrases differ in length
    assert VOCAB[PAD_ID] == "<pad>" and parse_instruction(np.zeros(MAX_INSTR_LEN, np.int64), CFG) == -1
    with pytest.raises(ValueError, match="purple"):
        tokenize("push the purple block")


@pytest.mark.parametrize("kwargs, bad", [({"regime": "chaotic"}, "chaotic"), ({"rho": 1.5}, "1.5"),
                                         ({"cue_strength": -0.1}, "-0.1"), ({"split": "test"}, "test"),
                                         ({"n_blocks": 5}, "5"), ({"arena": 0.0}, "arena"),
                                         ({"n_goals": 1, "split": "cf_goal"}, "cf_goal")])
def test_config_validation_names_bad_value(kwargs, bad):
    with pytest.raises(ValueError, match=bad):
        EnvConfig(**kwargs)

# ---------------------------------------------------------------- determinism and physics


def test_same_seed_same_actions_bit_identical():
    actions = np.random.default_rng(0).uniform(-1, 1, (60, 2)).astype(np.float32)
    a, b = PushEnv(replace(CFG, max_steps=1000)), PushEnv(replace(CFG, max_steps=1000))
    oa, ob = a.reset(seed=7)[0], b.reset(seed=7)[0]
    assert all(oa[k].tobytes() == ob[k].tobytes() for k in oa)
    for (o1, *_), (o2, *_) in zip(rollout(a, actions), rollout(b, actions)):
        for k in o1:
            assert o1[k].tobytes() == o2[k].tobytes()
    assert a.get_state().blocks.tobytes() == b.get_state().blocks.tobytes()
    # actions are cast to float32: float64 actions that round to the same float32 replay exactly
    c = PushEnv(replace(CFG, max_steps=1000))
    c.reset(seed=7)
    nudged = actions.astype(np.float64) * (1 + 1e-9)  # well under half a float32 ulp
    assert (nudged != actions).all() and (nudged.astype(np.float32) == actions).all()
    rollout(c, nudged)
    assert c.get_state().blocks.tobytes() == a.get_state().blocks.tobytes()
    assert not np.array_equal(PushEnv().reset(seed=8)[0]["pixels"], oa["pixels"])


extreme = st.one_of(st.floats(-1, 1), st.sampled_from([-np.inf, np.inf, -1e30, 1e30, 0.0, 5e-324]),
                    st.floats(allow_nan=False, allow_infinity=True))


@pytest.mark.slow
@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(seed=st.integers(0, 10**5), actions=st.lists(st.tuples(extreme, extreme), min_size=20, max_size=150))
def test_fuzzed_actions_stay_inside_and_finite(seed, actions):
    env = PushEnv(replace(CFG, terminate_on_any=False, max_steps=10**6))
    env.reset(seed=seed)
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        assert np.isfinite(obs["agent"]).all() and np.isfinite(env.get_state().blocks).all()
        assert env.observation_space.contains(obs) and inside_arena(env, tol=5.0)
    rollout(env, np.zeros((3, 2)))  # come to rest
    assert inside_arena(env)


def test_long_random_extreme_run_stays_inside():
    env = PushEnv(replace(CFG, terminate_on_any=False, max_steps=10**6))
    rng = np.random.default_rng(1)
    env.reset(seed=1)
    for t in range(3000):
        env.step(rng.choice([-1e9, -1.0, 0.0, 1.0, 1e9], 2) if t % 2 else rng.uniform(-1, 1, 2))
        assert inside_arena(env, tol=5.0)
    rollout(env, np.zeros((3, 2)))
    assert inside_arena(env)


@pytest.mark.parametrize("target", [(-500.0, 128.0), (128.0, 800.0), (-500.0, -500.0)])
def test_block_cannot_be_pushed_through_a_wall(target):
    """The expert aims the block at a point outside the arena (a wall, a corner) for 150 steps."""
    env = PushEnv(replace(CFG, terminate_on_any=False, max_steps=10**6))
    env.reset(seed=3, options={"task": 0})
    env.goals = np.array([target, env.goals[1]])
    for _ in range(150):
        env.step(expert_action(env))
        assert inside_arena(env, tol=5.0)
    rollout(env, np.zeros((3, 2)))
    assert inside_arena(env)
    x, y = env.blocks[0].position  # and the block did reach the wall
    assert min(x, y, env.cfg.arena - x, env.cfg.arena - y) < env.cfg.block_size


@pytest.mark.parametrize("action, words", [([np.nan, 0.0], "NaN"), ([0.0, 0.0, 0.0], r"shape \(3,\)"),
                                           ([[0.0, 0.0]], r"shape \(1, 2\)"), (0.5, r"shape \(\)"),
                                           (["a", "b"], "not numeric")])
def test_bad_actions_raise_naming_the_fault(action, words):
    env = PushEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match=words):
        env.step(action)


def test_target_actions_reproduce_the_delta_physics():
    """The expert in "target" semantics reaches the same states as in "delta" (up to float32 rounding of
    the target), and an action beyond one step's reach moves the agent by exactly max_step_size."""
    for seed in eval_seeds(3, 12):
        runs = []
        for action in ("delta", "target"):
            env = PushEnv(EnvConfig(regime="ambiguous", action=action))
            env.reset(seed=seed)
            path, done = [], False
            while not done:
                _, _, term, trunc, info = env.step(expert_action(env))
                path.append(np.array(env.agent.position))
                done = term or trunc
            runs.append((np.stack(path), info["success"]))
        (p_delta, ok_delta), (p_target, ok_target) = runs
        assert ok_delta and ok_target and p_delta.shape == p_target.shape
        assert np.abs(p_delta - p_target).max() < 1e-2
    env = PushEnv(EnvConfig(action="target"))
    env.reset(seed=0)
    x, y = env.agent.position
    target = np.array([x, y]) * (2 / env.cfg.arena) - 1 + [0.5, 0.0]   # 64 units to the right: 4 steps away
    env.step(target)
    assert env.control.position.x == pytest.approx(x + env.cfg.max_step_size)
    assert env.control.position.y == pytest.approx(y)


def test_object_features_describe_the_drawn_scene():
    """Each row against the state and the image: positions and angle from the bodies, the cue's colour as
    read back from the rendered pixel at its centre, and no cue row where no mark is drawn."""
    K = len(toy_scene.OBJECT_KINDS)
    for split, strength in (("train", 1.0), ("train", 0.4), ("ood_novel", 1.0), ("ood_nocue", 1.0)):
        env = PushEnv(EnvConfig(split=split, cue_strength=strength))
        obs, _ = env.reset(seed=eval_seeds(0, 1)[0])
        f, n_b = obs["objects"], env.cfg.n_blocks
        assert f.shape == (env.cfg.n_objects, toy_scene.OBJECT_DIM) and f.dtype == np.float32
        assert env.observation_space["objects"].contains(f)
        assert [int(np.argmax(r[:K])) for r in f[:-1]] == [0] + [1] * n_b + [2] * env.cfg.n_goals
        xy = lambda p: np.asarray(p) * 2 / env.cfg.arena - 1
        assert np.allclose(f[0, K:K + 2], obs["agent"], atol=1e-6)
        for i, body in enumerate(env.blocks):
            assert np.allclose(f[1 + i, K:K + 2], xy(body.position), atol=1e-6)
            assert np.allclose(f[1 + i, K + 2:K + 4], [math.cos(4 * body.angle), math.sin(4 * body.angle)], atol=1e-6)
            assert np.allclose(f[1 + i, K + 4:] * 255, BLOCK_COLOURS[i], atol=1e-3)
        for j, g in enumerate(env.goals):
            assert np.allclose(f[1 + n_b + j, K:K + 2], xy(g), atol=1e-6)
        big = render(env.get_state(), env.cfg, env.cfg.render_size)
        cx, cy = (env.cue_pos * env.cfg.render_size / env.cfg.arena).astype(int)
        if split == "ood_nocue":
            assert not f[-1].any() and tuple(big[cy, cx]) == FLOOR
        else:
            assert f[-1, 3] == 1 and np.allclose(f[-1, K:K + 2], xy(env.cue_pos), atol=1e-6)
            assert np.abs(f[-1, K + 4:] * 255 - big[cy, cx]).max() <= 0.5 + 1e-3   # the pixel is rounded


def test_success_predicate_on_hand_built_scenes():
    env = PushEnv()
    env.reset(seed=0, options={"task": 3})  # blue block, right goal
    far = [(128.0, 20.0), (20.0, 128.0)]

    def place(p0, p1):
        env.blocks[0].position, env.blocks[1].position = p0, p1
        return env.satisfied()

    g0, g1 = (tuple(g) for g in env.goals)
    R = env.cfg.goal_radius
    assert place(far[0], far[1]) == -1
    assert place(g1, far[1]) == 1                                   # red in right: task 1
    assert place((g1[0] + R - 0.5, g1[1]), far[1]) == 1             # centre just inside
    assert place((g1[0] + R + 0.5, g1[1]), far[1]) == -1            # centre just outside
    assert place(g1, (g1[0] + 5.0, g1[1])) == -1                    # another block in the zone
    assert place(g0, g1) == 3                                       # two done: the instructed one
    env.task = 2
    assert place(g0, g1) == 0                                       # else the lowest index

# ---------------------------------------------------------------- rendering


def lone_state(cfg, goal=None, block=None):
    off = np.array([-1e4, -1e4])
    blocks = np.array([[*(block[:2] if block is not None else off), block[2] if block is not None else 0.0]])
    return State(off, blocks, np.array([goal if goal is not None else off]), off, None)


def test_render_antialiased_area_matches_closed_form():
    cfg = EnvConfig(n_blocks=1, n_goals=1)
    for size in (64, 256):
        px = size / cfg.arena
        img = render(lone_state(cfg, goal=(100.3, 120.7)), cfg, size).astype(float)
        frac = (FLOOR[0] - img[..., 0]) / (FLOOR[0] - GOAL_COLOUR[0])
        assert abs(frac.sum() - math.pi * (cfg.goal_radius * px) ** 2) < 0.01 * math.pi * (cfg.goal_radius * px) ** 2
        assert ((frac > 0.05) & (frac < 0.95)).sum() > 0  # edges are blended, not aliased
        img = render(lone_state(cfg, block=(130.2, 90.9, 0.37)), cfg, size).astype(float)
        frac = (FLOOR[2] - img[..., 2]) / (FLOOR[2] - BLOCK_COLOURS[0][2])
        assert abs(frac.sum() - (cfg.block_size * px) ** 2) < 0.02 * (cfg.block_size * px) ** 2


def test_render_colours_deterministic_and_cue_contrast():
    env = PushEnv()
    env.reset(seed=5)
    state = env.get_state()
    img = render(state, CFG, 256)
    assert np.array_equal(img, render(state, CFG, 256)) and img.dtype == np.uint8
    for (x, y, _), colour in zip(state.blocks, BLOCK_COLOURS):
        assert tuple(img[int(y), int(x)]) == colour
    assert tuple(img[int(state.agent[1]), int(state.agent[0])]) == toy_scene.AGENT_COLOUR
    cx, cy = state.cue_pos.astype(int)
    ch = int(np.argmax(np.abs(np.array(state.cue_colour) - FLOOR)))  # the channel where the cue shows most
    R = int(CFG.cue_radius) + 2
    for s in (0.0, 0.25, 0.5, 1.0):
        img = render(state, replace(CFG, cue_strength=s), 256).astype(float)
        expect = np.rint(np.float32(np.array(FLOOR) + s * (np.array(state.cue_colour) - np.array(FLOOR))))
        assert np.abs(img[cy, cx] - expect).max() <= 1
        # the whole mark, edges included, is blended at weight s: its coverage is s * its area
        frac = (img[cy - R:cy + R, cx - R:cx + R, ch] - FLOOR[ch]) / (state.cue_colour[ch] - FLOOR[ch])
        assert frac.sum() == pytest.approx(s * math.pi * CFG.cue_radius ** 2, rel=0.02, abs=1.0)


def test_check_env_and_registration():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(PushEnv(render_mode="rgb_array"))
        made = gymnasium.make("LangForcePush-v0", cfg=EnvConfig(image_size=64))
    o1, i1 = made.reset(seed=11)
    o2, i2 = PushEnv(EnvConfig(image_size=64)).reset(seed=11)
    assert o1["pixels"].shape == (64, 64, 3) and np.array_equal(o1["pixels"], o2["pixels"]) and i1 == i2
    env = PushEnv(render_mode="rgb_array")
    env.reset(seed=0)
    assert env.render().shape == (CFG.render_size, CFG.render_size, 3)
    with pytest.raises(ValueError, match="bogus"):
        env.reset(seed=0, options={"bogus": 1})

# ---------------------------------------------------------------- expert


@pytest.mark.parametrize("regime, rho, noise, cue_kind", [
    ("deterministic", 0.0, 0.0, "colour"), ("ambiguous", 0.0, 0.0, "colour"), ("graded", 0.3, 0.0, "colour"),
    ("graded", 0.3, 0.3, "colour"), ("deterministic", 0.0, 0.0, "goal_block")])
def test_expert_success_rate(regime, rho, noise, cue_kind):
    env = PushEnv(EnvConfig(regime=regime, rho=rho, cue_kind=cue_kind))
    rng, wins, n = np.random.default_rng(0), 0, 150
    for s in eval_seeds(2, n):
        env.reset(seed=s)
        done = False
        while not done:
            _, _, term, trunc, info = env.step(expert_action(env, rng, noise))
            done = term or trunc
        wins += info["success"]
    assert wins / n >= 0.95

# ---------------------------------------------------------------- the knob H(l|v) and the splits


def test_task_entropy_closed_forms():
    n = CFG.n_tasks
    assert task_entropy(EnvConfig(regime="deterministic")) == 0.0
    assert task_entropy(EnvConfig(regime="ambiguous")) == pytest.approx(math.log(n))
    for rho in (0.0, 0.1, 0.3, 1.0):
        post = np.full(n, rho / n)
        post[0] += 1 - rho
        post = post[post > 0]
        assert task_entropy(EnvConfig(regime="graded", rho=rho)) == pytest.approx(-(post * np.log(post)).sum())
    assert task_entropy(EnvConfig(split="cf_both")) == 0.0  # 2x2: one task differs in both factors
    assert task_entropy(EnvConfig(split="ood_novel")) == pytest.approx(math.log(n))
    assert task_entropy(EnvConfig(n_blocks=3, n_goals=2, arena=320.0, split="cf_block")) == pytest.approx(math.log(2))
    assert instruction_entropy(EnvConfig(regime="ambiguous")) == pytest.approx(math.log(n) + math.log(3))
    assert instruction_entropy(EnvConfig(regime="ambiguous", paraphrase=1)) == pytest.approx(math.log(n))


@pytest.mark.parametrize("kwargs", [dict(regime="deterministic"), dict(regime="ambiguous"),
                                    dict(regime="graded", rho=0.3), dict(split="cf_block"),
                                    dict(split="cf_goal"), dict(split="cf_both"),
                                    dict(split="ood_nocue"), dict(split="ood_novel")])
def test_empirical_entropy_matches_task_entropy(kwargs):
    """H(task | v) and H(l | v) estimated from resets, against task_entropy and instruction_entropy. The
    task depends on v only through the drawn cue colour (test_layout_identical_across_regimes_and_splits)."""
    cfg = EnvConfig(**kwargs)
    env = PushEnv(cfg)
    n = 3000 if cfg.regime == "graded" else 1200
    pairs, instr = [], []
    for s in demo_seeds(4, n):
        env.reset(seed=s)
        pairs.append((env.cue_colour, env.task))
        instr.append((env.cue_colour, env.instruction.tobytes()))
    tol = 0.06 if cfg.regime == "graded" else 0.03
    assert cond_entropy(pairs) == pytest.approx(task_entropy(cfg), abs=tol)
    assert cond_entropy(instr) == pytest.approx(instruction_entropy(cfg), abs=tol + 0.03)
    counts = np.bincount([t for _, t in pairs], minlength=cfg.n_tasks)  # marginal: uniform everywhere
    assert np.abs(counts - n / cfg.n_tasks).max() < 4.5 * math.sqrt(n * 0.25 * 0.75)


def test_layout_identical_across_regimes_and_splits():
    for s in eval_seeds(0, 20):
        states = []
        for cfg in [EnvConfig(regime="deterministic"), EnvConfig(regime="ambiguous"),
                    EnvConfig(regime="graded", rho=0.5), *[EnvConfig(split=sp) for sp in toy_env.SPLITS]]:
            env = PushEnv(cfg)
            env.reset(seed=s)
            states.append(env.get_state())
        for st_ in states[1:]:
            for k in ("agent", "blocks", "goals", "cue_pos"):
                assert np.array_equal(getattr(st_, k), getattr(states[0], k))


def test_deterministic_task_is_the_drawn_cue_and_cf_splits_contradict_it():
    G = CFG.n_goals
    for s in demo_seeds(5, 60):
        env = PushEnv(CFG)
        env.reset(seed=s)
        assert env.task == env.cue_task == drawn_cue(env)
        for split, same_block, same_goal in [("cf_block", False, True), ("cf_goal", True, False),
                                             ("cf_both", False, False)]:
            env.reset(seed=s, options={"split": split})
            cue = drawn_cue(env)
            assert cue == env.cue_task >= 0 and env.task != cue
            assert (env.task // G == cue // G) == same_block and (env.task % G == cue % G) == same_goal


def test_ood_splits_carry_no_usable_cue():
    """The image does not depend on the task (so nothing in it predicts the task), and the mark is
    absent or of a colour no training scene uses."""
    for s in eval_seeds(1, 30):
        env = PushEnv(CFG)
        train_img = env.reset(seed=s)[0]["pixels"]
        nocue_train_img = PushEnv(replace(CFG, cue_strength=0.0)).reset(seed=s)[0]["pixels"]
        for split, expect in [("ood_nocue", -1), ("ood_novel", -2)]:
            imgs = [env.reset(seed=s, options={"split": split, "task": k})[0]["pixels"] for k in range(CFG.n_tasks)]
            assert all(np.array_equal(imgs[0], im) for im in imgs)
            assert env.cue_task == -1 and drawn_cue(env) == expect
            if split == "ood_nocue":
                assert np.array_equal(imgs[0], nocue_train_img)
            else:
                assert not np.array_equal(imgs[0], train_img)
    novel = np.array(NOVEL_CUE_COLOUR, float)
    assert min(np.linalg.norm(novel - np.array(c, float)) for c in CUE_COLOURS[:CFG.n_tasks]) > 100

# ---------------------------------------------------------------- datasets


def test_dataset_chunks_replay_and_cache(tmp_path, monkeypatch):
    cfg, T = EnvConfig(regime="ambiguous"), 5
    data = generate_dataset(cfg, 4, T, seed=3, cache_dir=tmp_path, noise=0.1, progress=False)
    N = len(data["task"])
    assert data["pixels"].shape == (N, 32, 32, 3) and data["pixels"].dtype == np.uint8
    assert data["agent"].dtype == np.float32 and data["actions"].shape == (N, T, 2)
    assert data["actions"].dtype == np.float32 and data["instruction"].shape == (N, MAX_INSTR_LEN)
    assert set(data["episode"].tolist()) == {0, 1, 2, 3} and len(data["episode_seed"]) == 4
    assert max(data["episode_seed"]) < toy_data.EVAL_SEED_OFFSET <= min(eval_seeds(0, 1))
    for e, seed in enumerate(data["episode_seed"]):
        rows = np.flatnonzero(data["episode"] == e)
        acts, imgs = data["actions"][rows], data["pixels"][rows]
        assert np.array_equal(acts[1:, :-1], acts[:-1, 1:])          # chunks are shifted windows
        assert np.array_equal(data["action_is_pad"][rows], np.arange(len(rows))[:, None] + np.arange(T) >= len(rows))
        assert not acts[data["action_is_pad"][rows]].any()           # padded with zeros (stand still)
        env = PushEnv(cfg)
        obs, info = env.reset(seed=int(seed))
        assert np.array_equal(obs["pixels"], imgs[0]) and info["task"] == data["task"][rows[0]]
        for t, a in enumerate(acts[:, 0]):                           # replay: bit-identical images
            obs, _, term, trunc, info = env.step(a)
            if t + 1 < len(rows):
                assert np.array_equal(obs["pixels"], imgs[t + 1]) and not term
        assert info["success"]
    monkeypatch.setattr(toy_data, "PushEnv", None)                    # a rerun must read the cache
    again = generate_dataset(cfg, 4, T, seed=3, cache_dir=tmp_path, noise=0.1, progress=False)
    assert all(np.array_equal(again[k], data[k]) for k in data)
    assert len(list(tmp_path.glob("*.npz"))) == 1


@pytest.mark.parametrize("keep", [0.5, 0.0])
def test_a_truncated_dataset_cache_is_generated_again_with_a_warning_naming_it(tmp_path, keep):
    cfg = EnvConfig(regime="ambiguous")
    fresh = generate_dataset(cfg, 2, 4, seed=1, cache_dir=tmp_path / "a", progress=False)
    (path,) = (tmp_path / "a").glob("*.npz")
    whole = path.read_bytes()
    path.write_bytes(whole[:int(len(whole) * keep)])                 # an interrupted copy, or a full disk
    with pytest.warns(UserWarning, match=f"dataset cache {re.escape(str(path))} is unreadable"):
        again = generate_dataset(cfg, 2, 4, seed=1, cache_dir=tmp_path / "a", progress=False)
    assert fresh.keys() == again.keys() and all(np.array_equal(again[k], fresh[k]) for k in fresh)
    with warnings.catch_warnings():                                  # and the cache is whole again
        warnings.simplefilter("error")
        cached = generate_dataset(cfg, 2, 4, seed=1, cache_dir=tmp_path / "a", progress=False)
    assert all(np.array_equal(cached[k], fresh[k]) for k in fresh)


def test_target_dataset_pads_with_the_last_target_and_replays(tmp_path):
    cfg, T = EnvConfig(regime="ambiguous", action="target"), 6
    data = generate_dataset(cfg, 3, T, seed=5, cache_dir=tmp_path, progress=False)
    assert data["objects"].shape == (len(data["task"]), cfg.n_objects, toy_scene.OBJECT_DIM)
    for e, seed in enumerate(data["episode_seed"]):
        rows = np.flatnonzero(data["episode"] == e)
        acts, pad = data["actions"][rows], data["action_is_pad"][rows]
        last = acts[-1, 0]                                            # the last real target
        assert np.array_equal(acts[pad], np.broadcast_to(last, acts[pad].shape))
        env = PushEnv(cfg)
        obs, _ = env.reset(seed=int(seed))
        for t, a in enumerate(acts[:, 0]):
            assert np.array_equal(obs["objects"], data["objects"][rows[t]])
            obs, _, term, trunc, info = env.step(a)
        assert info["success"]



def test_a_goal_block_cue_marks_the_cue_tasks_goal_in_its_blocks_colour_on_the_same_layout():
    """cue_kind "goal_block": the mark lies in the middle of the cue task's goal, drawn in its block's colour;
    everything else of the scene, and the task drawn in every split, are those of the "colour" cue."""
    for split in ("train", "cf_both", "ood_nocue", "ood_novel"):
        for s in eval_seeds(4, 12):
            (oc, ic), (og, ig) = [PushEnv(EnvConfig(regime="deterministic", cue_kind=k)).reset(
                seed=s, options={"split": split}) for k in ("colour", "goal_block")]
            assert (ic["task"], ic["cue_task"]) == (ig["task"], ig["cue_task"])
            assert np.array_equal(oc["objects"][:-1], og["objects"][:-1])  # agent, blocks, goals: the same
            env = PushEnv(EnvConfig(regime="deterministic", cue_kind="goal_block"))
            env.reset(seed=s, options={"split": split})
            c = env.get_state()
            if split == "ood_nocue":
                assert c.cue_colour is None and not og["objects"][-1].any()
                continue
            cue = PushEnv(EnvConfig(regime="deterministic")).reset(seed=s)[1]["cue_task"]  # c, drawn from the layout
            block, goal = divmod(cue, env.cfg.n_goals)
            assert np.array_equal(c.cue_pos, c.goals[goal])
            assert c.cue_colour == (NOVEL_CUE_COLOUR if split == "ood_novel" else BLOCK_COLOURS[block])
            x, y = (c.cue_pos * (32 / env.cfg.arena)).astype(int)
            drawn = og["pixels"][y, x]  # the mark's centre pixel: its colour over the goal, not the floor's
            assert np.abs(drawn.astype(int) - np.asarray(c.cue_colour)).max() <= 1
    with pytest.raises(ValueError, match="cue_kind='glow'"):
        EnvConfig(cue_kind="glow")
