"""evaluate.py: every measure of a trained policy on the toy world, and what each one would read at
chance.

A policy pi(a | v, l) acts on the scene v and the words l. The paper's question is which of the two
it acts on, and how much the words can tell it (I(l; a | v) <= H(l | v), Eq. 3). With n = n_tasks (4
by default: 2 blocks x 2 goals), the measures, each on fixed scenes (toy_data.eval_seeds) with fixed
sampling noise, so that the same seed gives the same number:

1. Closed-loop success (`closed_loop`, `rate`): the policy runs n_action_steps of each chunk;
     success = (1/N) sum_e 1[the instructed task of episode e is done]
   in distribution (`id_success`), with no cue (`ood_nocue_success`) and an unseen grey cue
   (`ood_novel_success`), and on training scenes whose instruction is blanked (`blank_success`) or
   shuffled across episodes (`shuffled_success`). Chance: a policy that finishes a task, picked
   uniformly, succeeds 1/n of the time it finishes one; one that finishes none, 0.
2. Counterfactual rates (`cf_block_words`, `cf_block_scene`, ... `cf_both_scene`): on scenes whose
   cue names another task than the words (another block, another goal, or both),
     words = P(first task done = instructed task),   scene = P(first task done = cue's task).
   Chance 1/n each; a policy that follows the vision shortcut has scene > words. On cf_both, the
   mixed outcomes (`cf_both_block_words`, `cf_both_goal_words`): the words' block in the cue's goal,
   and the cue's block in the words' goal (task t is block t // n_goals, goal t % n_goals), chance
   1/n each.
3. Task choice, open loop (`task_choice`, `choice_<split>_words`, `choice_cf_*_scene`): the first
   sampled chunk a^ of each scene against the expert's first chunks a*_t of every task t
   (`expert_chunk`; `expert_chunks` keeps a split's for the process),
     d_t = mean_(k, i) (a^_ki - a*_t,ki)^2,
     words = mean over scenes and tasks t' != task, where |a*_task - a*_t'|^2 > min_gap,
             of 1[d_task < d_t'],
     scene = the same over the pair (cue task, instructed task) only: 1[d_cue < d_task].
   Chance 1/2 (pairwise; a policy that sets out on a task drawn at random).
   `words_score` = mean(choice_ood_nocue_words, choice_cf_both_words): the task choice with no cue
   and against a contradicting cue, chance 1/2. NOTE: not in the paper; it shows which signal a
   policy acts on where closed-loop success is still near the floor.
4. Instruction NLLs (`instruction_nll`) on held-out demonstrations, from the acting branch (post:
   [v, l] or [v, l, Q], the LM sees v only) and, for langforce, the prior branch [v, Q, l]:
     nll_<branch>_token = -sum_b sum_j log p(l_bj | v_b, (H_Q^prior), l_b<j) / sum_b n_b
     nll_<branch>_instr = -(1/B) sum_b log p(l_b | v_b, ...)
   in nats per token and per instruction. Beside them `H_l_given_v`, the exact H(task | v) of the
   training regime (toy_env.task_entropy).
   Chance, an LM that knows nothing: log |V| = log 19 = 2.94 nats/token (toy_scene.VOCAB).
5. The policy's conditional mutual information (`conditional_mi`) on ambiguous scenes, the
   instruction uniform over the n tasks, by Bayes inversion with the head's exact log-likelihood
   (dit.log_prob):
     I(l; a | v) = E_v E_l E_(a ~ pi(. | v, l)) [log pi(a | v, l) - log (1/n) sum_l' pi(a | v, l')]
   (one sample a per (v, l)). It lies in [0, log n]; `cmi_frac` = I / log n. A policy that ignores
   the words: 0 (and 0 is where a policy at chance reads too).
6. Guided sampling (langforce, `guided_w<w>_*`): with the prior branch as the negative condition,
     v_w = v(H_Q^prior) + w (v(H_Q^post) - v(H_Q^prior)),   w in {0, 1, 2, 3}
   (w = 1: plain sampling), success with no cue and the words rate on cf_both (with guided_full also
   ID success and cf_both's scene rate). A baseline trained with a null instruction (p_null > 0,
   NOTE: beyond the paper) is guided the same way with the null as the negative. Chance as in 1
   and 2.
7. What the backbone keeps of pretrain.py's pretraining (`kept_measures`, `pre_*` before
   post-training): `grounding_mse`, a refitted linear readout's error from the word states to the
   named objects' (x, y) (chance `grounding_chance`), and `lm_nll_token`, the LM's NLL of words
   independent of the scene (floor `lm_nll_floor`, the language's own entropy): the paper's claim
   that the LLR keeps the VLM's language (Sec. on language after post-training).

`EvalConfig` holds what the measures need: the world, the chunk length and the evaluation budget;
runconfig.RunConfig extends it with the model and the training budget. The closed loop itself is
`rollout`: the world's envs in lockstep, driven by a batched policy callable (`policy_fn`). This
file imports the method's interface and the world, never train.py.
"""

