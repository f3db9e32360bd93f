"""report.py: what a command's runs measured, as a table, plots, a filmstrip and a time breakdown.

Everything here takes results (the dicts that train.run_one writes as metrics.json) and paths, never a
policy or a config to rebuild one from: train.py records what a figure needs (videos.record_episode)
and passes it in. Statistics: each measure's mean over the seeds and the half-width of its 95%
t-interval, mean +- t_(0.975, n-1) s / sqrt(n), and the two intervals the claims study's verdicts use (of a
paired difference, and Welch's of a difference of means); a run whose figures are impossible for a run that
trained (`divergence`) is named and left out of the means.
"""
import json
import math
import os

import numpy as np

from langforce import MODES, LangForceConfig
from machinery.folders import atomic_write, save_json

METHOD_DEFAULTS = LangForceConfig()  # runs at the method's defaults are named by their mode alone
PALETTE = ["tab:blue", "tab:orange", "tab:gray", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink"]
SEED_STYLES = ["-", "--", ":", "-."]  # one line style per seed in the learning curves


# -----------------------------------------------------------------------------
# statistics

def betainc(a: float, b: float, x: float) -> float:
    """The regularized incomplete beta function I_x(a, b), by its continued fraction (Lentz's method), which
    converges fast for x < (a + 1) / (a + b + 2); above that, through I_x(a, b) = 1 - I_(1-x)(b, a)."""
    if x <= 0.0 or x >= 1.0:
        return max(0.0, min(1.0, x))
    if x > (a + 1) / (a + b + 2):
        return 1.0 - betainc(b, a, 1.0 - x)
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)) / a
    tiny, f, c, d = 1e-300, 1.0, 1.0, 0.0
    for i in range(1000):
        m = i // 2
        num = 1.0 if i == 0 else m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)) if i % 2 == 0 else \
            -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))
        d = 1.0 + num * d
        d = 1.0 / (d if abs(d) > tiny else tiny)
        c = 1.0 + num / c if abs(c) > tiny else tiny
        f *= c * d
        if abs(1.0 - c * d) < 1e-15:
            break
    return front * (f - 1.0)


def t_quantile(q: float, df: float) -> float:
    """The q-quantile of Student's t with `df` degrees of freedom, q in (0.5, 1), by bisection on its CDF,
    P(T <= t) = 1 - I_(df / (df + t^2))(df / 2, 1 / 2) / 2 for t >= 0 (exact for any df, no table)."""
    if not (0.5 < q < 1 and df > 0):
        raise ValueError(f"t_quantile needs 0.5 < q < 1 and df > 0, got q={q}, df={df}")
    tail = lambda t: 0.5 * betainc(df / 2, 0.5, df / (df + t * t))  # noqa: E731 -- P(T > t)
    lo, hi = 0.0, 1.0
    while tail(hi) > 1 - q:
        lo, hi = hi, 2 * hi
    for _ in range(100):  # to float precision
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if tail(mid) > 1 - q else (lo, mid)
    return (lo + hi) / 2


def mean_ci(values) -> tuple[float, float]:
    """Mean and half-width of the 95% t-interval (NaN half-width for a single value)."""
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], dtype=float)
    if len(v) == 0:
        return float("nan"), float("nan")
    if len(v) == 1:
        return float(v[0]), float("nan")
    return float(v.mean()), float(t_quantile(0.975, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v)))


def paired(a: list[float], b: list[float]) -> tuple[float, float, float]:
    """Mean and 95% t-interval of the per-seed differences a - b (NaN unless both have the same seeds)."""
    if len(a) != len(b) or not a:
        return float("nan"), float("nan"), float("nan")
    mean, ci = mean_ci(np.asarray(a, float) - np.asarray(b, float))
    ci = 0.0 if math.isnan(ci) else ci
    return mean, mean - ci, mean + ci


