"""The toy world's data: the scripted expert, the registry of fixed seeds, the datasets and their
caches.

`expert_action` solves the instructed task; `generate_dataset` records its successful episodes as
training arrays (one row per visited state, the next `horizon` actions as the chunk), cached in the
data folder by a hash of every setting. Demonstrations and evaluation scenes come from disjoint seed
ranges (`demo_seeds`, `eval_seeds`), and every fixed seed of the project is in `SEEDS`. The
pretraining's scenes and words (`grounding_scenes`, `free_instructions`, `grounding_targets`) are
here too. `to_model_inputs` turns arrays into the policy's tensors.
"""
import hashlib
import json
import math
import os
import sys
import warnings
import zipfile
import zlib
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from toy_env import ACTION_DIM, AGENT_DIM, REGIMES, EnvConfig, PushEnv
from toy_scene import (BLOCK_COLOURS, BLOCK_NAMES, GOAL_NAMES, MAX_INSTR_LEN, OBJECT_DIM,
                       OBJECT_KINDS, PAD_ID, TEMPLATES, VOCAB, detokenize, encode_instruction,
                       instruction_text, object_features, render, segment_distance, task_names)

# -----------------------------------------------------------------------------
# the fixed seeds

# demo seeds are < 10**9, evaluation seeds >= 10**9: disjoint by construction
EVAL_SEED_OFFSET = 10**9
# episode i of base seed s has seed s * 10**6 + i (+ the offset for evaluation)
_SEEDS_PER_BASE = 10**6
# Every fixed seed of the project. Scene bases (of demo_seeds or eval_seeds) own _SEEDS_PER_BASE
# episodes each, so distinct bases give disjoint scenes; training demos use the run's seed, in
# [0, heldout_demos). tests/test_evaluate.py checks that all the scene sets are pairwise disjoint.
SEEDS = dict(
    heldout_demos=999,     # demo_seeds: evaluate.instruction_nll's held-out demonstrations
    closed_loop=0,         # eval_seeds: closed-loop success, the task choice, the filmstrip, video
    cmi_scenes=9,          # eval_seeds: the ambiguous scenes of evaluate.conditional_mi
    gym_loop_check=500,    # eval_seeds: benchmarks/check_gym_loop.py, scenes no measure uses
    grounding=779,         # eval_seeds: the pretraining scenes (pretrain.pretrain_backbone)
    probe_fit=780,         # eval_seeds: the scenes evaluate.kept_measures fits its readout on
    probe_test=781,        # eval_seeds: the scenes it measures that readout and the LM's NLL on
    # noise, not scenes (torch generators)
    closed_loop_noise=1,   # the policy's sampling in closed loop (added to the scene base)
    choice_noise=2,        # the policy's sampling of the first chunks (evaluate.task_choice)
    cmi_noise=0,           # the chunks scored by evaluate.conditional_mi
    pretrain_init=12345,   # the initialisation of the pretrained stand-in VLM
    pretrain_batches=0,    # its batch order
)
DATA_VERSION = 4  # bump when the data-generating code changes, to invalidate cached datasets

# -----------------------------------------------------------------------------
# scripted expert


def _around(p, target, c, radius, turn=0.6):
    """Waypoint that goes round the disc (c, radius), the shorter way, if the path p -> target cuts
    it."""
    if segment_distance(c, p, target) >= radius:
        return target
    rel = p - c
    side = 1.0 if rel[0] * (target - c)[1] - rel[1] * (target - c)[0] > 0 else -1.0
    ca, sa = math.cos(side * turn), math.sin(side * turn)
    rot = np.array([ca * rel[0] - sa * rel[1], sa * rel[0] + ca * rel[1]])
    return c + rot / max(np.linalg.norm(rot), 1e-9) * (radius + 4.0)


