"""One scene of the pushing world and what a policy perceives of it: its objects, their names and
colours, the words that name a task, the layout a reset draws, and the two views of it.

The objects: an agent, blocks named by their colour (BLOCK_NAMES, BLOCK_COLOURS), goal zones named
by where they lie (GOAL_NAMES), and a floor mark, the cue, drawn in a cue colour (CUE_COLOURS, or
the grey NOVEL_CUE_COLOUR no training scene has). A task is (block, goal), indexed
block * n_goals + goal; `task_names` lists them, in a scene whose blocks have other colours (a
palette) too.

The words: instructions written in one of TEMPLATES (`instruction_text`), token ids over VOCAB
right-padded with PAD_ID to MAX_INSTR_LEN (`encode_instruction`, `tokenize`, `detokenize`), and
read back: the task they name in a scene (`parse_instruction`), the template they were written in
(`template_of`).

The scene: `State` is everything the renderer draws, in world units; `sample_layout` draws one by
rejection sampling, so that every task stays feasible. Its views: `render`, the RGB image, and
`object_features`, one row per object (OBJECT_KINDS one-hot, position, angle, colour), what a
perfect detector reports, the cue exactly as visible as in the image.

Conventions: world y points down, like image rows; a colour of a block is an index into
BLOCK_NAMES. `cfg` is a toy_env.EnvConfig (this module reads its fields and imports nothing of the
world); toy_env.PushEnv puts the scenes in motion.
"""
import functools
import math
from dataclasses import dataclass

import numpy as np

# -----------------------------------------------------------------------------
# the names and the words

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
        raise ValueError(f"instruction {text!r} has {len(ids)} tokens > "
                         f"MAX_INSTR_LEN={MAX_INSTR_LEN}")
    return np.array(ids + [PAD_ID] * (MAX_INSTR_LEN - len(ids)), dtype=np.int64)


def instruction_text(task, paraphrase=0):
    """task: (block_name, goal_name), e.g. ("red", "left"), as listed by task_names(cfg)."""
    return TEMPLATES[paraphrase].format(b=task[0], g=task[1])


def template_of(ids):
    """The index of the template the token ids were written in, or -1 if none."""
    words = detokenize(ids).split()
    for p, template in enumerate(TEMPLATES):
        pattern = template.split()
        if len(words) == len(pattern) and all(w == q or (q == "{b}" and w in BLOCK_NAMES) or
                                              (q == "{g}" and w in GOAL_NAMES)
                                              for w, q in zip(words, pattern)):
            return p
    return -1


def parse_instruction(ids, cfg, colours=None):
    """Task index named by token ids in a scene whose blocks have `colours` (indices into
    BLOCK_NAMES, one per block; default block i is BLOCK_NAMES[i]), or -1 if they name no single
    block there and goal."""
    colours = list(range(cfg.n_blocks)) if colours is None else list(colours)
    words = detokenize(ids).split()
    blocks = [colours.index(BLOCK_NAMES.index(w)) for w in words
              if w in BLOCK_NAMES and BLOCK_NAMES.index(w) in colours]
    goals = [GOAL_NAMES.index(w) for w in words if w in GOAL_NAMES[:cfg.n_goals]]
    return blocks[0] * cfg.n_goals + goals[0] if len(blocks) == 1 and len(goals) == 1 else -1


def task_names(cfg, colours=None):
    """[(block_name, goal_name)] in task-index order, in a scene whose blocks have `colours`
    (indices into BLOCK_NAMES, one per block; default: block i is BLOCK_NAMES[i])."""
    colours = range(cfg.n_blocks) if colours is None else colours
    return [(BLOCK_NAMES[c], g) for c in colours for g in GOAL_NAMES[:cfg.n_goals]]


# -----------------------------------------------------------------------------
# the scene: its colours, its layout, its two views

FLOOR, GOAL_COLOUR, AGENT_COLOUR = (226, 226, 226), (178, 178, 178), (45, 45, 45)
BLOCK_COLOURS = [(215, 40, 40), (40, 90, 230), (30, 160, 60), (230, 195, 25)]
CUE_COLOURS = [(255, 140, 0), (0, 190, 190), (170, 60, 220), (250, 110, 180),
               (140, 90, 40), (150, 215, 40), (30, 30, 120), (0, 115, 90)]
