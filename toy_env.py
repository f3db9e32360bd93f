"""A 2D pushing world (pymunk, quasi-static like Push-T) in which H(l | v) is a knob.

The paper's diagnosis (Eq. 1-3): pi(a|v,l) = p(l|a,v) p(a|v) / p(l|v), and the words carry at most
I(l; a | v) <= H(l | v) about the action. Every scene has blocks, goal zones named by where they
lie, an agent, and a floor mark, the cue c, drawn uniformly over the n tasks
(task = block * n_goals + goal). The regime sets how the instructed task depends on the scene:
  deterministic: task = c                         H(task|v) = 0
  ambiguous:     task ~ U(all tasks), ignores c   H(task|v) = log n
  graded:        ambiguous with probability rho, else task = c (unmarked), so p(task|v) is
                 1 - rho + rho/n on c and rho/n elsewhere (task_entropy).
Layouts and the task marginal are the same in every regime and split (one random stream for the
layout and the cue, another for the task). `cue_kind` says how the mark shows c: "colour" (a disc
of c's cue colour at a random free place) or "goal_block" (a disc in c's goal zone in c's block's
colour). Splits: train; cf_block / cf_goal / cf_both (the words' task differs from c in the block,
the goal or both); ood_nocue (no mark) and ood_novel (a grey mark no training scene has).

What the VLM knew and post-training never showed (the generalisation study): `paraphrase` fixes the
template of every instruction (post-training on one, evaluation on the others, which pretraining's
language has); `palette` draws each scene's block colours from BLOCK_NAMES[:palette] (one colour
per block), and `held_out_colour` keeps one of them out of every scene of the training and
counterfactual splits: split held_out_colour gives one block that colour and instructs it (the goal
uniform), so H(task | v) = log n_goals there. The pretraining's world (pretrain.world) holds nothing
out.

One scene, its names and words, its layout and its two views are toy_scene.py's; this module is the
world around them: its settings (EnvConfig), the regimes and H(l | v) (task_entropy,
instruction_entropy), the physics and the episode (PushEnv).

Conventions: world y points down, like image rows. An action is 2 numbers, clipped to [-1, 1] and
cast to float32 inside the env (a float32 dataset replays bit-exactly): "delta" moves the agent's
target by action * max_step_size, "target" is an absolute target in the observation's [-1, 1]
coordinates (what the policies predict, as Diffusion Policy does on Push-T). Observations: "pixels"
(RGB, toy_scene.render) and "objects" (toy_scene.object_features: one row per object, what a perfect
detector reports, the cue exactly as visible as in the image). Success: the task's block centre is
in the task's goal zone and no other block's is.

NOTE: an episode ends when ANY task is satisfied (terminate_on_any), so the first task done is the
outcome, and "followed the words" vs "followed the scene" is unambiguous. The world's physics and
how the cue was calibrated against the words: docs/notes.md, "The toy world".
"""
import math
from dataclasses import dataclass, replace
from typing import Annotated

import gymnasium
import numpy as np
import pymunk

import toy_scene

# -----------------------------------------------------------------------------
# constants

REGIMES = ("deterministic", "ambiguous", "graded")
CUE_KINDS = ("colour", "goal_block")
ACTIONS = ("delta", "target")
ACTION_DIM = 2   # an action: a step or a target of the agent, (x, y)
AGENT_DIM = 2    # the "agent" observation: its position (x, y) in [-1, 1]
OBS_KINDS = ("objects", "pixels")  # the observation entries a policy may read as v
# PushEnv(obs_type=...)
OBS_TYPES = (None, "pixels", "pixels_agent_pos", "environment_state_agent_pos", "state")
SPLITS = ("train", "cf_block", "cf_goal", "cf_both", "ood_nocue", "ood_novel")
HELD_OUT_SPLITS = ("held_out_colour",)  # a split of a world with EnvConfig.held_out_colour only