def welch(a: list[float], b: list[float]) -> tuple[float, float, float]:
    """Mean(a) - mean(b) and its 95% Welch interval: se^2 = s_a^2 / n_a + s_b^2 / n_b, t quantile at the
    Welch-Satterthwaite df = se^4 / ((s_a^2 / n_a)^2 / (n_a - 1) + (s_b^2 / n_b)^2 / (n_b - 1)). NaN with
    fewer than 2 values on a side; where both sides have no spread (se = 0) the interval is the point."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if len(a) < 2 or len(b) < 2:
        return float("nan"), float("nan"), float("nan")
    d = float(a.mean() - b.mean())
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    if va + vb == 0:
        return d, d, d
    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    half = t_quantile(0.975, df) * math.sqrt(va + vb)
    return d, d - half, d + half


def num(x: float, digits: int = 2) -> str:
    """x with `digits` decimals, and no minus sign on a value that rounds to zero ("-0.00" reads as a sign)."""
    s = f"{x:.{digits}f}"
    return s[1:] if s.startswith("-") and float(s) == 0 else s


# -----------------------------------------------------------------------------
# tables and plots

TABLE = [("choice_train_words", "ID choice"), ("choice_cf_both_words", "CF choice: words"),
         ("choice_cf_both_scene", "CF choice: scene"), ("choice_ood_nocue_words", "no-cue choice"),
         ("choice_ood_novel_words", "novel-cue choice"), ("id_success", "ID success"),
         ("ood_nocue_success", "no-cue success"),
         ("blank_success", "blank-l success"), ("fm_post_final", "final FM"), ("nll_post_token", "NLL l|v"),
         ("cmi_frac", "I(l;a|v)/log n")]
# what post-training held out (evaluate.held_out_measures), shown where a run measured it
HELD_OUT_TABLE = [("held_out_phrasing_success", "held-out phrasing success"),
                  ("held_out_colour_success", "held-out colour success")]


CMI_FLOOR = -0.1  # I(l; a | v) / log n lies in [0, 1]; below this it is negative beyond the estimator's error
FM_GROWTH = 2.0   # a final FM loss above this multiple of its first logged value: training went the wrong way


def divergence(metrics: dict) -> str:
    """Why a finished run's figures are impossible for a run that trained ('' if they are not)."""
    why = []
    cmi = metrics.get("cmi_frac")  # NaN in memory, None in metrics.json: not measured
    if cmi is not None and cmi < CMI_FLOOR:
        why.append(f"I(l;a|v)/log n = {metrics['cmi_frac']:.4g} < {CMI_FLOOR:g}")
    first = metrics["log"][0]["fm_post"]
    if metrics["fm_post_final"] > FM_GROWTH * first:
        why.append(f"final FM {metrics['fm_post_final']:.4g} > {FM_GROWTH:g} x the first logged {first:.4g}")
    return "; ".join(why)


def summarise(results: list[dict]) -> dict:
    """{method: {metric: (mean, ci)}} over the seeds whose run did not diverge (`divergence`); n_seeds counts
    those, n_diverged the others."""
    by = {}
    for r in results:
        c = r["config"]
        key = c["mode"] + ("" if all(c[k] == getattr(METHOD_DEFAULTS, k) for k in ("lam", "beta", "n_queries"))
                           else f" (lam {c['lam']}, beta {c['beta']}, K {c['n_queries']})")
        by.setdefault(key, []).append(r)
    out = {}
    for k, rs in by.items():
        ok = [r for r in rs if not divergence(r)]
        out[k] = {m: mean_ci([r.get(m, float("nan")) for r in ok]) for m in rs[0] if m not in ("config", "log")} \
            | {"n_seeds": (len(ok), 0.0), "n_diverged": (len(rs) - len(ok), 0.0)}
    return out