NOVEL_CUE_COLOUR = (110, 110, 110)  # achromatic: unlike every training cue colour
OBJECT_KINDS = ("agent", "block", "goal", "cue")
OBJECT_DIM = len(OBJECT_KINDS) + 7  # kind one-hot, x, y, cos 4 theta, sin 4 theta, r, g, b


@dataclass
class State:
    """Everything the renderer draws, in world units."""
    agent: np.ndarray       # (2,)
    blocks: np.ndarray      # (n_blocks, 3): x, y, angle
    goals: np.ndarray       # (n_goals, 2)
    cue_pos: np.ndarray     # (2,)
    cue_colour: tuple       # RGB, or None when the cue is absent
    colours: tuple = None   # the blocks' colours, indices into BLOCK_NAMES
                            # (None: block i is BLOCK_NAMES[i])


def segment_distance(p, a, b):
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
    # the boxes the goals lie in: left, right, top, bottom
    regions = [((lo, band[0]), (hi, band[1])), ((A - hi, band[0]), (A - lo, band[1])),
               ((band[0], lo), (band[1], hi)), ((band[0], A - hi), (band[1], A - lo))]
    goals, blocks = [], []
    for j in range(cfg.n_goals):
        goals.append(_draw(rng, *regions[j], lambda p: _far(p, goals, 2 * R + 16)))
        if goals[-1] is None:
            return None
    for i in range(cfg.n_blocks):
        blocks.append(_draw(rng, (m, m), (A - m, A - m),
                            lambda p: _far(p, goals, R + diag + 4)
                            and _far(p, blocks, 2 * diag + 2 * r + 16)))
        if blocks[-1] is None:
            return None
    pairs = [(i, j) for i in range(cfg.n_blocks) for j in range(cfg.n_goals)]
    if not (all(segment_distance(goals[k], blocks[i], goals[j]) > R + diag + 4
                for i, j in pairs for k in range(cfg.n_goals) if k != j) and
            all(segment_distance(blocks[k], blocks[i], goals[j]) > 2 * diag + 2 * r
                for i, j in pairs for k in range(cfg.n_blocks) if k != i)):
        return None
    agent = _draw(rng, (r + 4, r + 4), (A - r - 4, A - r - 4),
                  lambda p: _far(p, blocks, diag + r + 8))
    cue_pos = _draw(rng, (rc + 4, rc + 4), (A - rc - 4, A - rc - 4),
                    lambda p: _far(p, goals, R + rc + 4) and _far(p, blocks, diag + rc + 4)
                    and agent is not None and _far(p, [agent], r + rc))
    if cue_pos is None:
        return None
    return (agent, np.column_stack([blocks, rng.uniform(0, math.pi / 2, cfg.n_blocks)]),
            np.array(goals), cue_pos)


def _draw_colours(cfg, rng, split):
    """The blocks' colours of one scene (indices into BLOCK_NAMES), or None where the palette is
    off. With a held-out colour, split held_out_colour gives it to one block, drawn uniformly, every
    other split to none."""
    if not cfg.palette:
        return None
    held = BLOCK_NAMES.index(cfg.held_out_colour) if cfg.held_out_colour else -1
    seen = [c for c in range(cfg.palette) if c != held]
    if split != "held_out_colour":
        return tuple(int(c) for c in rng.permutation(seen)[:cfg.n_blocks])
    colours = [int(c) for c in rng.permutation(seen)[:cfg.n_blocks - 1]]
    colours.insert(int(rng.integers(cfg.n_blocks)), held)
    return tuple(colours)


def block_colours(state):
    """The blocks' colours of a State, indices into BLOCK_NAMES."""
    return tuple(range(len(state.blocks))) if state.colours is None else state.colours


def sample_layout(cfg, rng, split=None, max_tries=1000):
    """(State at rest, cue index c) on `split` (default cfg.split). Rejection sampling keeps every
    task feasible: blocks outside all goals, apart, far enough from the walls to stand behind, with
    straight block-to-goal paths that cross no other goal and pass no other block; a "colour" cue
    mark is clear of goals, blocks and agent. The blocks' colours (cfg.palette) are drawn after the
    layout, from the same stream, so that a palette changes no layout."""
    cue = int(rng.integers(cfg.n_tasks))
    for _ in range(max_tries):
        layout = _try_layout(cfg, rng)
        if layout is None:
            continue
        colours = _draw_colours(cfg, rng, cfg.split if split is None else split)
        if cfg.cue_kind == "colour":
            return State(*layout, CUE_COLOURS[cue], colours), cue
        agent, blocks, goals, _ = layout  # "goal_block": the mark names the task by its parts
        block, goal = divmod(cue, cfg.n_goals)
        colour = BLOCK_COLOURS[block if colours is None else colours[block]]
        return State(agent, blocks, goals, goals[goal].copy(), colour, colours), cue
    raise ValueError(f"no feasible layout in {max_tries} tries for {cfg}: enlarge the arena or "
                     "shrink objects")


