"""What post-training holds out and the study that measures it: the palette world and its held-out colour, the
held-out phrasing, the auxiliary-language control, each seed's own pretraining, the held-out measures and the
study's pre-registered rules, each against an independent computation (colours read back from the pixels, a
hand-computed loss, verdicts worked out by hand on synthetic result files)."""
import dataclasses
import json
import math
import os

import numpy as np
import pytest
import torch

import evaluate
import generalisation
import pretrain
import toy_data
import toy_env
import toy_scene
import train
from langforce import LangForceConfig, mean_token
from runconfig import RunConfig
from toy_env import EnvConfig, PushEnv
from toy_scene import BLOCK_COLOURS, BLOCK_NAMES

HELD = EnvConfig(regime="ambiguous", palette=4, held_out_colour="red")


def colours_in_pixels(env):
    """The blocks' colours read back from a render, at each block's centre pixel: independent of the rows."""
    img = toy_scene.render(env.get_state(), env.cfg, env.cfg.render_size)
    k = env.cfg.render_size / env.cfg.arena
    return tuple(BLOCK_COLOURS.index(tuple(int(c) for c in img[int(b.position.y * k), int(b.position.x * k)]))
                 for b in env.blocks)

# ---------------------------------------------------------------- the world


def test_no_training_or_counterfactual_scene_shows_the_held_out_colour():
    red = BLOCK_NAMES.index("red")
    for split in ("train", "cf_both", "ood_nocue"):
        env, seen = PushEnv(HELD, split=split), set()
        for s in range(60):
            obs, info = env.reset(seed=s)
            colours = colours_in_pixels(env)
            assert colours == env.colours and red not in colours and len(set(colours)) == 2
            assert "red" not in env.task_description.split()
            block, goal = env.task_names()[info["task"]]
            assert block == BLOCK_NAMES[colours[info["task"] // 2]] and goal in env.task_description
            seen |= set(colours)
        assert seen == {1, 2, 3}  # the three other colours all appear


def test_the_held_out_split_shows_it_on_one_block_and_the_words_name_that_block():
    env, slots, goals = PushEnv(HELD, split="held_out_colour"), set(), set()
    for s in range(60):
        obs, info = env.reset(seed=s)
        colours = colours_in_pixels(env)
        assert colours.count(0) == 1 and env.colours == colours
        block = colours.index(0)
        assert info["task"] // HELD.n_goals == block and env.task_description.split().count("red") == 1
        assert toy_scene.parse_instruction(obs["instruction"], HELD, env.colours) == info["task"]
        slots.add(block)
        goals.add(info["task"] % HELD.n_goals)
    assert slots == {0, 1} and goals == {0, 1}
    assert toy_env.task_entropy(dataclasses.replace(HELD, split="held_out_colour")) == pytest.approx(math.log(2))


def test_a_palette_changes_no_layout_and_palette_zero_is_the_old_world():
    plain, painted = PushEnv(EnvConfig(regime="ambiguous")), PushEnv(HELD)
    for s in range(10):
        a, ia = plain.reset(seed=s)
        b, ib = painted.reset(seed=s)
        assert np.array_equal(a["objects"][:, :8], b["objects"][:, :8])  # kinds, places, angles
        assert ia["task"] == ib["task"] and plain.colours == (0, 1)
        assert np.allclose(a["objects"][1:3, -3:], np.asarray(BLOCK_COLOURS[:2]) / 255, atol=1e-7)


@pytest.mark.parametrize("bad, match", [(dict(palette=1), "palette=1"), (dict(palette=5), "palette=5"),
                                        (dict(held_out_colour="red"), "not a colour of the palette"),
                                        (dict(palette=2, held_out_colour="red"), "palette must be > n_blocks"),
                                        (dict(palette=4, held_out_colour="purple"), "purple"),
                                        (dict(split="held_out_colour"), "needs a held_out_colour")])
def test_a_bad_palette_is_refused_naming_it(bad, match):
    with pytest.raises(ValueError, match=match):
        EnvConfig(**bad)


def test_template_of_reads_the_template_back():
    for p, template in enumerate(toy_scene.TEMPLATES):
        for b in BLOCK_NAMES:
            assert toy_scene.template_of(toy_scene.encode_instruction(template.format(b=b, g="top"))) == p
    assert toy_scene.template_of(toy_scene.encode_instruction("push red block")) == -1

# ---------------------------------------------------------------- the pretraining's words and targets


def test_grounding_targets_point_at_the_block_of_the_named_colour():
    world = pretrain.world(RunConfig(**{f.name: getattr(HELD, f.name) for f in dataclasses.fields(EnvConfig)}))
    views, rows = toy_data.grounding_scenes(world, 40, 5, "objects")
    instr = toy_data.free_instructions(world, 40, np.random.default_rng(0), rows)
    g = toy_data.grounding_targets(rows, instr, 2)
    named = 0
    for r, ids, target in zip(rows, instr, g["target"]):
        word = next(w for w in toy_scene.detokenize(ids).split() if w in BLOCK_NAMES)
        rgb = np.asarray(BLOCK_COLOURS[BLOCK_NAMES.index(word)]) / 255
        row = [i for i in (1, 2) if np.allclose(r[i, -3:], rgb)]  # the row of that colour, by its RGB
        assert len(row) == 1 and np.array_equal(target[:2], r[row[0], 4:6])
        named += word == "red"
    assert named > 0  # the pretraining's world names the colour post-training holds out
    with pytest.raises(ValueError, match="object rows are needed"):
        toy_data.free_instructions(HELD, 4, np.random.default_rng(0))


def test_the_pretraining_world_holds_nothing_out_and_each_seed_has_its_backbone():
    cfg = RunConfig(regime="ambiguous", paraphrase=0, palette=4, held_out_colour="red")
    world = pretrain.world(cfg)
    assert world.paraphrase == -1 and world.held_out_colour == "" and world.palette == 4
    p = pretrain.PretrainConfig
    assert pretrain.cache_key(cfg, p(seed=0)) != pretrain.cache_key(cfg, p(seed=1)) != pretrain.cache_key(cfg, p())
    assert pretrain.cache_key(cfg, p()) == pretrain.cache_key(dataclasses.replace(cfg, paraphrase=-1), p())
    (i0, r0), (i1, r1), (i_fixed, r_fixed) = p(seed=0).seeds(), p(seed=1).seeds(), p().seeds()
    assert i_fixed == toy_data.SEEDS["pretrain_init"] and len({i0, i1, i_fixed}) == 3
    assert r0.integers(1 << 30) != r1.integers(1 << 30)
    assert r_fixed.integers(1 << 30) == np.random.default_rng(toy_data.SEEDS["pretrain_batches"]).integers(1 << 30)
    with pytest.raises(ValueError, match="pretrain_seed"):
        RunConfig(pretrain_seed=-2)

# ---------------------------------------------------------------- the auxiliary-language control


def test_aux_lm_adds_the_acting_branchs_instruction_cross_entropy_and_trains_the_lm_head(tmp_path):
    cfg = RunConfig(mode="baseline", regime="ambiguous", n_demos=4)
    data = toy_data.generate_dataset(cfg.env_config(), 4, cfg.horizon, cache_dir=str(tmp_path))
    x, ids, mask, agent = toy_data.to_model_inputs(data["objects"][:6], data["instruction"][:6], data["agent"][:6])
    actions = torch.as_tensor(data["actions"][:6])
    losses, grads = {}, {}
    for aux in (0.0, 0.1):
        policy = train.make_policy(dataclasses.replace(cfg, aux_lm=aux))
        torch.manual_seed(3)
        out = policy.loss(x, ids, mask, actions, state=agent)
        out["total"].backward()
        losses[aux], grads[aux] = out, policy.backbone.lm_head.weight.grad
        # the same pass by hand: -log p(l | v) per token of each sample, then the batch mean
        logits = policy.backbone.forward_branch(x, ids, mask, None, "plain").instr_logp
        assert out["nll_post"].item() == pytest.approx(-mean_token(logits, mask).mean().item(), abs=1e-6)
    nll = losses[0.0]["nll_post"].item()
    assert losses[0.1]["total"].item() == pytest.approx(losses[0.1]["fm_post"].item() + 0.1 * nll, rel=1e-6)
    assert losses[0.0]["total"].item() == pytest.approx(losses[0.0]["fm_post"].item(), rel=1e-7)
    assert grads[0.1] is not None and grads[0.1].abs().sum() > 0
    assert grads[0.0] is None or torch.equal(grads[0.0], torch.zeros_like(grads[0.0]))
    with pytest.raises(ValueError, match="aux_lm"):
        LangForceConfig(mode="langforce", aux_lm=0.1)

# ---------------------------------------------------------------- the held-out measures


def test_held_out_groups_split_the_instructions_by_template_and_colour():
    words = ["red block to left goal", "push the blue block to the right goal", "blue block to top goal",
             "slide the red block all the way into the left zone"]
    instr = np.stack([toy_scene.encode_instruction(w) for w in words])
    g = evaluate.held_out_groups(instr, RunConfig(paraphrase=0, palette=4, held_out_colour="red"))
    assert g["seen_phrasing"].tolist() == [True, False, True, False]
    assert g["held_out_colour"].tolist() == [True, False, False, True]
    assert (g["seen_colours"] == ~g["held_out_colour"]).all() and (g["held_out_phrasing"] == ~g["seen_phrasing"]).all()
    assert evaluate.held_out_groups(instr, RunConfig()) == {}


def test_held_out_measures_instruct_in_the_other_templates_and_name_the_held_out_colour(monkeypatch):
    cfg = RunConfig(mode="baseline", regime="ambiguous", paraphrase=0, palette=4, held_out_colour="red",
                    eval_episodes=3, max_steps=4)
    read = []

    def spy(policy, seed, guidance=None):
        def act(vision, agent, instr):
            read.extend(toy_scene.detokenize(i) for i in instr)
            return np.zeros((len(instr), cfg.horizon, 2), np.float32)
        return act
    monkeypatch.setattr(evaluate, "policy_fn", spy)
    m = evaluate.held_out_measures(None, cfg)
    assert set(m) == {"phrase1_success", "phrase2_success", "held_out_phrasing_success", "choice_phrase1_words",
                      "choice_phrase2_words", "held_out_colour_success", "held_out_colour_seen_block",
                      "choice_held_out_colour_words"}
    template = lambda w: toy_scene.template_of(toy_scene.encode_instruction(w))  # noqa: E731
    # the phrasing splits: ID scenes (never red), in the two templates post-training did not see; the colour
    # split: red named, in the seen template (one thing held out at a time)
    assert {template(w) for w in read if "red" not in w.split()} == {1, 2}
    assert {template(w) for w in read if "red" in w.split()} == {0}
    assert m["held_out_colour_success"] == 0.0  # a policy that stands still does nothing
    assert evaluate.held_out_measures(None, RunConfig(eval_episodes=1)) == {}

# ---------------------------------------------------------------- the study's rules


def record(arm, seed, id_success, phrasing, colour, rho=1.0):
    cfg = generalisation.run_config(arm, rho, seed)
    return dict(arm=arm, rho=rho, seed=seed, config=cfg.saved(), curve=[], seconds=None,
                measures=dict(id_success=id_success, held_out_phrasing_success=phrasing,
                              held_out_colour_success=colour))


def test_the_plan_runs_every_arm_of_a_seed_before_the_next_seed():
    runs = generalisation.plan(seeds=(0, 1))
    assert runs[:len(generalisation.ARMS)] == [(a, 1.0, 0) for a in generalisation.ARMS]
    assert [r[2] for r in runs[:2 * len(generalisation.ARMS)]] == [0] * 8 + [1] * 8
    assert {r[1] for r in runs} == {1.0, 0.3} and runs[-1][1] == 0.3
    cfg = generalisation.run_config("aux_lm", 1.0, 3)
    assert (cfg.regime, cfg.pretrain_seed, cfg.aux_lm, cfg.held_out_colour, cfg.paraphrase) == \
        ("ambiguous", 3, 0.1, "red", 0)
    assert generalisation.run_config("baseline", 0.3, 0).regime == "graded"


def test_the_verdicts_follow_the_rule_worked_by_hand():
    ph_lf = [0.80, 0.70, 0.75, 0.85, 0.78, 0.72, 0.81, 0.79]
    ph_b = [0.30, 0.40, 0.35, 0.25, 0.33, 0.38, 0.29, 0.31]
    records = [record("langforce", s, 0.9, ph_lf[s], 0.5) for s in range(8)] + \
              [record("baseline", s, 0.9, ph_b[s], 0.5 + 0.01 * (s % 2)) for s in range(8)]
    v = {(x["arm"], x["other"]): x for x in generalisation.verdicts(records)}[("langforce", "baseline")]
    d = np.mean(ph_lf) - np.mean(ph_b)
    se = math.sqrt(np.var(ph_lf, ddof=1) / 8 + np.var(ph_b, ddof=1) / 8)
    assert v["phrasing_all"][0] == "passes" and f"{d:+.3f}" in v["phrasing_all"][1]
    assert d - 2.2 * se > 0  # the hand interval (t ~2.1 at these degrees of freedom) is above 0 too
    assert v["colour_all"][0].startswith("fails") or v["colour_all"][0].startswith("undecided")
    # an ID drop of more than 0.05 fails the same gain
    dropped = [dict(r, measures=dict(r["measures"], id_success=0.82)) if r["arm"] == "langforce" else r
               for r in records]
    v = {(x["arm"], x["other"]): x for x in generalisation.verdicts(dropped)}[("langforce", "baseline")]
    assert v["phrasing_all"][0] == "fails (ID success drops > 0.05)"
    # below competence on the gated verdict: 0.5 < 0.8 on every seed
    weak = [dict(r, measures=dict(r["measures"], id_success=0.5)) for r in records]
    v = {(x["arm"], x["other"]): x for x in generalisation.verdicts(weak)}[("langforce", "baseline")]
    assert v["phrasing_competent"][0] == "not decidable: below competence" and v["phrasing_all"][0] == "passes"


def test_the_floor_and_the_report(tmp_path):
    records = [record("vision_only", s, 0.2 + 0.02 * s, 0.2, 0.2) for s in range(4)]
    verdict, detail = generalisation.floor(records)
    assert verdict == "reproduced" and "chance 0.25" in detail
    assert generalisation.floor([record("vision_only", s, 0.9, 0.2, 0.2) for s in range(4)])[0] == "not reproduced"
    folder = tmp_path / "g"
    folder.mkdir()
    for r in records + [record("baseline", 0, 0.9, 0.3, 0.4)]:
        (folder / os.path.basename(generalisation.result_path(r["arm"], r["rho"], r["seed"]))).write_text(json.dumps(r))
    text = generalisation.write_report(str(folder), str(tmp_path / "g.md"))
    assert "| 1 | baseline | 1 | 1 | 0.90 |" in text and "| C2 | vision-only" in text and "reproduced" in text
    stored = record("baseline", 0, 0.9, 0.3, 0.4)
    stored["config"]["steps"] = 10
    (folder / "baseline_rho1_s0.json").write_text(json.dumps(stored))
    with pytest.raises(ValueError, match="other settings"):
        generalisation.pending([("baseline", 1.0, 0)], str(folder))