def expert_action(env, rng=None, noise=0.0, task=None):
    """Scripted pusher for the instructed task (or `task`): go behind the block on the block-to-goal
    line (around it and the other blocks), push along the line, and when the contact drifts off the
    line step back and re-approach. Adds N(0, noise^2) to the step (then needs rng). float32 (2,),
    in the env's action semantics: the step, or the target it reaches (cfg.action "target")."""
    cfg = env.cfg
    bi, gi = divmod(env.task if task is None else task, cfg.n_goals)
    h, r = cfg.block_size / 2, cfg.agent_radius
    orbit = h * math.sqrt(2) + r + 6.0  # clear of the block's corners
    p, b, g = (np.array(env.agent.position), np.array(env.blocks[bi].position),
               np.asarray(env.goals[gi]))
    u = (g - b) / max(np.linalg.norm(g - b), 1e-9)
    n = np.array([-u[1], u[0]])
    rel = p - b
    along, lat, dist = rel @ u, rel @ n, np.linalg.norm(rel)
    if along < -h and abs(lat) < 0.4 * h and dist < orbit + 4.0:
        target = p + cfg.max_step_size * u - 0.5 * lat * n      # push, steering back onto the line
    elif dist < orbit - 2.0:
        target = b + rel / max(dist, 1e-9) * (orbit + 4.0)      # close but off the line: step back
    else:
        target = _around(p, b - orbit * u, b, orbit - 1.0)      # go behind the block
        for k, other in enumerate(env.blocks):
            if k != bi:
                target = _around(p, target, np.array(other.position), orbit)
    a = (target - p) / cfg.max_step_size
    a = a / max(1.0, np.abs(a).max())
    if noise > 0:
        a = np.clip(a + noise * rng.standard_normal(2), -1.0, 1.0)
    if cfg.action == "target":  # the point the step reaches, in the observation's [-1, 1] coords
        lo, hi = cfg.agent_radius, cfg.arena - cfg.agent_radius
        a = np.clip(p + a * cfg.max_step_size, lo, hi) * (2.0 / cfg.arena) - 1.0
    return a.astype(np.float32)

# -----------------------------------------------------------------------------
# datasets


def demo_seeds(seed, n):
    n_bases = EVAL_SEED_OFFSET // _SEEDS_PER_BASE
    if not (0 <= seed < n_bases and 0 <= n <= _SEEDS_PER_BASE):
        raise ValueError(f"seed={seed} must be in [0, {n_bases}) and "
                         f"n={n} in [0, {_SEEDS_PER_BASE}]")
    return [seed * _SEEDS_PER_BASE + i for i in range(n)]


def eval_seeds(seed, n):
    return [EVAL_SEED_OFFSET + s for s in demo_seeds(seed, n)]