import copy
import dataclasses
import functools
import math

import numpy as np
import torch

import toy_data
import toy_env
import toy_scene
from runconfig import EvalConfig
from langforce import LangForcePolicy
from tiny_vlm import TinyVLM
from toy_data import SEEDS, load_data, to_model_inputs


# -----------------------------------------------------------------------------
# the policy as the world's callable

def policy_fn(policy: LangForcePolicy, seed: int, guidance: float | None = None):
    """The batched callable that `rollout` drives; its sampling noise is fixed by `seed`."""
    device = next(policy.parameters()).device
    gen = torch.Generator(device).manual_seed(seed)

    def act(vision, agent, instr):
        x, ids, mask, state = to_model_inputs(vision, instr, agent, device)
        return policy.act(x, ids, mask, state=state, generator=gen, guidance=guidance).cpu().numpy()
    return act


def expert_chunk(env, seed: int, task: int, T: int) -> np.ndarray:
    """The expert's first T actions for `task` from the scene of `seed`, padded past its end with
    "stand still" as the datasets are (a zero step, or the last target again)."""
    env.reset(seed=seed, options={"task": task})
    chunk = np.zeros((T, 2), np.float32)
    for k in range(T):
        chunk[k] = toy_data.expert_action(env)
        if any(env.step(chunk[k])[2:4]):
            if env.cfg.action == "target":
                chunk[k + 1:] = chunk[k]
            break
    return chunk


@functools.lru_cache(maxsize=64)
def expert_chunks(env_cfg: "toy_env.EnvConfig", seeds: tuple[int, ...], T: int) -> np.ndarray:
    """`expert_chunk` for every task of every scene of `seeds`, (n_scenes, n_tasks, T, 2), read-only.
    NOTE: kept for the process: they are the same for every policy evaluated on these scenes, and a pool
    worker evaluates one run after another (the physics of 4 tasks x 100 scenes a split, each time)."""
    env = toy_env.PushEnv(env_cfg)
    chunks = np.stack([[expert_chunk(env, s, t, T) for t in range(env_cfg.n_tasks)] for s in seeds])
    chunks.setflags(write=False)
    return chunks


# -----------------------------------------------------------------------------
# the measures

