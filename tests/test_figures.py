"""The figures explain themselves without a caption: the filmstrip names the agent, the cue and every goal
and says what each row did; each seed has its own line style; the bar charts name their methods on the
axis and hold one legend."""
import os

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.figure  # noqa: E402

from machinery import report, videos  # noqa: E402
from runconfig import RunConfig
import toy_env  # noqa: E402
import toy_scene  # noqa: E402

SPLITS = ("cf_block", "cf_goal", "cf_both")


@pytest.fixture
def saved(monkeypatch, tmp_path):
    """The figures that report.py saves, by file name, still open."""
    monkeypatch.chdir(tmp_path)
    figs, real = {}, matplotlib.figure.Figure.savefig

    def keep(self, path, *a, **kw):
        figs[os.path.basename(path)] = self
        return real(self, path, *a, **kw)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    return figs


def result(mode, seed, rng):
    log = [dict(step=s, fm_post=1.0 / s, fm_prior=float("nan"), llr=float("nan"), nll_post=2.0, nll_prior=float("nan"),
                id_success=float(rng.random())) for s in (10, 20, 30)]
    return dict(config=dict(mode=mode, seed=seed, lam=0.3, beta=0.1, n_queries=8), log=log, fm_post_final=0.1,
                **{f"choice_{s}_{w}": float(rng.random()) for s in SPLITS for w in ("words", "scene")})


def test_every_seed_has_its_own_line_style_and_the_bars_name_their_methods_with_one_legend(saved):
    rng = np.random.default_rng(0)
    report.plot_results([result(m, s, rng) for m in ("baseline", "langforce") for s in (0, 1, 2)], ".")
    lines = saved["success_curves.png"].axes[0].get_lines()
    style = {line.get_label(): (line.get_linestyle(), line.get_marker(), line.get_color()) for line in lines}
    for m in ("baseline", "langforce"):
        assert len({style[f"{m} seed {s}"][:2] for s in (0, 1, 2)}) == 3  # the seeds of a method differ
    assert style["baseline seed 0"][:2] == style["langforce seed 0"][:2]  # a seed keeps its style across methods
    assert style["baseline seed 0"][2] != style["langforce seed 0"][2]    # and a method its colour
    bars = saved["follows_words_vs_scene.png"]
    assert len(bars.legends) == 1 and all(ax.get_legend() is None for ax in bars.axes)
    for ax in bars.axes:
        assert [t.get_text() for t in ax.get_xticklabels()] == ["baseline", "langforce"]
    assert [ax.get_title() for ax in bars.axes] == ["the cue names another block", "the cue names another goal",
                                                    "the cue names another block and goal"]


def test_a_learning_curve_ends_at_the_final_evaluation(saved):
    """With --eval-every 1000 and 1500 steps the log holds one curve point; the run's final ID success, on
    the same scenes, is the curve's last point (and is not added twice when the log already ends there)."""
    rng = np.random.default_rng(0)
    short = dict(result("baseline", 0, rng), id_success=0.85)
    short["config"] = dict(short["config"], steps=45)
    ends = dict(result("baseline", 1, rng), id_success=0.5)
    ends["config"] = dict(ends["config"], steps=30)
    report.plot_results([short, ends], ".")
    lines = {line.get_label(): line for line in saved["success_curves.png"].axes[0].get_lines()}
    assert list(lines["baseline seed 0"].get_xdata()) == [10, 20, 30, 45]
    assert lines["baseline seed 0"].get_ydata()[-1] == 0.85
    assert list(lines["baseline seed 1"].get_xdata()) == [10, 20, 30]
    assert lines["baseline seed 1"].get_ydata()[-1] == ends["log"][-1]["id_success"]