# -----------------------------------------------------------------------------
# config and the knob H(l|v)


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines the world: the tasks and the knob H(l|v), the cue, the observation
    and the episode, the geometry and the physics. Validated on construction (a bad value raises
    naming it)."""
    # tasks and the knob H(l|v)
    n_blocks: Annotated[int, "blocks, BLOCK_NAMES[:n_blocks]; 3 need arena=320, 4 do not fit"] = 2
    n_goals: Annotated[int, "goal zones, GOAL_NAMES[:n_goals]; 3 need arena=320, 4 do not fit"] = 2
    regime: Annotated[str, "how the task depends on the cue: one of REGIMES"] = "deterministic"
    rho: Annotated[float, "graded regime only: fraction of ambiguous scenes"] = 0.0
    split: Annotated[str, "one of SPLITS; reset(options={'split': ...}) overrides it"] = "train"
    paraphrase: Annotated[int, "template index used for every instruction, -1 = uniform over "
                               "TEMPLATES"] = -1
    palette: Annotated[int, "block colours drawn per scene from BLOCK_NAMES[:palette], one per "
                            "block (0: block i is always BLOCK_NAMES[i])"] = 0
    held_out_colour: Annotated[str, "a palette colour no train or cf scene shows; split "
                                    "held_out_colour instructs it ('': none)"] = ""
    # the cue
    cue_strength: Annotated[float, "blend weight of the cue colour over the floor, in [0, 1]"] = 1.0
    cue_radius: Annotated[float, "radius of the cue mark, world units"] = 22.0
    cue_kind: Annotated[str, "what the mark shows, one of CUE_KINDS "
                             "(the module docstring says how)"] = "colour"
    # observation and episode
    image_size: Annotated[int, "side of the observed RGB image, pixels"] = 32
    render_size: Annotated[int, "side of env.render() frames (figures)"] = 256
    max_steps: Annotated[int, "control steps before truncation "
                              "(the expert needs ~13, p95 ~21)"] = 80
    terminate_on_any: Annotated[bool, "end when any task is satisfied "
                                      "(False: only on success)"] = True
    # geometry and physics (world units, seconds)
    arena: Annotated[float, "side of the square arena"] = 256.0
    agent_radius: Annotated[float, "the round agent (3 px across at 32x32)"] = 12.0
    block_size: Annotated[float, "side of a square block"] = 32.0
    goal_radius: Annotated[float, "large zones make pushing forgiving for a learned policy"] = 40.0
    max_step_size: Annotated[float, "displacement of an action of 1, per axis, per control "
                                    "step"] = 16.0
    action: Annotated[str, "one of ACTIONS: the action moves the target ('delta') or is the "
                           "target"] = "delta"
    control_hz: Annotated[int, "actions per simulated second"] = 10
    substeps: Annotated[int, "physics steps per control step"] = 10
    friction: Annotated[float, "on every shape; a contact uses the product of the two"] = 0.5
    agent_max_force: Annotated[float, "pivot-joint force bound: pushes two blocks, squeezes none "
                                      "through a wall"] = 1e5

    def __post_init__(self):
        for name, allowed in (("regime", REGIMES), ("split", SPLITS + HELD_OUT_SPLITS),
                              ("action", ACTIONS), ("cue_kind", CUE_KINDS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r}, expected one of {allowed}")
        if self.palette and not self.n_blocks <= self.palette <= len(toy_scene.BLOCK_NAMES):
            raise ValueError(f"palette={self.palette} must be 0 or in [n_blocks={self.n_blocks}, "
                             f"{len(toy_scene.BLOCK_NAMES)}]")
        if self.held_out_colour:
            seen = self.palette - 1
            if self.held_out_colour not in toy_scene.BLOCK_NAMES[:self.palette]:
                raise ValueError(f"held_out_colour={self.held_out_colour!r} is not a colour of the "
                                 f"palette {toy_scene.BLOCK_NAMES[:self.palette]} "
                                 f"(palette={self.palette})")
            if seen < self.n_blocks:
                raise ValueError(f"held_out_colour={self.held_out_colour!r} leaves {seen} colours "
                                 f"for {self.n_blocks} blocks: palette must be > n_blocks")
        elif self.split in HELD_OUT_SPLITS:
            raise ValueError(f"split={self.split!r} needs a held_out_colour")
        for name, lo, hi in (("rho", 0, 1), ("cue_strength", 0, 1),
                             ("n_blocks", 1, len(toy_scene.BLOCK_NAMES)),
                             ("n_goals", 1, len(toy_scene.GOAL_NAMES)),
                             ("paraphrase", -1, len(toy_scene.TEMPLATES) - 1)):
            if not lo <= getattr(self, name) <= hi:
                raise ValueError(f"{name}={getattr(self, name)} must be in [{lo}, {hi}]")
        if self.n_tasks > len(toy_scene.CUE_COLOURS):
            raise ValueError(f"n_blocks*n_goals={self.n_tasks} > "
                             f"{len(toy_scene.CUE_COLOURS)} cue colours")
        if self.split.startswith("cf_") and not _split_candidates(self, self.split, 0):
            raise ValueError(f"split={self.split!r} is empty with {self.n_blocks} blocks x "
                             f"{self.n_goals} goals")
        for name in ("image_size", "render_size", "max_steps", "control_hz", "substeps", "arena",
                     "agent_radius", "block_size", "goal_radius", "cue_radius", "max_step_size",
                     "agent_max_force"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)} must be > 0")

    @property
    def n_tasks(self):
        return self.n_blocks * self.n_goals

    @property
    def n_objects(self):
        """Rows of object_features: the agent, the blocks, the goals and the cue mark."""
        return 1 + self.n_blocks + self.n_goals + 1


def _split_candidates(cfg, split, cue):
    """Tasks a counterfactual split may instruct when the cue implies task `cue`."""
    same_block, same_goal = {"cf_block": (False, True), "cf_goal": (True, False),
                             "cf_both": (False, False)}[split]
    cb, cg = divmod(cue, cfg.n_goals)
    return [t for t in range(cfg.n_tasks)
            if (t // cfg.n_goals == cb) == same_block and (t % cfg.n_goals == cg) == same_goal]


def _ambiguous_fraction(cfg):
    return {"deterministic": 0.0, "ambiguous": 1.0, "graded": cfg.rho}[cfg.regime]


def task_entropy(cfg):
    """Exact H(task | v) in nats for cfg's regime and split.

    The task depends on v only through the drawn cue colour c (uniform), so H(task|v) = H(task|c):
    train: the entropy of the mixture (1 - rho) onehot(c) + rho U, i.e. -(q log q + (n-1) p log p)
    with p = rho/n, q = 1 - rho + p (0 deterministic, log n ambiguous; rho log n would hold only if
    the ambiguous scenes were marked); cf splits: log(#tasks contradicting c as the split asks); ood
    splits and cue_strength 0: log n; held_out_colour: log n_goals (the block is the held-out one,
    the goal uniform). H(l|v) adds the paraphrase choice: instruction_entropy.
    """
    n = cfg.n_tasks
    if cfg.split == "held_out_colour":
        return math.log(cfg.n_goals)
    if cfg.split in ("ood_nocue", "ood_novel") or cfg.cue_strength == 0.0:
        return math.log(n)
    if cfg.split != "train":
        return math.log(len(_split_candidates(cfg, cfg.split, 0)))
    p = _ambiguous_fraction(cfg) / n
    q = 1.0 - n * p + p
    return -(q * math.log(q) + ((n - 1) * p * math.log(p) if p > 0 else 0.0))


def instruction_entropy(cfg):
    """H(l | v) in nats: the task entropy plus that of the (independent, uniform) paraphrase."""
    return task_entropy(cfg) + (math.log(len(toy_scene.TEMPLATES)) if cfg.paraphrase < 0 else 0.0)

# -----------------------------------------------------------------------------
# the environment


class PushEnv(gymnasium.Env):
    """Observation {"pixels": uint8 (S, S, 3), "objects": float32 (n_objects, OBJECT_DIM), "agent":
    float32 (2,) in [-1, 1], "instruction": int64 (MAX_INSTR_LEN,)}; action float32 (2,), clipped to
    [-1, 1], a step or an absolute target by cfg.action. info: task (instructed), cue_task (task the
    cue implies, -1 if none), satisfied (task the scene satisfies now: the instructed one if it is,
    else the lowest index, else -1), success, paraphrase, split. reset options: "split" (overrides
    cfg.split), "task" (forces the instructed task). Keyword overrides of cfg fields:
    PushEnv(regime="ambiguous").

    For the tools of gym-pusht and LeRobot: info["is_success"] (= success), `task_description` (the
    instruction as text, which LeRobot's evaluation passes to the policy), and `obs_type`, one of
    OBS_TYPES: None is the Dict above; the others use gym-pusht's names, "pixels" (the image alone),
    "pixels_agent_pos" and "environment_state_agent_pos" (Dicts of "pixels" or "environment_state",
    the object rows flattened to (n_objects * OBJECT_DIM,), and "agent_pos", the "agent" entry) and
    "state" (gym-pusht's default: one flat vector, the object rows flattened then the agent). Those
    carry no instruction ids: the words come as text. gymnasium.make applies a TimeLimit of
    EnvConfig.max_steps (the env truncates there itself too); with another max_steps pass
    max_episode_steps to make as well."""
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, cfg=None, render_mode=None, obs_type=None, **overrides):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r}, expected None or 'rgb_array'")
        if obs_type not in OBS_TYPES:
            raise ValueError(f"obs_type={obs_type!r}, expected one of {OBS_TYPES}")
        self.cfg, self.render_mode, self.obs_type = (replace(cfg or EnvConfig(), **overrides),
                                                     render_mode, obs_type)
        S, spaces = self.cfg.image_size, gymnasium.spaces
        pixels = spaces.Box(0, 255, (S, S, 3), np.uint8)
        agent = spaces.Box(-1.0, 1.0, (AGENT_DIM,), np.float32)
        flat_rows = self.cfg.n_objects * toy_scene.OBJECT_DIM  # the object rows, flattened
        self.observation_space = {
            None: lambda: spaces.Dict({
                "pixels": pixels,
                "objects": spaces.Box(-1.0, 1.0, (self.cfg.n_objects, toy_scene.OBJECT_DIM),
                                      np.float32),
                "agent": agent,
                "instruction": spaces.MultiDiscrete(
                    np.full(toy_scene.MAX_INSTR_LEN, len(toy_scene.VOCAB)), dtype=np.int64)}),
            "pixels": lambda: pixels,
            "pixels_agent_pos": lambda: spaces.Dict({"pixels": pixels, "agent_pos": agent}),
            "environment_state_agent_pos": lambda: spaces.Dict({
                "environment_state": spaces.Box(-1.0, 1.0, (flat_rows,), np.float32),
                "agent_pos": agent}),
            "state": lambda: spaces.Box(-1.0, 1.0, (flat_rows + AGENT_DIM,), np.float32),
        }[obs_type]()
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.space = None

    @property
    def task_description(self):
        """The instruction of the current episode as text, e.g. "push the red block to the left
        goal"."""
        if self.space is None:
            raise RuntimeError("call reset() before reading task_description")
        return toy_scene.detokenize(self.instruction)

    def task_names(self):
        """This scene's [(block_name, goal_name)] in task-index order (its blocks' colours:
        cfg.palette)."""
        return toy_scene.task_names(self.cfg, self.colours)

    @property
    def colours(self):
        """This scene's blocks' colours, indices into BLOCK_NAMES."""
        if not hasattr(self, "scene_colours"):
            raise RuntimeError("call reset() before reading colours")
        return tuple(range(self.cfg.n_blocks)) if self.scene_colours is None else self.scene_colours

    def _build_space(self, state):
        """A fresh space, bodies always created in the same order (pymunk is deterministic given
        that)."""
        cfg, A, w = self.cfg, self.cfg.arena, 10.0
        space = pymunk.Space()
        space.gravity, space.damping, space.iterations = (0.0, 0.0), 0.0, 10
        # thick walls, inner faces on the border
        shapes = [pymunk.Segment(space.static_body, a, b, w)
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
        # correct the whole error each substep at up to 1.5x the nominal speed: the agent reaches
        # its target within the control step unless something stops it
        joint.error_bias, joint.max_force = 0.0, cfg.agent_max_force
        joint.max_bias = 1.5 * math.sqrt(2) * cfg.max_step_size * cfg.control_hz
        shapes += [self.agent, pymunk.Circle(self.agent, cfg.agent_radius), self.control, joint]
        for s in shapes:
            if isinstance(s, pymunk.Shape):
                s.friction = cfg.friction
        space.add(*shapes)
        self.space = space

    def _physics_step(self, action):
        """One control step: the agent's target moves by up to max_step_size per axis (cfg.action
        says how the action names it), clipped to the arena."""
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"action {action!r} is not numeric") from e
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,), got shape {a.shape}: {a}")
        if np.isnan(a).any():
            raise ValueError(f"action {a} contains NaN")
        # clip-then-cast == cast-then-clip, without overflow
        a = np.clip(a, -1.0, 1.0).astype(np.float32)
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
        return toy_scene.State(np.array(self.agent.position), blocks, self.goals, self.cue_pos,
                               self.cue_colour, self.scene_colours)

    def satisfied(self):
        """Task index the scene satisfies (the instructed one first, else the lowest), or -1."""
        cfg, R2 = self.cfg, self.cfg.goal_radius ** 2
        inside = [[(b.position.x - gx) ** 2 + (b.position.y - gy) ** 2 < R2
                   for gx, gy in self.goals] for b in self.blocks]
        done = [i * cfg.n_goals + j for i in range(cfg.n_blocks) for j in range(cfg.n_goals)
                if inside[i][j] and sum(inside[k][j] for k in range(cfg.n_blocks)) == 1]
        return self.task if self.task in done else (done[0] if done else -1)

    def _obs(self):
        agent = np.clip(np.array(self.agent.position) * (2.0 / self.cfg.arena) - 1.0, -1.0, 1.0)
        state = self.get_state()
        if self.obs_type is None:  # the project's own Dict, as it always was
            return {"pixels": toy_scene.render(state, self.cfg, self.cfg.image_size),
                    "objects": toy_scene.object_features(state, self.cfg),
                    "agent": agent.astype(np.float32), "instruction": self.instruction.copy()}
        if self.obs_type == "pixels":
            return toy_scene.render(state, self.cfg, self.cfg.image_size)
        if self.obs_type == "pixels_agent_pos":
            return {"pixels": toy_scene.render(state, self.cfg, self.cfg.image_size),
                    "agent_pos": agent.astype(np.float32)}
        if self.obs_type == "state":
            return np.concatenate([toy_scene.object_features(state, self.cfg).reshape(-1),
                                   agent]).astype(np.float32)
        return {"environment_state": toy_scene.object_features(state, self.cfg).reshape(-1),
                "agent_pos": agent.astype(np.float32)}

    def _info(self, sat):
        return {"task": self.task, "cue_task": self.cue_task, "satisfied": sat,
                "success": sat == self.task, "is_success": sat == self.task,
                "paraphrase": self.paraphrase, "split": self.split}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        # refused before anything is drawn
        if options is not None and not isinstance(options, dict):
            raise TypeError("reset options must be a dict such as {'split': 'cf_both', 'task': 2} "
                            f"or None, got {type(options).__name__} {options!r}")
        options, cfg, n = dict(options or {}), self.cfg, self.cfg.n_tasks
        split, task = options.pop("split", cfg.split), options.pop("task", None)
        if options:
            raise ValueError(f"unknown reset options {sorted(options)}")
        if not isinstance(split, str):
            raise TypeError(f"reset option split must be a str, one of {SPLITS}, got "
                            f"{type(split).__name__} {split!r}")
        if task is not None and (isinstance(task, bool) or not isinstance(task, (int, np.integer))):
            raise TypeError(f"reset option task must be an int in [0, {n}), got "
                            f"{type(task).__name__} {task!r}")
        if split != cfg.split:
            replace(cfg, split=split)  # validates the split
        # layout and task from separate streams: a seed fixes the layout whatever the regime and
        # split
        layout_ss, task_ss = np.random.SeedSequence(int(self.np_random.integers(2**63))).spawn(2)
        state, cue = toy_scene.sample_layout(cfg, np.random.default_rng(layout_ss), split)
        trng = np.random.default_rng(task_ss)
        u, k = trng.random(), int(trng.integers(n))
        para = int(trng.integers(len(toy_scene.TEMPLATES)))
        if split == "train":
            drawn = k if u < _ambiguous_fraction(cfg) else cue
        elif split.startswith("cf_"):
            cands = _split_candidates(cfg, split, cue)
            drawn = cands[int(trng.integers(len(cands)))]
        elif split == "held_out_colour":  # the held-out block, the goal uniform
            block = state.colours.index(toy_scene.BLOCK_NAMES.index(cfg.held_out_colour))
            drawn = block * cfg.n_goals + k % cfg.n_goals
        else:
            drawn, state.cue_colour = k, (None if split == "ood_nocue"
                                          else toy_scene.NOVEL_CUE_COLOUR)
        if task is not None and not 0 <= task < n:
            raise ValueError(f"task={task} out of range [0, {n})")
        self.split, self.task = split, drawn if task is None else int(task)
        self.paraphrase = para if cfg.paraphrase < 0 else cfg.paraphrase
        shown = state.cue_colour not in (None, toy_scene.NOVEL_CUE_COLOUR) and cfg.cue_strength > 0
        self.cue_task = cue if shown else -1
        self.goals, self.cue_pos, self.cue_colour = state.goals, state.cue_pos, state.cue_colour
        self.scene_colours = state.colours
        self.instruction = toy_scene.encode_instruction(
            toy_scene.instruction_text(self.task_names()[self.task], self.paraphrase))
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
            return toy_scene.render(self.get_state(), self.cfg, self.cfg.render_size)
        return None


if "LangForcePush-v0" not in gymnasium.registry:
    # max_episode_steps: gymnasium.make wraps the env in a TimeLimit, whose _max_episode_steps
    # LeRobot's evaluation reads; the env truncates at cfg.max_steps itself, so the two agree at the
    # default
    gymnasium.register(id="LangForcePush-v0", entry_point=PushEnv,
                       max_episode_steps=EnvConfig.max_steps)


if __name__ == "__main__":
    # each regime's H(l | v), and one scene of each as the policy sees it
    for cfg in [EnvConfig(regime=r, rho=0.3 if r == "graded" else 0.0) for r in REGIMES]:
        env = PushEnv(cfg)
        obs, info = env.reset(seed=0)
        print(f"{cfg.regime:13s} H(task | v) = {task_entropy(cfg):.3f} nats; scene 0: "
              f"'{toy_scene.detokenize(obs['instruction'])}' "
              f"(the cue says task {info['cue_task']}); "
              f"objects {obs['objects'].shape}, pixels {obs['pixels'].shape}")