def generate_dataset(cfg, n_demos, horizon, seed=0, cache_dir="data", noise=0.0, progress=None):
    """n_demos successful expert episodes on demo_seeds(seed, ...), one row per visited state
    (terminal state excluded): pixels uint8 (N, S, S, 3), objects float32 (N, n_objects,
    OBJECT_DIM), agent float32 (N, 2), instruction int64 (N, L), task, cue_task, episode int64 (N,),
    actions float32 (N, T, 2) = the actions executed from that state on (the expert's, noise
    included, so they replay exactly), padded past the episode's end with "stand still" (a zero
    step, or the last target again), action_is_pad bool (N, T); and episode_seed int64 (n_demos,).
    An episode the expert fails is skipped for the next seed. Cached in cache_dir as .npz keyed by a
    hash of all arguments (an unreadable cache file, e.g. truncated, is generated again with a
    warning naming it); progress=None shows a tqdm bar only on a tty."""
    if n_demos < 1 or horizon < 1:
        raise ValueError(f"n_demos={n_demos} and horizon={horizon} must be >= 1")
    key = json.dumps({"cfg": asdict(cfg), "n": n_demos, "T": horizon, "seed": seed, "noise": noise,
                      "v": DATA_VERSION}, sort_keys=True)
    path = Path(cache_dir) / f"push_{hashlib.sha1(key.encode()).hexdigest()[:16]}.npz"
    if path.exists():
        try:
            with np.load(path) as f:
                data = {k: f[k] for k in f.files}
            wrong = _dataset_problem(data, cfg, n_demos, horizon)
            if not wrong:
                return data
            warnings.warn(f"dataset cache {path} is not a dataset of these settings ({wrong}); "
                          "generating it again", stacklevel=2)
        # a cache: made again, not mended
        except (zipfile.BadZipFile, EOFError, ValueError, zlib.error, OSError) as e:
            warnings.warn(f"dataset cache {path} is unreadable ({type(e).__name__}: {e}); "
                          "generating it again", stacklevel=2)
    env, episodes, ep_seeds = PushEnv(cfg), [], []
    with tqdm(total=n_demos, disable=None if progress is None else not progress,
              desc="demos") as bar:
        for s in demo_seeds(seed, _SEEDS_PER_BASE):
            if len(ep_seeds) == n_demos:
                break
            obs, info = env.reset(seed=s)
            rng, frames, acts, done = np.random.default_rng([seed, s]), [], [], False
            while not done:
                frames.append(obs)
                acts.append(expert_action(env, rng, noise))
                obs, _, term, trunc, info = env.step(acts[-1])
                done = term or trunc
            if not info["success"]:
                continue
            L = len(acts)
            idx = np.arange(L)[:, None] + np.arange(horizon)                               # (L, T)
            still = np.zeros(2, np.float32) if cfg.action == "delta" else acts[-1]
            padded = np.concatenate([np.stack(acts), np.tile(still, (horizon, 1))])  # (L + T, 2)
            episodes.append({"pixels": np.stack([f["pixels"] for f in frames]),
                             "objects": np.stack([f["objects"] for f in frames]),
                             "agent": np.stack([f["agent"] for f in frames]),
                             "instruction": np.repeat(obs["instruction"][None], L, 0),
                             "task": np.full(L, info["task"], np.int64),
                             "cue_task": np.full(L, info["cue_task"], np.int64),
                             "episode": np.full(L, len(ep_seeds), np.int64),
                             "actions": padded[idx], "action_is_pad": idx >= L})
            ep_seeds.append(s)
            bar.update(1)
    data = {k: np.concatenate([e[k] for e in episodes]) for k in episodes[0]}
    data["episode_seed"] = np.array(ep_seeds, np.int64)
    # write then rename: parallel runs may race
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(tmp, **data)
        os.replace(tmp, path)
    except OSError as e:  # a full or read-only folder: the data are here, only the cache is lost
        tmp.unlink(missing_ok=True)
        warnings.warn(f"dataset cache {path} cannot be written ({type(e).__name__}: {e}); the data "
                      "are used uncached and generated again next time: free space there, or "
                      "choose another folder (train.py --data-dir)", stacklevel=2)
    return data


def _dataset_problem(data, cfg, n_demos, horizon):
    """What makes `data` other than generate_dataset's output for these arguments ('' if nothing): a
    missing or extra key, a dtype, a shape, or a value that is not finite."""
    S, N = cfg.image_size, len(data.get("task", ()))
    want = {"pixels": (np.uint8, (N, S, S, 3)),
            "objects": (np.float32, (N, cfg.n_objects, OBJECT_DIM)),
            "agent": (np.float32, (N, AGENT_DIM)), "instruction": (np.int64, (N, MAX_INSTR_LEN)),
            "task": (np.int64, (N,)), "cue_task": (np.int64, (N,)), "episode": (np.int64, (N,)),
            "actions": (np.float32, (N, horizon, ACTION_DIM)),
            "action_is_pad": (np.bool_, (N, horizon)), "episode_seed": (np.int64, (n_demos,))}
    if set(data) != set(want):
        missing, extra = sorted(set(want) - set(data)), sorted(set(data) - set(want))
        return "; ".join(([f"lacks {', '.join(missing)}"] if missing else []) +
                         ([f"holds unknown {', '.join(extra)}"] if extra else []))
    for k, (dtype, shape) in want.items():
        if data[k].dtype != dtype or data[k].shape != shape:
            return f"{k} is {data[k].dtype} {data[k].shape}, expected {np.dtype(dtype)} {shape}"
        if data[k].dtype.kind == "f" and not np.isfinite(data[k]).all():
            return f"{k} holds NaN or inf"
    return ""