def rollout(act, cfg: "toy_env.EnvConfig", n_episodes: int, seed: int = 0, n_action_steps: int = 1,
            instruction_override=None, obs: str = "objects") -> list[dict]:
    """Closed loop on the fixed scenes toy_data.eval_seeds(seed, n_episodes), all envs in lockstep.
    act(v (m, ...), agent float32 (m, 2), instruction int64 (m, L)) -> (m, T, 2) (policy_fn) is
    called on the m envs still running (in episode order), v being the `obs` entry of the
    observation ("pixels", uint8 (m, S, S, 3), or "objects"); the current n_action_steps of each
    chunk run. instruction_override changes what the policy reads (success is still judged on the
    env's task): "blank" (all PAD_ID), "shuffled" (a seeded cyclic shift across episodes: no episode
    keeps its own), or a function (M, L) -> (M, L). Returns per episode a dict: seed, task,
    cue_task, policy_task (task the read instruction names, -1 if none), completed (current task
    satisfied, or -1), success, steps."""
    if obs not in toy_env.OBS_KINDS:
        raise ValueError(f"obs={obs!r}: not one of {toy_env.OBS_KINDS}")
    seeds = toy_data.eval_seeds(seed, n_episodes)
    envs = [toy_env.PushEnv(cfg) for _ in seeds]
    current = [env.reset(seed=s)[0] for env, s in zip(envs, seeds)]
    instr, M = np.stack([o["instruction"] for o in current]), len(seeds)                 # (M, L)
    if instruction_override == "blank":
        instr = np.full_like(instr, toy_scene.PAD_ID)
    elif instruction_override == "shuffled":
        instr = instr[(np.arange(M) + (np.random.default_rng(seed).integers(1, M) if M > 1 else 0))
                      % M]
    elif callable(instruction_override):
        instr = np.asarray(instruction_override(instr), dtype=np.int64)
    elif instruction_override is not None:
        raise ValueError(f"instruction_override={instruction_override!r}: not 'blank', 'shuffled' "
                         "or a function")
    res = [{"seed": s, "task": env.task, "cue_task": env.cue_task,
            "policy_task": toy_scene.parse_instruction(i, cfg, env.colours),
            "completed": -1, "success": False, "steps": 0} for s, env, i in zip(seeds, envs, instr)]
    active = list(range(M))
    while active:
        chunk = np.asarray(act(np.stack([current[i][obs] for i in active]),
                               np.stack([current[i]["agent"] for i in active]), instr[active]))
        m = len(active)
        if (chunk.ndim != 3 or chunk.shape[0] != m or chunk.shape[1] < n_action_steps
                or chunk.shape[2] != 2):
            raise ValueError(f"act returned shape {chunk.shape}, "
                             f"expected ({m}, >={n_action_steps}, 2)")
        running = []
        for row, i in enumerate(active):
            for k in range(n_action_steps):
                current[i], _, term, trunc, info = envs[i].step(chunk[row, k])
                if res[i]["completed"] < 0 and info["satisfied"] >= 0:
                    res[i]["completed"] = info["satisfied"]
                if term or trunc:
                    break
            res[i].update(success=res[i]["success"] or bool(info["success"]), steps=envs[i].steps)
            if not (term or trunc):
                running.append(i)
        active = running
    return res


def closed_loop(policy, cfg: EvalConfig, split: str, override=None, guidance=None,
                seed: int = SEEDS["closed_loop"]) -> list[dict]:
    act = policy_fn(policy, seed=seed + SEEDS["closed_loop_noise"], guidance=guidance)
    return rollout(act, cfg.env_config(split), n_episodes=cfg.eval_episodes, seed=seed,
                   n_action_steps=cfg.n_action_steps,
                   instruction_override=override, obs=cfg.obs)


def rate(episodes, key) -> float:
    return float(np.mean([key(e) for e in episodes]))


def mixed_outcomes(episodes, n_goals: int) -> dict:
    """cf_both's two mixed outcomes: the first task done is the words' block in the cue's goal, or
    the cue's block in the words' goal."""
    def done(e, block_of, goal_of):
        return e["completed"] == e[block_of] // n_goals * n_goals + e[goal_of] % n_goals
    return dict(cf_both_block_words=rate(episodes, lambda e: done(e, "task", "cue_task")),
                cf_both_goal_words=rate(episodes, lambda e: done(e, "cue_task", "task")))


def task_choice(act, cfg: EvalConfig, split: str, seed: int = SEEDS["closed_loop"],
                min_gap: float = 0.25) -> dict:
    """Open loop, the first chunk of each scene: which task does it set out to do? Cheap, and
    informative where closed-loop success is at the floor.

    Pairwise: the sampled chunk "chooses" task t over task t' when it is nearer (mean squared) to
    the expert's chunk for t than for t'; a pair counts only where the two expert chunks differ by
    more than `min_gap` (early on, tasks that share a block can look alike). Returns, chance 0.5:
      words  the rate of choosing the instructed task over each other task,
      scene  (splits with a cue that contradicts the words) the rate of choosing the cue's task
             over it.
    """
    env_cfg = cfg.env_config(split)
    env = toy_env.PushEnv(env_cfg)
    # min_gap is in units of one control step: target positions ([-1, 1] over the arena) are scaled
    # to it
    scale = 1.0 if env_cfg.action == "delta" else env_cfg.arena / 2 / env_cfg.max_step_size
    seeds = toy_data.eval_seeds(seed, cfg.eval_episodes)
    first = [env.reset(seed=s) for s in seeds]
    obs = [o for o, _ in first]
    chunks = act(np.stack([o[cfg.obs] for o in obs]), np.stack([o["agent"] for o in obs]),
                 np.stack([o["instruction"] for o in obs]))  # act: the batched policy (policy_fn)
    words, scene = [], []
    every = expert_chunks(env_cfg, tuple(int(s) for s in seeds), cfg.horizon)      # (scenes, n, T, 2)
    for (_, info), experts, chunk in zip(first, every, chunks):
        experts, chunk = experts * scale, chunk * scale                            # (n, T, 2), (T, 2)
        dist = ((experts - chunk) ** 2).mean((1, 2))                                # (n,)
        task, cue = info["task"], info["cue_task"]
        for other in range(env_cfg.n_tasks):
            if other != task and ((experts[task] - experts[other]) ** 2).mean() > min_gap:
                words.append(dist[task] < dist[other])
                if other == cue:
                    scene.append(dist[cue] < dist[task])
    out = {f"choice_{split}_words": float(np.mean(words)) if words else float("nan")}
    if split.startswith("cf_"):
        out[f"choice_{split}_scene"] = float(np.mean(scene)) if scene else float("nan")
    return out


