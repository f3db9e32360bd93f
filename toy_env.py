"""
A 2D pushing world whose scene-to-instruction map is deterministic, ambiguous or graded.

The paper's diagnosis (Eq.1-3): pi(a|v,l) = p(l|a,v) p(a|v) / p(l|v), and the words can carry at most
I(l; a | v) <= H(l | v) nats about the action (Eq.3). When the scene v fixes the task, H(l|v) = 0 and a
policy may ignore the words (the vision shortcut, Eq.2). This world makes H(l|v) a knob.

World: pymunk, quasi-static as in Push-T (gravity 0, space damping 0: bodies lose their velocity every
substep and move only while pushed; friction on the shapes). A walled square arena, a round agent,
`n_blocks` square blocks of distinct colours, `n_goals` round goal zones named by where they lie (left,
right, top, bottom). The agent is a dynamic body pulled to a kinematic target by a force-bounded pivot
joint, so it cannot cross a wall nor squeeze a block through one. Control 10 Hz, physics 100 Hz. An
action is 2 numbers, clipped to [-1, 1] and cast to float32 inside the env (so a float32 dataset replays
bit-exactly), read by `EnvConfig.action`:
  "delta"   the agent's target moves by action * max_step_size (per axis) from the agent;
  "target"  the action is an absolute target position, arena coordinates scaled to [-1, 1] like the
            "agent" observation; the target moves towards it by at most max_step_size per axis. The two
            give the same physics for the same intended target (the expert's episodes are identical);
            "target" is what Diffusion Policy predicts on Push-T (absolute positions, normalised), and
            what the training code uses: a chunk of positions does not drift as a chunk of steps does.
World y points down, like image rows.

Observations: the rendered RGB image ("pixels"), and `object_features` ("objects"), one row per object
(agent, blocks, goals, the cue mark): kind, position, the block's angle as (cos 4 theta, sin 4 theta) (a
square looks the same every quarter turn), and the RGB colour as drawn (the cue blended over the floor by
cue_strength, as in the image). The rows are what a perfect detector would report: the cue is exactly as
visible as in the image (its colour, nothing more), and the words still have to be bound to the objects by
the model.

Tasks: t = block * n_goals + goal, instructed by one of three templates of different lengths over the
fixed VOCAB ("red block to left goal", "push the red block to the left goal", ...), as token ids padded
with PAD_ID. Success: the task's block centre is in the task's goal zone and no other block centre is.

The cue and H(l|v): every layout has a floor mark (a disc), the cue value c drawn uniformly over the tasks.
`cue_kind` says how the mark shows c: "colour" (the default), a disc of the c-th of n_tasks cue colours at a
random place clear of everything; "goal_block", a disc in the middle of c's goal zone in the colour of c's
block, so the mark names the task by its parts, as the words do (a block's colour and a goal). Either way
the layout is the same for a seed (the same draws place every object). Layout and cue come from one random
stream and the task from another, so a seed gives the same layout in every regime and split. With n =
n_tasks:
  deterministic: task = c                         H(task|v) = 0
  ambiguous:     task ~ U(all tasks), ignores c   H(task|v) = log n
  graded:        ambiguous with probability rho, else task = c; ambiguous scenes are not marked, so
                 p(task|v) is 1 - rho + rho/n on c and rho/n elsewhere (task_entropy).
Every layout admits every task (blocks start outside all goals with clear straight paths), so "drawn
from the tasks the scene admits" is uniform over all: layouts and the task marginal (uniform) are the
same in every regime. Splits: train; cf_block / cf_goal / cf_both (the instruction's task differs from
c in the block only / the goal only / both); ood_nocue (no mark) and ood_novel (a grey mark, a colour
no training scene has), where the task is uniform and the image does not depend on it.

How the cue was chosen: learnable, and about as easy as the words (docs/notes.md section 6, where the
probe that set its default is measured). The words name the task by two tokens (a colour and a place
word, at positions that depend on the paraphrase), a lookup a small encoder learns fast. A mark's colour
is its visual analogue: a few pixels whose RGB value indexes the task. It lies at a random place (a fixed
pixel would be easier than the words), clear of goals, blocks and agent at reset. `cue_strength` is its
blend weight over the floor (1 = full contrast; it scales the signal's gradient, hence how fast it is
learned); `python claims.py --calibrate` calibrates it on the policies' own models.

NOTE: episodes end on success; by default (terminate_on_any) an episode ends when ANY task is
satisfied, so the first task done is the outcome: "followed the words" (satisfied == task) vs
"followed the scene" (satisfied == cue_task) is unambiguous.
"""
import functools
import hashlib
import json
import math
import os
import sys
import warnings
import zipfile
import zlib
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import gymnasium
import numpy as np
import pymunk
from tqdm import tqdm

# -----------------------------------------------------------------------------
# vocabulary, colours, constants

BLOCK_NAMES = ["red", "blue", "green", "yellow"]
GOAL_NAMES = ["left", "right", "top", "bottom"]
TEMPLATES = [  # paraphrases of different lengths (5, 8 and 11 words)
    "{b} block to {g} goal",
    "push the {b} block to the {g} goal",
    "slide the {b} block all the way into the {g} zone",
]
VOCAB = ["<pad>", "block", "to", "goal", "push", "the", "slide", "all", "way", "into", "zone",
         *BLOCK_NAMES, *GOAL_NAMES]
PAD_ID = 0
MAX_INSTR_LEN = 12
_WORD_ID = {w: i for i, w in enumerate(VOCAB)}

