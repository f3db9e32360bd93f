"""evaluate.py: the measures against what an oracle must score."""
import numpy as np
import pytest

import toy_data
import toy_env
import toy_scene
from runconfig import EvalConfig, RunConfig
from evaluate import expert_chunk, expert_chunks, rollout, task_choice
from toy_data import eval_seeds, expert_action
from toy_env import EnvConfig, PushEnv
from toy_scene import PAD_ID, parse_instruction


@pytest.mark.parametrize("follow", ["words", "scene"])
def test_task_choice_scores_an_oracle_that_follows_the_words_or_the_scene(follow):
    cfg = EvalConfig(regime="deterministic", eval_episodes=8)
    env = toy_env.PushEnv(cfg.env_config("cf_both"))
    seeds = toy_data.eval_seeds(0, cfg.eval_episodes)
    infos = [env.reset(seed=s)[1] for s in seeds]
    chunks = np.stack([expert_chunk(env, s, info["task" if follow == "words" else "cue_task"], cfg.horizon)
                       for s, info in zip(seeds, infos)])
    got = task_choice(lambda images, agent, instr: chunks, cfg, "cf_both")
    if follow == "words":  # the instructed task beats every other task, the cue's included
        assert got["choice_cf_both_words"] == 1.0 and got["choice_cf_both_scene"] == 0.0
    else:
        assert got["choice_cf_both_scene"] == 1.0 and got["choice_cf_both_words"] < 0.5


def test_the_kept_expert_chunks_are_a_fresh_envs_chunks_scene_by_scene_and_cannot_be_written():
    """What task_choice reads from the process's store is what the expert does on a world that has run
    nothing before, every task of every scene, whichever split filled the store first."""
    cfg = EvalConfig(regime="ambiguous", eval_episodes=3)
    expert_chunks(cfg.env_config("cf_goal"), (5, 6), cfg.horizon)  # another split's entry first
    env_cfg = cfg.env_config("cf_both")
    seeds = tuple(int(s) for s in toy_data.eval_seeds(0, cfg.eval_episodes))
    kept = expert_chunks(env_cfg, seeds, cfg.horizon)
    for i, s in enumerate(seeds):
        for t in range(env_cfg.n_tasks):
            np.testing.assert_array_equal(kept[i, t], expert_chunk(toy_env.PushEnv(env_cfg), s, t, cfg.horizon))
    assert expert_chunks(env_cfg, seeds, cfg.horizon) is kept
    with pytest.raises(ValueError, match="read-only"):
        kept[0, 0, 0, 0] = 1.0


def test_bad_config_names_the_bad_value():
    with pytest.raises(ValueError, match="n_action_steps 9"):
        EvalConfig(n_action_steps=9)
    with pytest.raises(ValueError, match="eval_episodes"):
        EvalConfig(eval_episodes=0)


class MirrorExpert:
    """A batched 'policy' that drives copies of the evaluation envs with the expert. Because the env is
    deterministic, its copies stay in lockstep with rollout's envs; it checks that it is shown them."""

    def __init__(self, cfg, seeds, horizon):
        self.envs = [PushEnv(cfg) for _ in seeds]
        for env, s in zip(self.envs, seeds):
            env.reset(seed=s)
        self.active, self.T, self.seen = list(range(len(seeds))), horizon, []

    def __call__(self, images, agent, instruction):
        assert len(images) == len(self.active)
        self.seen.append(instruction.copy())
        out, still = np.zeros((len(self.active), self.T, 2), np.float32), []
        for row, i in enumerate(self.active):
            env = self.envs[i]
            assert np.array_equal(images[row], env._obs()["pixels"])
            for k in range(self.T):
                out[row, k] = expert_action(env)
                _, _, term, trunc, _ = env.step(out[row, k])
                if term or trunc:
                    break
            else:
                still.append(i)
        self.active = still
        return out


@pytest.mark.parametrize("n_action_steps", [1, 4])
def test_rollout_lockstep_with_expert(n_action_steps):
    cfg, M = EnvConfig(regime="graded", rho=0.5), 24
    mirror = MirrorExpert(cfg, eval_seeds(0, M), n_action_steps)
    res = rollout(mirror, cfg, M, seed=0, n_action_steps=n_action_steps, obs="pixels")
    assert [r["seed"] for r in res] == eval_seeds(0, M)
    assert np.mean([r["success"] for r in res]) >= 0.95
    for r, env in zip(res, mirror.envs):
        assert r["steps"] == env.steps and r["task"] == env.task and r["cue_task"] == env.cue_task
        assert r["completed"] == env.satisfied()  # episodes end at the first task done: the mirror's end state
        assert r["success"] == (r["completed"] == r["task"])
        assert r["policy_task"] == r["task"]