@functools.lru_cache(maxsize=None)
def _pixel_centres(size, arena):
    """World coordinate of each pixel centre along one axis, (size,) float32."""
    return ((np.arange(size) + 0.5) * (arena / size)).astype(np.float32)


def render(state, cfg, size):
    """(size, size, 3) uint8 RGB of a State, painted back to front: floor, goals, cue, blocks,
    agent. Anti-aliased: an object covers a pixel by clip(0.5 - signed distance in pixels, 0, 1).
    Each object only touches its bounding window (cost per object, not per pixel). Pure float32
    numpy, so identical states give identical pixels."""
    c, px = _pixel_centres(size, cfg.arena), size / cfg.arena  # px: pixels per world unit
    img = np.empty((size, size, 3), np.float32)
    img[:] = FLOOR

    def paint(x, y, extent, signed_distance, colour, alpha=1.0):
        c0, c1 = max(int((x - extent) * px) - 1, 0), min(int((x + extent) * px) + 2, size)
        r0, r1 = max(int((y - extent) * px) - 1, 0), min(int((y + extent) * px) + 2, size)
        if r0 >= r1 or c0 >= c1:
            return
        dx, dy = c[c0:c1] - np.float32(x), c[r0:r1, None] - np.float32(y)  # (w,), (h, 1)
        cov = 0.5 - signed_distance(dx, dy) * np.float32(px)                # (h, w)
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
            return (np.hypot(np.maximum(qx, 0), np.maximum(qy, 0))
                    + np.minimum(np.maximum(qx, qy), 0))
        return sd

    for x, y in state.goals:
        paint(x, y, cfg.goal_radius, disc(cfg.goal_radius), GOAL_COLOUR)
    if state.cue_colour is not None and cfg.cue_strength > 0:
        paint(*state.cue_pos, cfg.cue_radius, disc(cfg.cue_radius), state.cue_colour,
              cfg.cue_strength)
    h = cfg.block_size / 2
    for (x, y, angle), colour in zip(state.blocks, block_colours(state)):
        paint(x, y, h * math.sqrt(2), square(angle, h), BLOCK_COLOURS[colour])
    paint(*state.agent, cfg.agent_radius, disc(cfg.agent_radius), AGENT_COLOUR)
    return np.rint(img).astype(np.uint8)

def object_features(state, cfg):
    """(n_objects, OBJECT_DIM) float32, rows: agent, blocks (in slot order), goals (GOAL_NAMES
    order), cue mark. Columns: kind one-hot (OBJECT_KINDS), x, y in [-1, 1], cos 4 theta, sin 4
    theta (blocks; 0 otherwise), RGB in [0, 1] as rendered. A cue that is not drawn (ood_nocue,
    cue_strength 0) is a row of zeros: no object there, as no mark is in the image."""
    f = np.zeros((cfg.n_objects, OBJECT_DIM), np.float32)
    n_kinds, s = len(OBJECT_KINDS), 2.0 / cfg.arena

    def put(row, kind, xy, colour, angle=None):
        f[row, kind] = 1.0
        f[row, n_kinds:n_kinds + 2] = np.asarray(xy, np.float64) * s - 1.0
        if angle is not None:
            f[row, n_kinds + 2:n_kinds + 4] = math.cos(4 * angle), math.sin(4 * angle)
        f[row, n_kinds + 4:] = np.asarray(colour, np.float64) / 255.0

    put(0, 0, state.agent, AGENT_COLOUR)
    for i, ((x, y, angle), c) in enumerate(zip(state.blocks, block_colours(state))):
        put(1 + i, 1, (x, y), BLOCK_COLOURS[c], angle)
    for j, xy in enumerate(state.goals):
        put(1 + cfg.n_blocks + j, 2, xy, GOAL_COLOUR)
    if state.cue_colour is not None and cfg.cue_strength > 0:
        floor = np.asarray(FLOOR, np.float64)
        put(cfg.n_objects - 1, 3, state.cue_pos,
            floor + cfg.cue_strength * (np.asarray(state.cue_colour) - floor))
    return f