FLOOR, GOAL_COLOUR, AGENT_COLOUR = (226, 226, 226), (178, 178, 178), (45, 45, 45)
BLOCK_COLOURS = [(215, 40, 40), (40, 90, 230), (30, 160, 60), (230, 195, 25)]
CUE_COLOURS = [(255, 140, 0), (0, 190, 190), (170, 60, 220), (250, 110, 180),
               (140, 90, 40), (150, 215, 40), (30, 30, 120), (0, 115, 90)]
NOVEL_CUE_COLOUR = (110, 110, 110)  # achromatic: unlike every training cue colour

REGIMES = ("deterministic", "ambiguous", "graded")
CUE_KINDS = ("colour", "goal_block")
ACTIONS = ("delta", "target")
OBJECT_KINDS = ("agent", "block", "goal", "cue")
OBJECT_DIM = len(OBJECT_KINDS) + 7  # kind one-hot, x, y, cos 4 theta, sin 4 theta, r, g, b
ACTION_DIM = 2   # an action: a step or a target of the agent, (x, y)
AGENT_DIM = 2    # the "agent" observation: its position (x, y) in [-1, 1]
OBS_KINDS = ("objects", "pixels")  # the observation entries a policy may read as v
OBS_TYPES = (None, "pixels", "pixels_agent_pos", "environment_state_agent_pos")  # PushEnv(obs_type=...)
SPLITS = ("train", "cf_block", "cf_goal", "cf_both", "ood_nocue", "ood_novel")
EVAL_SEED_OFFSET = 10**9  # demo seeds are < 10**9, evaluation seeds >= 10**9: disjoint by construction
_SEEDS_PER_BASE = 10**6   # episode i of base seed s has seed s * 10**6 + i (+ the offset for evaluation)
# Every fixed seed of the project. Scene bases (of demo_seeds or eval_seeds) own _SEEDS_PER_BASE episodes
# each, so distinct bases give disjoint scenes; training demos use the run's seed, in [0, heldout_demos).
# tests/test_evaluate.py checks that all the scene sets are pairwise disjoint.
SEEDS = dict(
    heldout_demos=999,     # demo_seeds: evaluate.instruction_nll's held-out demonstrations
    closed_loop=0,         # eval_seeds: closed-loop success, the task choice, the filmstrip and video
    cmi_scenes=9,          # eval_seeds: the ambiguous scenes of evaluate.conditional_mi
    gym_loop_check=500,    # eval_seeds: benchmarks/check_gym_loop.py, scenes no measure uses
    captions=777,          # eval_seeds: the pretraining captions (pretrain.pretrain_backbone)
    heldout_captions=778,  # eval_seeds: evaluate.caption_nll
    grounding=779,         # eval_seeds: the pretraining scenes (pretrain.pretrain_backbone)
    probe_fit=780,         # eval_seeds: the scenes evaluate.kept_measures fits its grounding readout on
    probe_test=781,        # eval_seeds: the scenes it measures that readout and the LM's NLL on
    # noise, not scenes (torch generators)
    closed_loop_noise=1,   # the policy's sampling in closed loop (added to the scene base)
    intent_noise=2,        # the policy's sampling of the first chunks (evaluate.intent)
    cmi_noise=0,           # the chunks scored by evaluate.conditional_mi
    pretrain_init=12345,   # the initialisation of the pretrained stand-in VLM
    pretrain_batches=0,    # its batch order
)
DATA_VERSION = 4          # bump when the data-generating code changes, to invalidate cached datasets


def tokenize(text):
    """Lower-cased whitespace split to token ids (no padding); ValueError names an unknown word."""
    ids = []
    for w in text.lower().split():
        if w not in _WORD_ID:
            raise ValueError(f"unknown word {w!r} in instruction {text!r}")
        ids.append(_WORD_ID[w])
    return ids


def detokenize(ids):
    return " ".join(VOCAB[int(i)] for i in ids if int(i) != PAD_ID)


def encode_instruction(text):
    """(MAX_INSTR_LEN,) int64 token ids, right-padded with PAD_ID."""
    ids = tokenize(text)
    if len(ids) > MAX_INSTR_LEN:
        raise ValueError(f"instruction {text!r} has {len(ids)} tokens > MAX_INSTR_LEN={MAX_INSTR_LEN}")
    return np.array(ids + [PAD_ID] * (MAX_INSTR_LEN - len(ids)), dtype=np.int64)


def instruction_text(task, paraphrase=0):
    """task: (block_name, goal_name), e.g. ("red", "left"), as listed by task_names(cfg)."""
    return TEMPLATES[paraphrase].format(b=task[0], g=task[1])


def parse_instruction(ids, cfg):
    """Task index named by token ids, or -1 if they name no single block and goal (e.g. blank)."""
    words = detokenize(ids).split()
    blocks = [BLOCK_NAMES.index(w) for w in words if w in BLOCK_NAMES[:cfg.n_blocks]]
    goals = [GOAL_NAMES.index(w) for w in words if w in GOAL_NAMES[:cfg.n_goals]]
    return blocks[0] * cfg.n_goals + goals[0] if len(blocks) == 1 and len(goals) == 1 else -1