def test_the_filmstrip_holds_its_key_and_each_rows_outcome(saved):
    env = toy_env.PushEnv(toy_env.EnvConfig(split="cf_both"), render_mode="rgb_array")
    env.reset(seed=0)
    frames = [env.render()] * 7
    key = dict(goals=[("left", 0.25, 0.6), ("right", 0.7, 0.4)], cue=(0.5, 0.5, (0.0, 0.75, 0.75)))
    rows = [("baseline", frames, "did the instructed task"),
            ("langforce", frames, "did another task: red block to right goal (the cue's)")]
    report.filmstrip(rows, "title", "film.png", key=key)
    fig = saved["film.png"]
    legend, = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == ["agent (black dot)", "cue disc",
                                                          "goal zone (named on the first frame)"]
    axes = np.array(fig.axes).reshape(2, 6)
    for r, (label, _, outcome) in enumerate(rows):
        assert [t.get_text() for t in axes[r, 0].texts] == ["left", "right"]
        assert axes[r, 0].get_ylabel().replace("\n", " ") == f"{label} {outcome}"
        assert all(ax.get_title() == "" for ax in axes[r])  # step labels below the frames, clear of the row above
        assert [ax.get_xlabel() for ax in axes[r]] == [f"step {i}" for i in np.linspace(0, 6, 6).astype(int)]
    # the rows do not overlap: each row's step labels lie above the next row's frames
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    canvas = FigureCanvasAgg(fig)
    canvas.draw()  # the frames take their aspect at drawing
    renderer = canvas.get_renderer()
    label_bottom = min(ax.xaxis.label.get_window_extent(renderer).y0 for ax in axes[0])
    assert label_bottom > max(ax.get_window_extent(renderer).y1 for ax in axes[1])


def mirrored(cfg, split, task_of):
    """A stand-in for evaluate.policy_fn that drives a copy of record_episode's env (same split, same scene,
    deterministic, so in lockstep with it) with the scripted expert of task_of(env), or holds the agent
    still where task_of gives None."""
    import evaluate
    import toy_data
    env = toy_env.PushEnv(cfg.env_config(split))
    env.reset(seed=toy_data.eval_seeds(evaluate.SEEDS["closed_loop"], 1)[0])

    def act(v, agent, instruction):
        assert np.array_equal(v[0], env._obs()[cfg.obs])  # the scene record_episode shows the policy
        chunk = []
        for _ in range(cfg.n_action_steps):
            task = task_of(env)
            still = np.asarray(agent[0], np.float32) if cfg.action == "target" else np.zeros(2, np.float32)
            chunk.append(still if task is None else toy_data.expert_action(env, task=task))
            env.step(chunk[-1])
        return np.stack(chunk)[None]
    return act


@pytest.mark.parametrize("follows", ["words", "cue", "nothing"])
def test_record_episode_says_which_task_was_done(follows, monkeypatch):
    import evaluate
    cfg = RunConfig(mode="baseline")
    task_of = dict(words=lambda env: env.task, cue=lambda env: env.cue_task, nothing=lambda env: None)[follows]
    monkeypatch.setattr(evaluate, "policy_fn", lambda policy, seed: mirrored(cfg, "cf_both", task_of))
    ep = videos.record_episode(None, cfg, "cf_both")
    names = toy_scene.task_names(cfg.env_config("cf_both"))
    want = {"words": "did the instructed task",
            "cue": "did another task: {} block to {} goal (the cue's)".format(*names[ep["info"]["cue_task"]]),
            "nothing": f"no task done in {cfg.max_steps} steps"}[follows]
    assert ep["outcome"] == want and len(ep["frames"]) - 1 <= cfg.max_steps


def test_record_episode_says_where_the_goals_are():
    cfg = RunConfig(mode="baseline")
    ep = evaluate_episode(cfg)
    assert [g for g, _, _ in ep["key"]["goals"]] == toy_scene.GOAL_NAMES[:cfg.n_goals]
    assert all(0 < x < 1 and 0 < y < 1 for _, x, y in ep["key"]["goals"])
    x, y, colour = ep["key"]["cue"]
    assert 0 < x < 1 and 0 < y < 1 and all(0 <= c <= 1 for c in colour)
    # the key's places are where the frame paints them: a goal's grey at its centre
    frame, side = ep["frames"][0], ep["frames"][0].shape[0]
    for _, gx, gy in ep["key"]["goals"]:
        assert tuple(frame[int(gy * side), int(gx * side)]) == toy_scene.GOAL_COLOUR


def evaluate_episode(cfg):
    import train
    return videos.record_episode(train.make_policy(cfg).eval(), cfg, "cf_both")