@torch.no_grad()
def instruction_nll(policy, cfg: EvalConfig) -> dict:
    """NLL of the instruction given v and given v, Q^prior (nats per token and per instruction)."""
    data = load_data(cfg, n_demos=40, seed=SEEDS["heldout_demos"])  # no training seed reaches it
    idx = np.arange(min(512, len(data["task"])))
    x, ids, mask, _ = to_model_inputs(data[cfg.obs][idx], data["instruction"][idx],
                                      device=cfg.device)
    out = {}
    orders = [("post", policy.acting_order)]
    if policy.cfg.mode == "langforce":
        orders.append(("prior", "prior"))
    for name, order in orders:
        b = policy.branch(x, ids, mask, order)
        out[f"nll_{name}_token"] = float(-(b.instr_logp.sum() / mask.sum()))
        out[f"nll_{name}_instr"] = float(-b.instr_logp.sum(1).mean())
    return out


@torch.no_grad()
def conditional_mi(policy, cfg: EvalConfig, n_scenes: int, seed: int = SEEDS["cmi_noise"],
                   ode_steps: int = 8) -> dict:
    """I(l; a | v) of the policy on ambiguous scenes with a uniform instruction, by Bayes inversion:
    mean over states and l of log pi(a | v, l) - log mean_l' pi(a | v, l'), with a ~ pi(. | v,
    l)."""
    env_cfg = dataclasses.replace(cfg.env_config(), regime="ambiguous", rho=0.0)
    env = toy_env.PushEnv(env_cfg)
    first, instr = [], []
    for s in toy_data.eval_seeds(SEEDS["cmi_scenes"], n_scenes):
        first.append(env.reset(seed=s)[0])
        instr += [toy_scene.encode_instruction(toy_scene.instruction_text(t, 1))
                  for t in env.task_names()]
    images, agent = np.stack([o[cfg.obs] for o in first]), np.stack([o["agent"] for o in first])
    n_l = env_cfg.n_tasks
    # every (state, instruction) pair: (n_scenes * n_l, ...), the scene's instructions in task order
    rep = lambda a: np.repeat(a, n_l, axis=0)
    x, ids, mask, state = to_model_inputs(rep(images), np.stack(instr), rep(agent), cfg.device)
    cond, cond_mask = policy.condition(x, ids, mask)
    gen = torch.Generator(cfg.device).manual_seed(seed)
    a = policy.head.sample(cond, cond_mask=cond_mask, state=state, generator=gen)   # (S*n_l, T, A)
    # score each sampled chunk under every instruction of its state
    pick = lambda t: t.view(n_scenes, 1, n_l, *t.shape[1:]) \
        .expand(-1, n_l, -1, *[-1] * (t.dim() - 1)).reshape(-1, *t.shape[1:])
    a_rep = a.view(n_scenes, n_l, 1, *a.shape[1:]).expand(-1, -1, n_l, -1, -1) \
        .reshape(-1, *a.shape[1:])
    logp = policy.head.log_prob(a_rep, pick(cond),
                                cond_mask=None if cond_mask is None else pick(cond_mask),
                                state=pick(state), steps=ode_steps).view(n_scenes, n_l, n_l)
    own = logp.diagonal(dim1=1, dim2=2)                                      # log pi(a_l | v, l)
    mix = torch.logsumexp(logp, dim=2) - math.log(n_l)                # log mean_l' pi(a_l | v, l')
    cmi = float((own - mix).mean())
    return dict(cmi_nats=cmi, cmi_frac=cmi / math.log(n_l))