def results_table(summary: dict) -> str:
    fmt = lambda mc: num(mc[0]) + ("" if math.isnan(mc[1]) else f" ± {num(mc[1])}")
    table = TABLE[:-5] + [c for c in HELD_OUT_TABLE if any(c[0] in s for s in summary.values())] + TABLE[-5:]
    names = [n.replace("|", "\\|") for _, n in table]  # a bare | inside a cell would split it in markdown
    lines = ["| method | seeds | diverged | " + " | ".join(names) + " |", "|---" * (len(table) + 3) + "|"]
    for method, s in summary.items():
        lines.append(f"| {method} | {s['n_seeds'][0]} | {s['n_diverged'][0]} | "
                     + " | ".join(fmt(s.get(k, (float('nan'),) * 2)) for k, _ in table) + " |")
    return "\n".join(lines)


def plot_results(results: list[dict], out_dir: str) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    paths = []
    methods = sorted({r["config"]["mode"] for r in results}, key=MODES.index)
    colors = {m: PALETTE[MODES.index(m) % len(PALETTE)] for m in methods}
    terms = ["fm_post", "fm_prior", "llr", "nll_post", "nll_prior"]
    fig, axes = plt.subplots(1, len(terms), figsize=(4 * len(terms), 3.2))
    for ax, term in zip(axes, terms):
        for m in methods:
            logs = [r["log"] for r in results if r["config"]["mode"] == m]
            steps = [e["step"] for e in logs[0]]
            vals = np.array([[e[term] for e in lg] for lg in logs], dtype=float)  # (seeds, points); NaN (or
            # None, as metrics.json stores it): not this mode's term
            if not np.isnan(vals).all():
                vals = vals.mean(0)
                ax.plot(steps, vals, label=m, color=colors[m])
        ax.set(title=term, xlabel="step", ylabel="nats/token" if term.startswith(("nll", "llr")) else "loss")
        if term.startswith("fm"):
            ax.set_yscale("log")
    axes[0].legend()
    fig.suptitle("Training curves (mean over seeds)")
    fig.tight_layout()
    paths.append(os.path.join(out_dir, "loss_curves.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    if any("id_success" in e for r in results for e in r["log"]):  # --eval-every: the learning curves
        fig, ax = plt.subplots(figsize=(5, 3.4))
        seeds = sorted({r["config"]["seed"] for r in results})
        for r in results:
            pts = [(e["step"], e["id_success"]) for e in r["log"] if "id_success" in e]
            if "id_success" in r and (not pts or pts[-1][0] != r["config"]["steps"]):  # the final evaluation ends it
                pts.append((r["config"]["steps"], r["id_success"]))
            k = seeds.index(r["config"]["seed"])  # each seed its own line style and marker, each method its colour
            ax.plot(*zip(*pts), marker="osD^v"[k % 5], ms=3, ls=SEED_STYLES[k % len(SEED_STYLES)],
                    color=colors[r["config"]["mode"]], label=f"{r['config']['mode']} seed {r['config']['seed']}")
        ax.set(xlabel="step", ylabel="closed-loop ID success", ylim=(0, 1), title="Learning curves")
        ax.legend(fontsize=7)
        fig.tight_layout()
        paths.append(os.path.join(out_dir, "success_curves.png"))
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)

    summary = summarise(results)
    shown = [k for k in summary if k in methods]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), sharey=True)
    for ax, s in zip(axes, ("cf_block", "cf_goal", "cf_both")):
        for i, m in enumerate(shown):
            for j, (what, hatch) in enumerate((("words", ""), ("scene", "//"))):
                mu, ci = summary[m][f"choice_{s}_{what}"]
                ax.bar(i * 3 + j, mu, yerr=0 if math.isnan(ci) else ci, color=colors[m], hatch=hatch)
        ax.axhline(0.5, color="k", lw=0.8, ls=":")  # pairwise choice: chance is 1/2
        ax.set(title={"cf_block": "the cue names another block", "cf_goal": "the cue names another goal",
                      "cf_both": "the cue names another block and goal"}[s], ylim=(0, 1),
               xticks=[i * 3 + 0.5 for i in range(len(shown))], xticklabels=shown)
        ax.title.set_fontsize(10)
    axes[0].set_ylabel("rate of choosing the task")
    from matplotlib.patches import Patch
    fig.legend(handles=[Patch(facecolor="white", edgecolor="k", label="the words' task (plain)"),
                        Patch(facecolor="white", edgecolor="k", hatch="//", label="the cue's task (hatched)"),
                        Line2D([], [], color="k", lw=0.8, ls=":", label="chance (1/2)")],
               loc="upper center", ncol=3, fontsize=8, frameon=False, bbox_to_anchor=(0.5, 0.93))
    fig.suptitle("Counterfactual scenes, where the cue and the words disagree: which task does the first chunk "
                 "choose? (mean over seeds, 95% interval)", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.86))
    paths.append(os.path.join(out_dir, "follows_words_vs_scene.png"))
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