# the environment variable naming the cache folder (train.py's --data-dir)
DATA_DIR = "LANGFORCE_DATA_DIR"


def data_dir() -> str:
    """The folder of the cached datasets and pretrained backbones: $LANGFORCE_DATA_DIR, else data/
    in the working directory. An environment variable, so that the spawned processes of a command
    see it too."""
    return os.environ.get(DATA_DIR) or "data"


def load_data(cfg, n_demos: int, seed: int) -> dict:
    """The expert demonstrations of a run's world (cfg: a runconfig.EvalConfig), from the data
    folder's cache."""
    return generate_dataset(cfg.env_config(), n_demos=n_demos, horizon=cfg.horizon, seed=seed,
                            cache_dir=data_dir(), progress=False)


# grounding scenes and scene-free instructions: what pretrain.py teaches and
# evaluate.kept_measures reads

XY = slice(len(OBJECT_KINDS), len(OBJECT_KINDS) + 2)  # the (x, y) columns of an object row


def grounding_scenes(env_cfg, n_scenes: int, seed: int, obs: str,
                     moved: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Scenes of env_cfg on eval_seeds(seed, n_scenes): their `obs` view and their object rows (n,
    N_obj, F). In a fraction `moved` of them the agent and the blocks are moved anywhere in the
    arena (angles drawn anew; overlaps allowed: nothing is simulated), so that the rows, not the
    layout's statistics (blocks in the middle, goals at the sides), tell where each object is."""
    env, rng = PushEnv(env_cfg), np.random.default_rng(seed)
    A, m, r = env_cfg.arena, env_cfg.block_size / 2 * math.sqrt(2), env_cfg.agent_radius
    views, rows = [], []
    for s in eval_seeds(seed, n_scenes):
        env.reset(seed=s)
        st = env.get_state()
        if rng.random() < moved:
            st.agent = rng.uniform(r, A - r, 2)
            st.blocks = np.column_stack([rng.uniform(m, A - m, (env_cfg.n_blocks, 2)),
                                         rng.uniform(0, math.pi / 2, env_cfg.n_blocks)])
        f = object_features(st, env_cfg)
        views.append(f if obs == "objects" else render(st, env_cfg, env_cfg.image_size))
        rows.append(f)
    return np.stack(views), np.stack(rows)


def row_colours(rows: np.ndarray, n_blocks: int) -> np.ndarray:
    """(n, n_blocks) the blocks' colours of object rows (n, N_obj, F), indices into BLOCK_NAMES,
    read off the rows' RGB columns (which hold the rendered colour exactly)."""
    rgb = rows[:, 1:1 + n_blocks, -3:]                                      # (n, n_blocks, 3)
    table = np.asarray(BLOCK_COLOURS, np.float64) / 255.0                   # (colours, 3)
    return np.abs(rgb[:, :, None].astype(np.float64) - table).sum(-1).argmin(-1)


def free_instructions(env_cfg, n: int, rng: np.random.Generator,
                      rows: np.ndarray | None = None) -> np.ndarray:
    """(n, L) ids of instructions whose task and template are uniform and independent of any scene.
    With a palette (env_cfg.palette) the blocks' colours differ by scene: each instruction names its
    task's block by the colour it has in its scene, read off that scene's object rows (n, N_obj, F),
    which it then needs."""
    names = task_names(env_cfg)
    table = np.stack([[encode_instruction(instruction_text(t, p)) for p in range(len(TEMPLATES))]
                      for t in names])                              # (n_tasks, templates, L)
    task, template = rng.integers(env_cfg.n_tasks, size=n), rng.integers(len(TEMPLATES), size=n)
    if not env_cfg.palette:
        return table[task, template]
    if rows is None or len(rows) != n:
        raise ValueError(f"palette {env_cfg.palette}: the words name each scene's colours, so the "
                         f"{n} scenes' object rows are needed, got "
                         f"{None if rows is None else len(rows)}")
    return np.stack([encode_instruction(instruction_text(task_names(env_cfg, c)[t], p))
                     for c, t, p in zip(row_colours(rows, env_cfg.n_blocks), task, template)])


def grounding_targets(rows: np.ndarray, ids: np.ndarray, n_blocks: int) -> dict:
    """Where the words of each instruction point. `at` (B, 3): the slots of its colour word, its
    place word and its last word; `target` (B, 8): the (x, y) of the block row of the colour the
    colour word names, of the goal row the place word names, and, for the last word, both (the
    task's block, then its goal)."""
    kind = np.full(len(VOCAB), -1)
    kind[[VOCAB.index(w) for w in BLOCK_NAMES]] = np.arange(len(BLOCK_NAMES))
    place = np.full(len(VOCAB), -1)
    place[[VOCAB.index(w) for w in GOAL_NAMES]] = np.arange(len(GOAL_NAMES))
    B = len(ids)
    colour_at, place_at = (kind[ids] >= 0).argmax(1), (place[ids] >= 0).argmax(1)
    last_at = (ids != PAD_ID).sum(1) - 1
    colour, goal = kind[ids[np.arange(B), colour_at]], place[ids[np.arange(B), place_at]]
    if (colour < 0).any() or (goal < 0).any():
        raise ValueError("every instruction must name a block and a goal")
    is_named = row_colours(rows, n_blocks) == colour[:, None]               # (B, n_blocks)
    if not is_named.any(1).all():
        raise ValueError(f"instruction {int((~is_named.any(1)).argmax())} names a colour no block "
                         "of its scene has")
    block = is_named.argmax(1)
    b_xy, g_xy = rows[np.arange(B), 1 + block, XY], rows[np.arange(B), 1 + n_blocks + goal, XY]
    return dict(at=np.stack([colour_at, place_at, last_at], 1),
                target=np.concatenate([b_xy, g_xy, b_xy, g_xy], 1).astype(np.float32))


def to_model_inputs(vision: np.ndarray, instr: np.ndarray, agent: np.ndarray | None = None,
                    device="cpu"):
    """v as images uint8 (B, H, W, 3) or object rows float32 (B, N_v, F); int (B, L); float (B, 2)
    -> the policy's tensors."""
    x = torch.as_tensor(vision, device=device)
    # (B, 3, H, W) images or (B, N_v, F) object rows
    x = x.permute(0, 3, 1, 2).float().div(255.0) if x.dtype == torch.uint8 else x.float()
    ids = torch.as_tensor(instr, dtype=torch.long, device=device)
    state = None if agent is None else torch.as_tensor(agent, dtype=torch.float32, device=device)
    return x, ids, ids != PAD_ID, state


if __name__ == "__main__":
    # a filmstrip of the expert solving one task in each regime
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    regimes = [EnvConfig(regime=r, rho=0.3 if r == "graded" else 0.0) for r in REGIMES]
    n_frames = 8
    fig = plt.figure(figsize=(1.6 * n_frames, 2.1 * len(regimes)))
    for sub, cfg, seed in zip(fig.subfigures(len(regimes), 1), regimes,
                              eval_seeds(0, len(regimes))):
        env = PushEnv(cfg, render_mode="rgb_array")
        obs, info = env.reset(seed=seed)
        frames, done = [env.render()], False
        while not done:
            obs, _, term, trunc, info = env.step(expert_action(env))
            frames.append(env.render())
            done = term or trunc
        text = detokenize(obs["instruction"])
        sub.suptitle(f"{cfg.regime}{f' rho={cfg.rho}' if cfg.regime == 'graded' else ''}: '{text}' "
                     f"(task {info['task']}, cue says {info['cue_task']}), "
                     f"success={info['success']}", fontsize=9)
        for ax, t in zip(sub.subplots(1, n_frames),
                         np.linspace(0, len(frames) - 1, n_frames).round().astype(int)):
            ax.imshow(frames[t])
            ax.set_axis_off()
            ax.set_title(f"t={t}", fontsize=8)
        print(f"{cfg.regime:13s} '{text}' steps={env.steps} success={info['success']}")
    out = sys.argv[1] if len(sys.argv) > 1 else "expert_filmstrip.png"
    fig.savefig(out, dpi=80)
    print(f"wrote {out}")