# -----------------------------------------------------------------------------
# what post-training keeps of the stand-in VLM's pretraining: grounding and the instruction language

def word_states(out, at: np.ndarray) -> torch.Tensor:
    """The last-layer states (B, 3, D) at the slots `at` (B, 3) of the plain branch [v, l], word j
    at N_v + j."""
    D = out.hidden.shape[-1]
    pos = out.vision.shape[1] + torch.as_tensor(at, device=out.hidden.device)     # (B, 3)
    return out.hidden.gather(1, pos[..., None].expand(-1, -1, D))


def _ridge(x: torch.Tensor, y: torch.Tensor, eps: float = 1e-3) -> torch.Tensor:
    """The least-squares linear readout with a bias, (N, D), (N, k) -> (D + 1, k), ridge eps for
    rank safety."""
    x1 = torch.cat([x, torch.ones(len(x), 1, dtype=x.dtype)], 1).double()
    return torch.linalg.solve(x1.T @ x1 + eps * torch.eye(x1.shape[1], dtype=x1.dtype),
                              x1.T @ y.double())


@torch.no_grad()
def kept_measures(backbone, cfg: EvalConfig, prefix: str = "", n_scenes: int | None = None) -> dict:
    """What a stand-in VLM holds of its pretraining, on held-out ambiguous scenes (half with the
    agent and blocks moved anywhere) whose words are independent of the scene:
      grounding_mse     a linear readout fitted (least squares) on n_scenes scenes (default 5 per
                        closed-loop episode, at least 128), from the states of the colour word, the
                        place word and the last word to their objects' (x, y) as in pretraining,
                        then its mean squared error on n_scenes others; grounding_chance: the error
                        of predicting the fitted scenes' mean target ([-1, 1] arena coordinates);
      lm_nll_token      -sum log p(l | v) / tokens in the plain branch [v, l]; lm_nll_floor: the
                        same under the language's own distribution, log(templates x tasks) nats per
                        instruction.
    NOTE: a readout refitted on the backbone as it is, not the pretraining's kept frozen (those are
    discarded): post-training may rotate the states freely without losing where the objects are;
    this asks whether a linear readout can still find them, which is what the policy's head
    needs."""
    # the pretraining's world: every colour of the palette shown and named (the words' template
    # drawn anyway)
    env_cfg = dataclasses.replace(cfg.env_config(), regime="ambiguous", rho=0.0, held_out_colour="")
    device = next(backbone.parameters()).device
    n_scenes = n_scenes or max(128, 5 * cfg.eval_episodes)  # 128: 2x the readout's D + 1 unknowns
    feats = {}
    for name in ("probe_fit", "probe_test"):
        views, rows = toy_data.grounding_scenes(env_cfg, n_scenes, SEEDS[name], cfg.obs)
        instr = toy_data.free_instructions(env_cfg, n_scenes, np.random.default_rng(SEEDS[name]),
                                           rows)
        g = toy_data.grounding_targets(rows, instr, env_cfg.n_blocks)
        x, ids, mask, _ = to_model_inputs(views, instr, device=device)
        out = backbone.forward_branch(x, ids, mask, None, "plain")
        h = word_states(out, g["at"]).float().cpu()                                    # (n, 3, D)
        feats[name] = (h, torch.as_tensor(g["target"]), out.instr_logp.cpu(), mask.cpu(), instr)
    (h, y, _, _, _), (ht, yt, logp, mask, instr) = feats["probe_fit"], feats["probe_test"]
    word = _ridge(h[:, :2].flatten(0, 1), y[:, :4].reshape(-1, 2))  # colour and place words
    task = _ridge(h[:, 2], y[:, 4:])                                # the last word
    apply = lambda w, x: torch.cat([x, torch.ones(len(x), 1)], 1).double() @ w
    pred = torch.cat([apply(word, ht[:, :2].flatten(0, 1)).view(-1, 4), apply(task, ht[:, 2])], 1)
    n_instr = env_cfg.n_tasks * len(toy_scene.TEMPLATES)
    err = (pred - yt.double()) ** 2                                                   # (n, 8)
    out = {prefix + "grounding_mse": float(err.mean()),
           prefix + "grounding_chance": float(((yt - y.mean(0)) ** 2).mean()),
           prefix + "lm_nll_token": float(-(logp.sum() / mask.sum())),
           prefix + "lm_nll_floor": len(mask) * math.log(n_instr) / int(mask.sum())}
    # the same two measures on what was held out
    for group, rows in held_out_groups(instr, cfg).items():
        rows = torch.as_tensor(rows)
        out[f"{prefix}grounding_mse_{group}"] = float(err[rows].mean())
        out[f"{prefix}lm_nll_token_{group}"] = float(-(logp[rows].sum() / mask[rows].sum()))
    return out