# -----------------------------------------------------------------------------
# the filmstrip, the time breakdown and the report

def filmstrip(rows: list[tuple], title: str, path: str, n_frames: int = 6, key: dict | None = None) -> str:
    """One episode per row, (label, frames, outcome), `n_frames` frames of each spread over its length,
    its outcome in words beside it. `key` (videos.record_episode's) names each goal on the first frames
    and adds a legend: the agent, the cue disc, the goals."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    fig, axes = plt.subplots(len(rows), n_frames, figsize=(2 * n_frames, 2.2 * len(rows) + 1.0), squeeze=False)
    for r, (label, frames, outcome) in enumerate(rows):
        pick = np.linspace(0, len(frames) - 1, n_frames).astype(int)
        side = frames[0].shape[0]
        for c, i in enumerate(pick):
            axes[r, c].imshow(frames[i])
            axes[r, c].set_xticks([]), axes[r, c].set_yticks([])
            axes[r, c].set_xlabel(f"step {i}", fontsize=8, labelpad=2)  # below the frame: clear of the row above
        for name, x, y in (key or {}).get("goals", []):
            axes[r, 0].text(x * side, y * side, name, ha="center", va="center", fontsize=7, color="0.25")
        axes[r, 0].set_ylabel(f"{label}\n" + outcome.replace(": ", ":\n"), fontsize=8)
    handles = [Line2D([], [], marker="o", ls="", color=(45 / 255,) * 3, label="agent (black dot)"),
               Line2D([], [], marker="o", ls="", ms=11, color=(178 / 255,) * 3,
                      label="goal zone (named on the first frame)")]
    if key and key.get("cue"):
        handles.insert(1, Line2D([], [], marker="o", ls="", ms=9, color=key["cue"][2], label="cue disc"))
    fig.suptitle(title, fontsize=10)
    fig.legend(handles=handles, loc="upper center", ncol=len(handles), fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 1 - 0.3 / fig.get_figheight()))
    # room for the row labels on the left, the step labels under each row, the title and the key on top
    fig.subplots_adjust(left=0.06, right=0.995, bottom=0.35 / fig.get_figheight(), top=1 - 0.75 / fig.get_figheight(),
                        wspace=0.06, hspace=0.35 / 2.0)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def gif(panels: list[tuple[str, list, str]], title: str, path: str, fps: float, key: str = "") -> str:
    """Episodes side by side as an animated GIF (Pillow), one panel per (label, frames, outcome), a header
    with `title` and each panel's label and outcome, and `key` below. Shorter episodes hold their last
    frame; `fps` is the env's render_fps, so the GIF plays at the speed the env steps."""
    from PIL import Image, ImageDraw, ImageFont
    font, pad, line = ImageFont.load_default(size=12), 6, 16
    side = panels[0][1][0].shape[0]
    width = len(panels) * side + (len(panels) + 1) * pad
    head, foot = 2 * line + pad, (key.count("\n") + 1) * line + pad if key else pad
    images = []
    for t in range(max(len(f) for _, f, _ in panels)):
        canvas = Image.new("RGB", (width, head + side + foot), "white")
        draw = ImageDraw.Draw(canvas)
        draw.text((pad, 2), title, fill="black", font=font)
        for i, (label, frames, outcome) in enumerate(panels):
            x = pad + i * (side + pad)
            draw.text((x, line + 2), f"{label}: {outcome}" if t >= len(frames) - 1 else f"{label} (t={t})",
                      fill="black", font=font)
            canvas.paste(Image.fromarray(frames[min(t, len(frames) - 1)]), (x, head))
        if key:
            draw.text((pad, head + side + 3), key, fill="dimgray", font=font)
        images.append(canvas)
    images += [images[-1]] * int(fps)  # hold the outcome for a second before the loop starts again
    atomic_write(path, lambda p: images[0].save(p, format="GIF", save_all=True, append_images=images[1:],
                                                duration=round(1000 / fps), loop=0, optimize=True))
    return path