def test_rollout_fixed_scenes_zero_policy_and_overrides():
    cfg, M = EnvConfig(max_steps=4), 12
    seen = []

    def still(v, agent, instruction):
        seen.append(instruction.copy())
        return np.zeros((len(v), 2, 2), np.float32)

    res = rollout(still, cfg, M, seed=1)
    assert res == rollout(still, cfg, M, seed=1)                    # same seed, same scenes
    assert all(r["steps"] == 4 and not r["success"] and r["completed"] == -1 for r in res)
    orig = seen[0]
    seen.clear()
    res = rollout(still, cfg, M, seed=1, instruction_override="blank")
    assert (seen[0] == PAD_ID).all() and all(r["policy_task"] == -1 for r in res)
    seen.clear()
    res = rollout(still, cfg, M, seed=1, instruction_override="shuffled")
    assert sorted(map(tuple, seen[0])) == sorted(map(tuple, orig)) and not np.array_equal(seen[0], orig)
    assert [r["policy_task"] for r in res] == [parse_instruction(i, cfg) for i in seen[0]]
    seen.clear()
    rollout(still, cfg, M, seed=1, instruction_override=lambda x: x[::-1])
    assert np.array_equal(seen[0], orig[::-1])
    with pytest.raises(ValueError, match="reverse"):
        rollout(still, cfg, M, seed=1, instruction_override="reverse")
    shown = []
    rollout(lambda v, agent, i: shown.append(v) or np.zeros((len(v), 1, 2)), cfg, 3, seed=1, obs="objects")
    first = [PushEnv(cfg).reset(seed=s)[0]["objects"] for s in eval_seeds(1, 3)]
    assert np.array_equal(shown[0], np.stack(first))
    with pytest.raises(ValueError, match="'image'"):
        rollout(still, cfg, M, seed=1, obs="image")


@pytest.mark.slow
def test_the_fixed_scene_seeds_are_pairwise_disjoint_and_the_measures_use_them(monkeypatch, tmp_path):
    """Training demonstrations (every run seed), the held-out demonstrations, each measure's scenes and the
    benchmark's are different episodes: checked on the seeds the measures actually ask for."""
    monkeypatch.chdir(tmp_path)  # the datasets' cache
    import evaluate
    import train  # the measures of a real (untrained) policy, as run_one calls them
    asked, real_eval_seeds, real_load = [], toy_data.eval_seeds, evaluate.load_data
    monkeypatch.setattr(toy_data, "eval_seeds", lambda seed, n: asked.append(("eval_seeds", seed)) or
                        real_eval_seeds(seed, n))
    monkeypatch.setattr(evaluate, "load_data", lambda cfg, n_demos, seed: asked.append(("demo_seeds", seed)) or
                        real_load(cfg, 2, seed))
    cfg = RunConfig(mode="langforce", regime="ambiguous", eval_episodes=2, cmi_scenes=2, guidance=False)
    evaluate.all_measures(train.make_policy(cfg).eval(), cfg)
    scene = {k: v for k, v in toy_data.SEEDS.items() if not k.endswith("noise") and not k.startswith("pretrain")}
    used = {(space, base) for space, base in asked}
    assert used <= {("demo_seeds", scene["heldout_demos"])} | {("eval_seeds", b) for b in scene.values()}
    assert {b for s, b in used if s == "eval_seeds"} >= {scene["closed_loop"], scene["cmi_scenes"],
                                                          scene["probe_fit"], scene["probe_test"]}
    # the sets themselves: every base owns its own block of episode seeds, evaluation above all demos
    n = toy_data._SEEDS_PER_BASE
    sets = {"train (largest run seed)": set(toy_data.demo_seeds(scene["heldout_demos"] - 1, 50)),
            "train (run seed 0)": set(toy_data.demo_seeds(0, 50))}
    sets |= {k: set((toy_data.demo_seeds if k == "heldout_demos" else toy_data.eval_seeds)(b, 50))
             for k, b in scene.items()}
    names = sorted(sets)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert not sets[a] & sets[b], (a, b)
    assert max(toy_data.demo_seeds(scene["heldout_demos"], n)) < min(toy_data.eval_seeds(0, 1))
    assert len(set(scene.values())) == len(scene)  # distinct bases: disjoint blocks of n episodes


def test_the_mixed_outcomes_of_cf_both_name_the_block_and_the_goal_they_took():
    """On cf_both scenes (the words and the cue differ in block and goal), an episode that pushed the words'
    block into the cue's goal counts for cf_both_block_words, the cue's block into the words' goal for
    cf_both_goal_words; the tasks found by name in toy_scene.task_names, not by index arithmetic."""
    import evaluate
    cfg = EnvConfig(split="cf_both")
    names, env = toy_scene.task_names(cfg), PushEnv(cfg)
    infos = [env.reset(seed=s)[1] for s in eval_seeds(0, 8)]
    by_name = lambda block_of, goal_of: names.index((names[block_of][0], names[goal_of][1]))
    assert all(names[i["task"]][0] != names[i["cue_task"]][0] and names[i["task"]][1] != names[i["cue_task"]][1]
               for i in infos)
    # per scene, seven episodes: the words' block in the cue's goal three times, the cue's block in the words'
    # goal once (so a swap of the two measures fails), the words' task, the cue's, nothing
    episodes = [dict(task=i["task"], cue_task=i["cue_task"], completed=c)
                for i in infos for c in (*[by_name(i["task"], i["cue_task"])] * 3, by_name(i["cue_task"], i["task"]),
                                         i["task"], i["cue_task"], -1)]
    got = evaluate.mixed_outcomes(episodes, cfg.n_goals)
    assert got == dict(cf_both_block_words=pytest.approx(3 / 7), cf_both_goal_words=pytest.approx(1 / 7))