def held_out_groups(instr: np.ndarray, cfg: EvalConfig) -> dict:
    """Which of the instructions (n, L) post-training saw and which it held out, as (n,) bool masks:
    by template where cfg.paraphrase fixes one (seen_phrasing, held_out_phrasing), by the colour
    they name where cfg.held_out_colour is set (seen_colours, held_out_colour). Empty where nothing
    is held out."""
    groups = {}
    if cfg.paraphrase >= 0:
        seen = np.array([toy_scene.template_of(ids) == cfg.paraphrase for ids in instr])
        groups.update(seen_phrasing=seen, held_out_phrasing=~seen)
    if cfg.held_out_colour:
        held = (instr == toy_scene.VOCAB.index(cfg.held_out_colour)).any(1)
        groups.update(seen_colours=~held, held_out_colour=held)
    return groups


def backbone_kept(policy, cfg: EvalConfig, pretrained: str | None = None) -> dict:
    """kept_measures of a stand-in VLM's backbone after post-training and, given the checkpoint it
    started from, before (pre_*). Empty for a Qwen3-VL backbone (its word slots are not [v,
    l]'s)."""
    if not isinstance(policy.backbone, TinyVLM):
        return {}
    m = kept_measures(policy.backbone, cfg)
    if pretrained:
        before = copy.deepcopy(policy.backbone)
        before.load_state_dict(torch.load(pretrained, weights_only=True, map_location=cfg.device))
        m.update(kept_measures(before, cfg, prefix="pre_"))
    return m


# -----------------------------------------------------------------------------
# what the VLM knew and post-training never showed: a held-out phrasing, a held-out colour