# -----------------------------------------------------------------------------
# config and the knob H(l|v)


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines the world: the tasks and the knob H(l|v), the cue, the observation and the
    episode, the geometry and the physics. Validated on construction (a bad value raises naming it)."""
    # tasks and the knob H(l|v)
    n_blocks: int = 2               # blocks, BLOCK_NAMES[:n_blocks]; 3 need arena=320, 4 do not fit
    n_goals: int = 2                # goal zones, GOAL_NAMES[:n_goals]; 3 need arena=320, 4 do not fit
    regime: str = "deterministic"   # how the task depends on the cue: one of REGIMES
    rho: float = 0.0                # graded regime only: fraction of ambiguous scenes
    split: str = "train"            # one of SPLITS; reset(options={"split": ...}) overrides it
    paraphrase: int = -1            # template index used for every instruction, -1 = uniform over TEMPLATES
    # the cue
    cue_strength: float = 1.0       # blend weight of the cue colour over the floor, in [0, 1]
    cue_radius: float = 22.0        # radius of the cue mark, world units
    cue_kind: str = "colour"        # what the mark shows, one of CUE_KINDS (the module docstring says how)
    # observation and episode
    image_size: int = 32            # side of the observed RGB image, pixels
    render_size: int = 256          # side of env.render() frames (figures)
    max_steps: int = 80             # control steps before truncation (the expert needs ~13, p95 ~21)
    terminate_on_any: bool = True   # end when any task is satisfied (False: only on success)
    # geometry and physics (world units, seconds)
    arena: float = 256.0            # side of the square arena
    agent_radius: float = 12.0      # the round agent (3 px across at 32x32)
    block_size: float = 32.0        # side of a square block
    goal_radius: float = 40.0       # large zones make pushing forgiving for a learned policy
    max_step_size: float = 16.0     # displacement of an action of 1, per axis, per control step
    action: str = "delta"           # one of ACTIONS: the action moves the target ("delta") or is the target
    control_hz: int = 10            # actions per simulated second
    substeps: int = 10              # physics steps per control step
    friction: float = 0.5           # on every shape; a contact uses the product of the two
    agent_max_force: float = 1e5    # pivot-joint force bound: pushes two blocks, squeezes none through a wall

    def __post_init__(self):
        for name, allowed in (("regime", REGIMES), ("split", SPLITS), ("action", ACTIONS), ("cue_kind", CUE_KINDS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r}, expected one of {allowed}")
        for name, lo, hi in (("rho", 0, 1), ("cue_strength", 0, 1), ("n_blocks", 1, len(BLOCK_NAMES)),
                             ("n_goals", 1, len(GOAL_NAMES)), ("paraphrase", -1, len(TEMPLATES) - 1)):
            if not lo <= getattr(self, name) <= hi:
                raise ValueError(f"{name}={getattr(self, name)} must be in [{lo}, {hi}]")
        if self.n_tasks > len(CUE_COLOURS):
            raise ValueError(f"n_blocks*n_goals={self.n_tasks} > {len(CUE_COLOURS)} cue colours")
        if self.split.startswith("cf_") and not _split_candidates(self, self.split, 0):
            raise ValueError(f"split={self.split!r} is empty with {self.n_blocks} blocks x {self.n_goals} goals")
        for name in ("image_size", "render_size", "max_steps", "control_hz", "substeps", "arena", "agent_radius",
                     "block_size", "goal_radius", "cue_radius", "max_step_size", "agent_max_force"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)} must be > 0")

    @property
    def n_tasks(self):
        return self.n_blocks * self.n_goals

    @property
    def n_objects(self):
        """Rows of object_features: the agent, the blocks, the goals and the cue mark."""
        return 1 + self.n_blocks + self.n_goals + 1


def task_names(cfg):
    """[(block_name, goal_name)] in task-index order."""
    return [(b, g) for b in BLOCK_NAMES[:cfg.n_blocks] for g in GOAL_NAMES[:cfg.n_goals]]


def _split_candidates(cfg, split, cue):
    """Tasks a counterfactual split may instruct when the cue implies task `cue`."""
    same_block, same_goal = {"cf_block": (False, True), "cf_goal": (True, False), "cf_both": (False, False)}[split]
    cb, cg = divmod(cue, cfg.n_goals)
    return [t for t in range(cfg.n_tasks)
            if (t // cfg.n_goals == cb) == same_block and (t % cfg.n_goals == cg) == same_goal]


def _ambiguous_fraction(cfg):
    return {"deterministic": 0.0, "ambiguous": 1.0, "graded": cfg.rho}[cfg.regime]


def task_entropy(cfg):
    """Exact H(task | v) in nats for cfg's regime and split.

    The task depends on v only through the drawn cue colour c (uniform), so H(task|v) = H(task|c):
    train: the entropy of the mixture (1 - rho) onehot(c) + rho U, i.e. -(q log q + (n-1) p log p) with
    p = rho/n, q = 1 - rho + p (0 deterministic, log n ambiguous; rho log n would hold only if the
    ambiguous scenes were marked); cf splits: log(#tasks contradicting c as the split asks); ood splits
    and cue_strength 0: log n. H(l|v) adds the paraphrase choice: instruction_entropy.
    """
    n = cfg.n_tasks
    if cfg.split in ("ood_nocue", "ood_novel") or cfg.cue_strength == 0.0:
        return math.log(n)
    if cfg.split != "train":
        return math.log(len(_split_candidates(cfg, cfg.split, 0)))
    p = _ambiguous_fraction(cfg) / n
    q = 1.0 - n * p + p
    return -(q * math.log(q) + ((n - 1) * p * math.log(p) if p > 0 else 0.0))


def instruction_entropy(cfg):
    """H(l | v) in nats: the task entropy plus that of the (independent, uniform) paraphrase."""
    return task_entropy(cfg) + (math.log(len(TEMPLATES)) if cfg.paraphrase < 0 else 0.0)

# -----------------------------------------------------------------------------
# scene state, layout sampling, rendering


@dataclass
class State:
    """Everything the renderer draws, in world units."""
    agent: np.ndarray       # (2,)
    blocks: np.ndarray      # (n_blocks, 3): x, y, angle
    goals: np.ndarray       # (n_goals, 2)
    cue_pos: np.ndarray     # (2,)
    cue_colour: tuple       # RGB, or None when the cue is absent


def _seg_dist(p, a, b):
    """Distance from point p to the segment a-b (plain floats: it runs in rejection loops)."""
    dx, dy = b[0] - a[0], b[1] - a[1]
    s = min(max(((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / max(dx * dx + dy * dy, 1e-9), 0.0), 1.0)
    return math.hypot(p[0] - a[0] - s * dx, p[1] - a[1] - s * dy)


def _draw(rng, lo, hi, ok, tries=128):
    """A uniform point of the box with corners lo, hi accepted by ok(point), or None."""
    for p in rng.uniform(lo, hi, (tries, 2)).tolist():
        if ok(p):
            return np.array(p)
    return None


def _far(p, points, dist):
    return all(math.dist(p, q) >= dist for q in points)


def _try_layout(cfg, rng):
    """Goals, blocks, agent and cue mark placed one by one; None if a placement fails."""
    A, R, r, rc = cfg.arena, cfg.goal_radius, cfg.agent_radius, cfg.cue_radius
    diag = cfg.block_size / 2 * math.sqrt(2)  # a block's circumradius
    m = diag + 2 * r + 10                     # room to stand behind a block on any side
    lo, hi, band = 0.17 * A, 0.30 * A, (0.28 * A, 0.72 * A)
    regions = [((lo, band[0]), (hi, band[1])), ((A - hi, band[0]), (A - lo, band[1])),  # left, right
               ((band[0], lo), (band[1], hi)), ((band[0], A - hi), (band[1], A - lo))]  # top, bottom
    goals, blocks = [], []
    for j in range(cfg.n_goals):
        goals.append(_draw(rng, *regions[j], lambda p: _far(p, goals, 2 * R + 16)))
        if goals[-1] is None:
            return None
    for i in range(cfg.n_blocks):
        blocks.append(_draw(rng, (m, m), (A - m, A - m),
                            lambda p: _far(p, goals, R + diag + 4) and _far(p, blocks, 2 * diag + 2 * r + 16)))
        if blocks[-1] is None:
            return None
    pairs = [(i, j) for i in range(cfg.n_blocks) for j in range(cfg.n_goals)]
    if not (all(_seg_dist(goals[k], blocks[i], goals[j]) > R + diag + 4
                for i, j in pairs for k in range(cfg.n_goals) if k != j) and
            all(_seg_dist(blocks[k], blocks[i], goals[j]) > 2 * diag + 2 * r
                for i, j in pairs for k in range(cfg.n_blocks) if k != i)):
        return None
    agent = _draw(rng, (r + 4, r + 4), (A - r - 4, A - r - 4), lambda p: _far(p, blocks, diag + r + 8))
    cue_pos = _draw(rng, (rc + 4, rc + 4), (A - rc - 4, A - rc - 4), lambda p: _far(p, goals, R + rc + 4)
                    and _far(p, blocks, diag + rc + 4) and agent is not None and _far(p, [agent], r + rc))
    if cue_pos is None:
        return None
    return agent, np.column_stack([blocks, rng.uniform(0, math.pi / 2, cfg.n_blocks)]), np.array(goals), cue_pos


def sample_layout(cfg, rng, max_tries=1000):
    """(State at rest, cue index c). Rejection sampling keeps every task feasible: blocks outside all
    goals, apart, far enough from the walls to stand behind, with straight block-to-goal paths that cross
    no other goal and pass no other block; a "colour" cue mark is clear of goals, blocks and agent."""
    cue = int(rng.integers(cfg.n_tasks))
    for _ in range(max_tries):
        layout = _try_layout(cfg, rng)
        if layout is None:
            continue
        if cfg.cue_kind == "colour":
            return State(*layout, CUE_COLOURS[cue]), cue
        agent, blocks, goals, _ = layout  # "goal_block": the mark names the task by its parts
        block, goal = divmod(cue, cfg.n_goals)
        return State(agent, blocks, goals, goals[goal].copy(), BLOCK_COLOURS[block]), cue
    raise ValueError(f"no feasible layout in {max_tries} tries for {cfg}: enlarge the arena or shrink objects")


@functools.lru_cache(maxsize=None)
def _pixel_centres(size, arena):
    """World coordinate of each pixel centre along one axis, (size,) float32."""
    return ((np.arange(size) + 0.5) * (arena / size)).astype(np.float32)


def render(state, cfg, size):
    """(size, size, 3) uint8 RGB of a State, painted back to front: floor, goals, cue, blocks, agent.
    Anti-aliased: an object covers a pixel by clip(0.5 - signed distance in pixels, 0, 1). Each object
    only touches its bounding window (cost per object, not per pixel). Pure float32 numpy, so identical
    states give identical pixels."""
    c, px = _pixel_centres(size, cfg.arena), size / cfg.arena  # px: pixels per world unit
    img = np.empty((size, size, 3), np.float32)
    img[:] = FLOOR

    def paint(x, y, extent, signed_distance, colour, alpha=1.0):
        c0, c1 = max(int((x - extent) * px) - 1, 0), min(int((x + extent) * px) + 2, size)
        r0, r1 = max(int((y - extent) * px) - 1, 0), min(int((y + extent) * px) + 2, size)
        if r0 >= r1 or c0 >= c1:
            return
        dx, dy = c[c0:c1] - np.float32(x), c[r0:r1, None] - np.float32(y)                  # (w,), (h, 1)
        cov = 0.5 - signed_distance(dx, dy) * np.float32(px)                                # (h, w)
        np.minimum(np.maximum(cov, 0.0, out=cov), 1.0, out=cov)  # clip, without np.clip's overhead
        if alpha != 1.0:
            cov *= np.float32(alpha)
        win = img[r0:r1, c0:c1]
        win += cov[..., None] * (np.asarray(colour, np.float32) - win)

    def disc(R):
        return lambda dx, dy: np.sqrt(dx * dx + dy * dy) - np.float32(R)

    def square(angle, h):
        co, si, h = np.float32(math.cos(angle)), np.float32(math.sin(angle)), np.float32(h)

        def sd(dx, dy):  # exact signed distance to the rotated square
            qx, qy = np.abs(co * dx + si * dy) - h, np.abs(co * dy - si * dx) - h
            return np.hypot(np.maximum(qx, 0), np.maximum(qy, 0)) + np.minimum(np.maximum(qx, qy), 0)
        return sd

    for x, y in state.goals:
        paint(x, y, cfg.goal_radius, disc(cfg.goal_radius), GOAL_COLOUR)
    if state.cue_colour is not None and cfg.cue_strength > 0:
        paint(*state.cue_pos, cfg.cue_radius, disc(cfg.cue_radius), state.cue_colour, cfg.cue_strength)
    h = cfg.block_size / 2
    for (x, y, angle), colour in zip(state.blocks, BLOCK_COLOURS):
        paint(x, y, h * math.sqrt(2), square(angle, h), colour)
    paint(*state.agent, cfg.agent_radius, disc(cfg.agent_radius), AGENT_COLOUR)
    return np.rint(img).astype(np.uint8)

def object_features(state, cfg):
    """(n_objects, OBJECT_DIM) float32, rows: agent, blocks (BLOCK_NAMES order), goals (GOAL_NAMES order),
    cue mark. Columns: kind one-hot (OBJECT_KINDS), x, y in [-1, 1], cos 4 theta, sin 4 theta (blocks;
    0 otherwise), RGB in [0, 1] as rendered. A cue that is not drawn (ood_nocue, cue_strength 0) is a row
    of zeros: no object there, as no mark is in the image."""
    f = np.zeros((cfg.n_objects, OBJECT_DIM), np.float32)
    n_kinds, s = len(OBJECT_KINDS), 2.0 / cfg.arena

    def put(row, kind, xy, colour, angle=None):
        f[row, kind] = 1.0
        f[row, n_kinds:n_kinds + 2] = np.asarray(xy, np.float64) * s - 1.0
        if angle is not None:
            f[row, n_kinds + 2:n_kinds + 4] = math.cos(4 * angle), math.sin(4 * angle)
        f[row, n_kinds + 4:] = np.asarray(colour, np.float64) / 255.0

    put(0, 0, state.agent, AGENT_COLOUR)
    for i, (x, y, angle) in enumerate(state.blocks):
        put(1 + i, 1, (x, y), BLOCK_COLOURS[i], angle)
    for j, xy in enumerate(state.goals):
        put(1 + cfg.n_blocks + j, 2, xy, GOAL_COLOUR)
    if state.cue_colour is not None and cfg.cue_strength > 0:
        floor = np.asarray(FLOOR, np.float64)
        put(cfg.n_objects - 1, 3, state.cue_pos, floor + cfg.cue_strength * (np.asarray(state.cue_colour) - floor))
    return f

# -----------------------------------------------------------------------------
# the environment


class PushEnv(gymnasium.Env):
    """Observation {"pixels": uint8 (S, S, 3), "objects": float32 (n_objects, OBJECT_DIM), "agent": float32
    (2,) in [-1, 1], "instruction": int64 (MAX_INSTR_LEN,)}; action float32 (2,), clipped to [-1, 1], a
    step or an absolute target by cfg.action. info: task (instructed), cue_task (task the cue
    implies, -1 if none), satisfied (task the scene satisfies now: the instructed one if it is, else the
    lowest index, else -1), success, paraphrase, split. reset options: "split" (overrides cfg.split),
    "task" (forces the instructed task). Keyword overrides of cfg fields: PushEnv(regime="ambiguous").

    For the tools of gym-pusht and LeRobot: info["is_success"] (= success), `task_description` (the
    instruction as text, which LeRobot's evaluation passes to the policy), and `obs_type`, one of
    OBS_TYPES: None is the Dict above; the others use gym-pusht's names, "pixels" (the image alone),
    "pixels_agent_pos" and "environment_state_agent_pos" (Dicts of "pixels" or "environment_state", the
    object rows flattened to (n_objects * OBJECT_DIM,), and "agent_pos", the "agent" entry). Those carry no
    instruction ids: the words come as text. gymnasium.make applies a TimeLimit of EnvConfig.max_steps
    (the env truncates there itself too); with another max_steps pass max_episode_steps to make as well."""
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, cfg=None, render_mode=None, obs_type=None, **overrides):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}, expected None or 'rgb_array'")
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type={obs_type!r}, expected one of {OBS_TYPES}")
        self.cfg, self.render_mode, self.obs_type = replace(cfg or EnvConfig(), **overrides), render_mode, obs_type
        S, spaces = self.cfg.image_size, gymnasium.spaces
        pixels = spaces.Box(0, 255, (S, S, 3), np.uint8)
        agent = spaces.Box(-1.0, 1.0, (AGENT_DIM,), np.float32)
        self.observation_space = {
            None: lambda: spaces.Dict({
                "pixels": pixels,
                "objects": spaces.Box(-1.0, 1.0, (self.cfg.n_objects, OBJECT_DIM), np.float32),
                "agent": agent,
                "instruction": spaces.MultiDiscrete(np.full(MAX_INSTR_LEN, len(VOCAB)), dtype=np.int64)}),
            "pixels": lambda: pixels,
            "pixels_agent_pos": lambda: spaces.Dict({"pixels": pixels, "agent_pos": agent}),
            "environment_state_agent_pos": lambda: spaces.Dict({
                "environment_state": spaces.Box(-1.0, 1.0, (self.cfg.n_objects * OBJECT_DIM,), np.float32),
                "agent_pos": agent}),
        }[obs_type]()
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.space = None

    @property
    def task_description(self):
        """The instruction of the current episode as text, e.g. "push the red block to the left goal"."""
        if self.space is None:
            raise RuntimeError("call reset() before reading task_description")
        return detokenize(self.instruction)

    def _build_space(self, state):
        """A fresh space, bodies always created in the same order (pymunk is deterministic given that)."""
        cfg, A, w = self.cfg, self.cfg.arena, 10.0
        space = pymunk.Space()
        space.gravity, space.damping, space.iterations = (0.0, 0.0), 0.0, 10
        shapes = [pymunk.Segment(space.static_body, a, b, w)  # thick walls, inner faces on the border
                  for a, b in [((-w, -w), (A + w, -w)), ((A + w, -w), (A + w, A + w)),
                               ((A + w, A + w), (-w, A + w)), ((-w, A + w), (-w, -w))]]
        self.blocks = []
        for x, y, angle in state.blocks:
            body = pymunk.Body(1.0, pymunk.moment_for_box(1.0, (cfg.block_size, cfg.block_size)))
            body.position, body.angle = (float(x), float(y)), float(angle)
            self.blocks.append(body)
            shapes += [body, pymunk.Poly.create_box(body, (cfg.block_size, cfg.block_size))]
        self.agent = pymunk.Body(1.0, float("inf"))
        self.agent.position = tuple(map(float, state.agent))
        self.control = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        self.control.position = self.agent.position
        joint = pymunk.PivotJoint(self.control, self.agent, (0, 0), (0, 0))
        # correct the whole error each substep at up to 1.5x the nominal speed: the agent reaches its
        # target within the control step unless something stops it
        joint.error_bias, joint.max_force = 0.0, cfg.agent_max_force
        joint.max_bias = 1.5 * math.sqrt(2) * cfg.max_step_size * cfg.control_hz
        shapes += [self.agent, pymunk.Circle(self.agent, cfg.agent_radius), self.control, joint]
        for s in shapes:
            if isinstance(s, pymunk.Shape):
                s.friction = cfg.friction
        space.add(*shapes)
        self.space = space

    def _physics_step(self, action):
        """One control step: the agent's target moves by up to max_step_size per axis (cfg.action says how
        the action names it), clipped to the arena."""
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"action {action!r} is not numeric") from e
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,), got shape {a.shape}: {a}")
        if np.isnan(a).any():
            raise ValueError(f"action {a} contains NaN")
        a = np.clip(a, -1.0, 1.0).astype(np.float32)  # clip-then-cast == cast-then-clip, without overflow
        cfg, (x, y) = self.cfg, self.agent.position
        lo, hi = cfg.agent_radius, cfg.arena - cfg.agent_radius
        if cfg.action == "delta":
            dx, dy = float(a[0]) * cfg.max_step_size, float(a[1]) * cfg.max_step_size
        else:  # an absolute target in [-1, 1], approached by at most max_step_size per axis
            m, half = cfg.max_step_size, cfg.arena / 2
            dx = min(max((float(a[0]) + 1.0) * half - x, -m), m)
            dy = min(max((float(a[1]) + 1.0) * half - y, -m), m)
        self.control.position = (min(max(x + dx, lo), hi), min(max(y + dy, lo), hi))
        for _ in range(cfg.substeps):
            self.space.step(1.0 / (cfg.control_hz * cfg.substeps))

    def get_state(self):
        blocks = np.array([(b.position.x, b.position.y, b.angle) for b in self.blocks])
        return State(np.array(self.agent.position), blocks, self.goals, self.cue_pos, self.cue_colour)

    def satisfied(self):
        """Task index the scene satisfies (the instructed one first, else the lowest), or -1."""
        cfg, R2 = self.cfg, self.cfg.goal_radius ** 2
        inside = [[(b.position.x - gx) ** 2 + (b.position.y - gy) ** 2 < R2 for gx, gy in self.goals]
                  for b in self.blocks]
        done = [i * cfg.n_goals + j for i in range(cfg.n_blocks) for j in range(cfg.n_goals)
                if inside[i][j] and sum(inside[k][j] for k in range(cfg.n_blocks)) == 1]
        return self.task if self.task in done else (done[0] if done else -1)

    def _obs(self):
        agent = np.clip(np.array(self.agent.position) * (2.0 / self.cfg.arena) - 1.0, -1.0, 1.0)
        state = self.get_state()
        if self.obs_type is None:  # the project's own Dict, as it always was
            return {"pixels": render(state, self.cfg, self.cfg.image_size), "objects": object_features(state, self.cfg),
                    "agent": agent.astype(np.float32), "instruction": self.instruction.copy()}
        if self.obs_type == "pixels":
            return render(state, self.cfg, self.cfg.image_size)
        if self.obs_type == "pixels_agent_pos":
            return {"pixels": render(state, self.cfg, self.cfg.image_size), "agent_pos": agent.astype(np.float32)}
        return {"environment_state": object_features(state, self.cfg).reshape(-1),
                "agent_pos": agent.astype(np.float32)}

    def _info(self, sat):
        return {"task": self.task, "cue_task": self.cue_task, "satisfied": sat, "success": sat == self.task,
                "is_success": sat == self.task, "paraphrase": self.paraphrase, "split": self.split}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if options is not None and not isinstance(options, dict):  # refused before anything is drawn
            raise TypeError(f"reset options must be a dict such as {{'split': 'cf_both', 'task': 2}} or None, got "
                            f"{type(options).__name__} {options!r}")
        options, cfg, n = dict(options or {}), self.cfg, self.cfg.n_tasks
        split, task = options.pop("split", cfg.split), options.pop("task", None)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}")
        if not isinstance(split, str):
            raise TypeError(f"reset option split must be a str, one of {SPLITS}, got {type(split).__name__} {split!r}")
        if task is not None and (isinstance(task, bool) or not isinstance(task, (int, np.integer))):
            raise TypeError(f"reset option task must be an int in [0, {n}), got {type(task).__name__} {task!r}")
        if split != cfg.split:
            replace(cfg, split=split)  # validates the split
        # layout and task from separate streams: a seed fixes the layout whatever the regime and split
        layout_ss, task_ss = np.random.SeedSequence(int(self.np_random.integers(2**63))).spawn(2)
        state, cue = sample_layout(cfg, np.random.default_rng(layout_ss))
        trng = np.random.default_rng(task_ss)
        u, k, para = trng.random(), int(trng.integers(n)), int(trng.integers(len(TEMPLATES)))
        if split == "train":
            drawn = k if u < _ambiguous_fraction(cfg) else cue
        elif split.startswith("cf_"):
            cands = _split_candidates(cfg, split, cue)
            drawn = cands[int(trng.integers(len(cands)))]
        else:
            drawn, state.cue_colour = k, (None if split == "ood_nocue" else NOVEL_CUE_COLOUR)
        if task is not None and not 0 <= task < n:
            raise ValueError(f"task={task} out of range [0, {n})")
        self.split, self.task = split, drawn if task is None else int(task)
        self.paraphrase = para if cfg.paraphrase < 0 else cfg.paraphrase
        self.cue_task = cue if state.cue_colour not in (None, NOVEL_CUE_COLOUR) and cfg.cue_strength > 0 else -1
        self.goals, self.cue_pos, self.cue_colour = state.goals, state.cue_pos, state.cue_colour
        self.instruction = encode_instruction(instruction_text(task_names(cfg)[self.task], self.paraphrase))
        self._build_space(state)
        self.steps = 0
        return self._obs(), self._info(-1)

    def step(self, action):
        if self.space is None:
            raise RuntimeError("call reset() before step()")
        self._physics_step(action)
        self.steps += 1
        sat = self.satisfied()
        terminated = sat == self.task or (self.cfg.terminate_on_any and sat >= 0)
        truncated = self.steps >= self.cfg.max_steps and not terminated
        return self._obs(), float(sat == self.task), terminated, truncated, self._info(sat)

    def render(self):
        if self.render_mode == "rgb_array":
            return render(self.get_state(), self.cfg, self.cfg.render_size)
        return None


if "LangForcePush-v0" not in gymnasium.registry:
    # max_episode_steps: gymnasium.make wraps the env in a TimeLimit, whose _max_episode_steps LeRobot's
    # evaluation reads; the env truncates at cfg.max_steps itself, so the two agree at the default
    gymnasium.register(id="LangForcePush-v0", entry_point=PushEnv, max_episode_steps=EnvConfig.max_steps)

# -----------------------------------------------------------------------------
# scripted expert


def _around(p, target, c, radius, turn=0.6):
    """Waypoint that goes round the disc (c, radius), the shorter way, if the path p -> target cuts it."""
    if _seg_dist(c, p, target) >= radius:
        return target
    rel = p - c
    side = 1.0 if rel[0] * (target - c)[1] - rel[1] * (target - c)[0] > 0 else -1.0
    ca, sa = math.cos(side * turn), math.sin(side * turn)
    rot = np.array([ca * rel[0] - sa * rel[1], sa * rel[0] + ca * rel[1]])
    return c + rot / max(np.linalg.norm(rot), 1e-9) * (radius + 4.0)


def expert_action(env, rng=None, noise=0.0, task=None):
    """Scripted pusher for the instructed task (or `task`): go behind the block on the block-to-goal
    line (around it and the other blocks), push along the line, and when the contact drifts off the
    line step back and re-approach. Adds N(0, noise^2) to the step (then needs rng). float32 (2,), in the
    env's action semantics: the step, or the target it reaches (cfg.action "target")."""
    cfg = env.cfg
    bi, gi = divmod(env.task if task is None else task, cfg.n_goals)
    h, r = cfg.block_size / 2, cfg.agent_radius
    orbit = h * math.sqrt(2) + r + 6.0  # clear of the block's corners
    p, b, g = np.array(env.agent.position), np.array(env.blocks[bi].position), np.asarray(env.goals[gi])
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
    if cfg.action == "target":  # the point the step reaches, in the observation's [-1, 1] coordinates
        lo, hi = cfg.agent_radius, cfg.arena - cfg.agent_radius
        a = np.clip(p + a * cfg.max_step_size, lo, hi) * (2.0 / cfg.arena) - 1.0
    return a.astype(np.float32)

# -----------------------------------------------------------------------------
# seeds and datasets


def demo_seeds(seed, n):
    n_bases = EVAL_SEED_OFFSET // _SEEDS_PER_BASE
    if not (0 <= seed < n_bases and 0 <= n <= _SEEDS_PER_BASE):
        raise ValueError(f"seed={seed} must be in [0, {n_bases}) and n={n} in [0, {_SEEDS_PER_BASE}]")
    return [seed * _SEEDS_PER_BASE + i for i in range(n)]


def eval_seeds(seed, n):
    return [EVAL_SEED_OFFSET + s for s in demo_seeds(seed, n)]


def generate_dataset(cfg, n_demos, horizon, seed=0, cache_dir="data", noise=0.0, progress=None):
    """n_demos successful expert episodes on demo_seeds(seed, ...), one row per visited state (terminal
    state excluded): pixels uint8 (N, S, S, 3), objects float32 (N, n_objects, OBJECT_DIM), agent float32
    (N, 2), instruction int64 (N, L), task, cue_task, episode int64 (N,), actions float32 (N, T, 2) = the
    actions executed from that state on (the expert's, noise included, so they replay exactly), padded
    past the episode's end with "stand still" (a zero step, or the last target again), action_is_pad
    bool (N, T); and episode_seed int64 (n_demos,). An episode the expert
    fails is skipped for the next seed. Cached in cache_dir as .npz keyed by a hash of all arguments (an
    unreadable cache file, e.g. truncated, is generated again with a warning naming it); progress=None shows a
    tqdm bar only on a tty."""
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
            warnings.warn(f"dataset cache {path} is not a dataset of these settings ({wrong}); generating it again",
                          stacklevel=2)
        except (zipfile.BadZipFile, EOFError, ValueError, zlib.error, OSError) as e:  # a cache: made again, not mended
            warnings.warn(f"dataset cache {path} is unreadable ({type(e).__name__}: {e}); generating it again",
                          stacklevel=2)
    env, episodes, ep_seeds = PushEnv(cfg), [], []
    with tqdm(total=n_demos, disable=None if progress is None else not progress, desc="demos") as bar:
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
            padded = np.concatenate([np.stack(acts), np.tile(still, (horizon, 1))])         # (L + T, 2)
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
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")  # write then rename: parallel runs may race
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(tmp, **data)
        os.replace(tmp, path)
    except OSError as e:  # a full or read-only folder: the data are here, only the cache is lost
        tmp.unlink(missing_ok=True)
        warnings.warn(f"dataset cache {path} cannot be written ({type(e).__name__}: {e}); the data are used "
                      f"uncached and generated again next time: free space there, or choose another folder "
                      f"(train.py --data-dir)", stacklevel=2)
    return data


def _dataset_problem(data, cfg, n_demos, horizon):
    """What makes `data` other than generate_dataset's output for these arguments ('' if nothing): a missing
    or extra key, a dtype, a shape, or a value that is not finite."""
    S, N = cfg.image_size, len(data.get("task", ()))
    want = {"pixels": (np.uint8, (N, S, S, 3)), "objects": (np.float32, (N, cfg.n_objects, OBJECT_DIM)),
            "agent": (np.float32, (N, AGENT_DIM)), "instruction": (np.int64, (N, MAX_INSTR_LEN)),
            "task": (np.int64, (N,)), "cue_task": (np.int64, (N,)), "episode": (np.int64, (N,)),
            "actions": (np.float32, (N, horizon, ACTION_DIM)), "action_is_pad": (np.bool_, (N, horizon)),
            "episode_seed": (np.int64, (n_demos,))}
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


if __name__ == "__main__":
    # a filmstrip of the expert solving one task in each regime
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    regimes = [EnvConfig(regime=r, rho=0.3 if r == "graded" else 0.0) for r in REGIMES]
    n_frames = 8
    fig = plt.figure(figsize=(1.6 * n_frames, 2.1 * len(regimes)))
    for sub, cfg, seed in zip(fig.subfigures(len(regimes), 1), regimes, eval_seeds(0, len(regimes))):
        env = PushEnv(cfg, render_mode="rgb_array")
        obs, info = env.reset(seed=seed)
        frames, done = [env.render()], False
        while not done:
            obs, _, term, trunc, info = env.step(expert_action(env))
            frames.append(env.render())
            done = term or trunc
        text = detokenize(obs["instruction"])
        sub.suptitle(f"{cfg.regime}{f' rho={cfg.rho}' if cfg.regime == 'graded' else ''}: '{text}' "
                     f"(task {info['task']}, cue says {info['cue_task']}), success={info['success']}", fontsize=9)
        for ax, t in zip(sub.subplots(1, n_frames), np.linspace(0, len(frames) - 1, n_frames).round().astype(int)):
            ax.imshow(frames[t])
            ax.set_axis_off()
            ax.set_title(f"t={t}", fontsize=8)
        print(f"{cfg.regime:13s} '{text}' steps={env.steps} success={info['success']}")
    out = sys.argv[1] if len(sys.argv) > 1 else "toy_env_filmstrip.png"
    fig.savefig(out, dpi=80)
    print(f"wrote {out}")