def time_breakdown(results: list[dict], run_dirs: list[str]) -> str:
    """Seconds per stage summed over the runs this invocation timed (seconds.json of each run folder, in
    the order of `results`), and per run on average by method: where the wall time went."""
    per = {}
    for r, d in zip(results, run_dirs):
        path = os.path.join(d, "seconds.json")
        if os.path.exists(path):
            per.setdefault(r["config"]["mode"], []).append(json.load(open(path)))
    if not per:
        return "no run was timed (all resumed from earlier results)"
    total = {k: sum(t[k] for ts in per.values() for t in ts) for k in ("data", "train", "evaluate")}
    lines = [f"summed over the runs (process-seconds): data {total['data']:.0f} s, training {total['train']:.0f} s, "
             f"evaluation {total['evaluate']:.0f} s"]
    lines += [f"{m}: per run {np.mean([t['train'] for t in ts]):.0f} s training, "
              f"{np.mean([t['evaluate'] for t in ts]):.0f} s evaluation ({len(ts)} runs)" for m, ts in per.items()]
    return "; ".join(lines)


def report(results: list[dict], run_dirs: list[str], out_dir: str, title: str, world: str, budget: str,
           wall: float) -> str:
    """metrics.json (the summary and every run), the plots and results.md in `out_dir`; returns the table.
    `world` and `budget` describe the data and the training budget, each in a few words."""
    summary = summarise(results)
    save_json(dict(summary=summary, runs=[{k: v for k, v in r.items() if k != "log"} for r in results]),
              os.path.join(out_dir, "metrics.json"))
    plots = plot_results(results, out_dir)
    table = results_table(summary)
    text = (f"# {title}\n\n{world}, exact H(l|v) = {num(results[0]['H_l_given_v'], 3)} nats; {budget}; "
            f"wall time {wall:.0f} s ({time_breakdown(results, run_dirs)}).\n\n{table}\n\n"
            f"Mean ± 95% interval over the seeds that did not diverge ('diverged': runs whose I(l;a|v)/log n fell "
            f"below {CMI_FLOOR:g} or whose final FM loss exceeds {FM_GROWTH:g}x its first logged value, left out). "
            f"'choice' columns: open-loop task choice of the first chunk (evaluate.task_choice), pairwise, "
            f"chance 0.5: ID = instructed task in distribution; CF = counterfactual scenes whose cue contradicts "
            f"both block and goal of the words (words: the instructed task chosen; scene: the cue's task chosen); "
            f"no-cue / novel-cue = out of distribution, only the words tell the task. 'success' columns: closed "
            f"loop. NLL l|v: nats/token.\n\n"
            + "\n".join(f"![{os.path.basename(p)}]({os.path.basename(p)})" for p in plots) + "\n")
    atomic_write(os.path.join(out_dir, "results.md"), lambda p: open(p, "w").write(text))
    return table