def held_out_measures(policy, cfg: EvalConfig) -> dict:
    """Closed-loop success and the open-loop task choice on what post-training held out (empty where
    it held out nothing), each on the closed-loop scenes with fixed noise, as `id_success` and
    `choice_train_words`:
      phrase<p>_success, choice_phrase<p>_words
          the ID scenes instructed in template p != cfg.paraphrase (H(task | v) and chance as ID:
          1/n, 1/2)
      held_out_phrasing_success
          their mean over the held-out templates
      held_out_colour_success, choice_held_out_colour_words
          split held_out_colour: one block has the held-out colour and the words name it,
          H(task | v) = log n_goals; chance 1/n (a task at random) and 1/2
      held_out_colour_seen_block
          there, the first task done moved the other, seen-colour block (the words' colour not
          followed)"""
    m, act = {}, policy_fn(policy, seed=SEEDS["choice_noise"])
    if cfg.paraphrase >= 0:
        held_out = [p for p in range(len(toy_scene.TEMPLATES)) if p != cfg.paraphrase]
        for p in held_out:
            phrased = dataclasses.replace(cfg, paraphrase=p)
            m[f"phrase{p}_success"] = rate(closed_loop(policy, phrased, "train"),
                                           lambda e: e["success"])
            m[f"choice_phrase{p}_words"] = task_choice(act, phrased, "train")["choice_train_words"]
        m["held_out_phrasing_success"] = float(np.mean([m[f"phrase{p}_success"] for p in held_out]))
    if cfg.held_out_colour:
        ep = closed_loop(policy, cfg, "held_out_colour")
        m["held_out_colour_success"] = rate(ep, lambda e: e["success"])
        n_goals = cfg.env_config().n_goals
        m["held_out_colour_seen_block"] = rate(ep, lambda e: e["completed"] >= 0 and
                                               e["completed"] // n_goals != e["task"] // n_goals)
        m.update(task_choice(act, cfg, "held_out_colour"))
    return m


# -----------------------------------------------------------------------------
# all of them

def all_measures(policy, cfg: EvalConfig, pretrained: str | None = None) -> dict:
    """Every behavioural and information metric of one trained policy; `pretrained`, the checkpoint
    its backbone started from (pretrain.py), adds kept_measures before post-training (pre_*) beside
    after."""
    m = {}
    ep = {s: closed_loop(policy, cfg, s) for s in toy_env.SPLITS}
    m["id_success"] = rate(ep["train"], lambda e: e["success"])
    for s in ("cf_block", "cf_goal", "cf_both"):
        m[f"{s}_words"] = rate(ep[s], lambda e: e["completed"] == e["task"])
        m[f"{s}_scene"] = rate(ep[s], lambda e: e["completed"] == e["cue_task"])
    m.update(mixed_outcomes(ep["cf_both"], cfg.env_config().n_goals))
    for s in ("ood_nocue", "ood_novel"):
        m[f"{s}_success"] = rate(ep[s], lambda e: e["success"])
    for o in ("blank", "shuffled"):
        m[f"{o}_success"] = rate(closed_loop(policy, cfg, "train", override=o),
                                 lambda e: e["success"])
    for s in toy_env.SPLITS:
        m.update(task_choice(policy_fn(policy, seed=SEEDS["choice_noise"]), cfg, s))
    # how much the policy acts on the words: task choice with no cue, and against the cue
    m["words_score"] = float(np.mean([m["choice_ood_nocue_words"], m["choice_cf_both_words"]]))
    m.update(held_out_measures(policy, cfg))
    m.update(instruction_nll(policy, cfg))
    m["H_l_given_v"] = toy_env.task_entropy(cfg.env_config())
    if cfg.cmi_scenes:
        m.update(conditional_mi(policy, cfg, cfg.cmi_scenes))
    # the prior, or the null, as the negative
    if (policy.cfg.mode == "langforce" or policy.cfg.p_null) and cfg.guidance:
        for w in (0.0, 1.0, 2.0, 3.0):
            m[f"guided_w{w:g}_ood_nocue"] = rate(closed_loop(policy, cfg, "ood_nocue", guidance=w),
                                                  lambda e: e["success"])
            cf = closed_loop(policy, cfg, "cf_both", guidance=w)
            m[f"guided_w{w:g}_cf_both_words"] = rate(cf, lambda e: e["completed"] == e["task"])
            if cfg.guided_full:
                m[f"guided_w{w:g}_cf_both_scene"] = rate(cf,
                                                         lambda e: e["completed"] == e["cue_task"])
                m[f"guided_w{w:g}_id_success"] = rate(closed_loop(policy, cfg, "train", guidance=w),
                                                      lambda e: e["success"])
    m.update(backbone_kept(policy, cfg, pretrained))
    return m


if __name__ == "__main__":
    # The task choice of three oracles on counterfactual scenes: the expert for the instructed task,
    # for the cue's task, and for a task drawn at random (chance: 1/2).
    cfg = EvalConfig(eval_episodes=16)
    env = toy_env.PushEnv(cfg.env_config("cf_both"))
    seeds = toy_data.eval_seeds(0, cfg.eval_episodes)
    infos = [env.reset(seed=s)[1] for s in seeds]
    oracles = {follow: np.stack([expert_chunk(env, s, info[key], cfg.horizon)
                                 for s, info in zip(seeds, infos)])
               for follow, key in (("the words", "task"), ("the scene", "cue_task"))}
    random_tasks = np.random.default_rng(0).integers(cfg.env_config().n_tasks, size=len(seeds))
    oracles["a die"] = np.stack([expert_chunk(env, s, int(t), cfg.horizon)
                                 for s, t in zip(seeds, random_tasks)])
    for follow, chunks in oracles.items():
        got = task_choice(lambda images, agent, instr: chunks, cfg, "cf_both")
        print(f"an oracle that follows {follow:9s}: task choice words "
              f"{got['choice_cf_both_words']:.2f}, scene {got['choice_cf_both_scene']:.2f}")
