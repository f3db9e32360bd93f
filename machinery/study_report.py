"""study_report.py: the claims study's report, docs/results/claims.md, and its figure of the words per seed.

Everything here renders what claims.summary computed by the study's rules (the gate, the shortcut, the
verdicts and the claims of docs/results/preregistration.md) and decides nothing itself: a summary is a dict
of plain values,

    runs, results, world, budget           how many result files, their folder, the study's settings
    references                             the backbone's measures before post-training, and their floors
    cells: [dict(rho, arm, trained,        per (rho, arm), in the report's order: the arm whose runs it
                 seeds, below)]            reads (itself, or the trained arm of a guided one), the per-seed
                                           measures (claims.seed_measures, each with "competent" and
                                           "shortcut") and whether the arm is below the competence share
    verdicts: [dict]                       claims.verdicts
    claims: [(gated, all)]                 claims.claims on the competent seeds and on all, claim by claim

so the report can be read, and tested, from any summary (tests/test_claims.py builds them from synthetic
result files).
"""
import math
import os

import numpy as np

from machinery import report
from machinery.folders import atomic_write

COLUMNS = ("id_success", "cf_both_words", "cf_both_scene", "cf_both_block_words", "cf_both_goal_words",
           "cf_block_words", "cf_goal_words", "ood_nocue_success", "choice_cf_both_words", "choice_ood_nocue_words")
KEPT = ("nll_post_token", "lm_nll_token", "grounding_mse")  # the backbone after post-training (trained arms)


def fmt_ci(values, digits: int = 2) -> str:
    """'mean ± half-width' of the measured values (NaN: not measured), '–' where none is."""
    values = [v for v in values if not math.isnan(v)]
    if not values:
        return "–"
    mean, ci = report.mean_ci(values)
    return report.num(mean, digits) + ("" if math.isnan(ci) else f" ± {report.num(ci, digits)}")


def column(rows: list[dict], key: str) -> list[float]:
    return [float(r[key]) for r in rows]


def arms_table(cells: list[dict]) -> list[str]:
    lines = ["| rho | arm | seeds | competent | shortcut (all; competent) | " + " | ".join(COLUMNS) + " |",
             "|" + "---|" * (5 + len(COLUMNS))]
    for cell in cells:
        rows = cell["seeds"]
        comp = [r for r in rows if r["competent"]]
        gate = " (below competence)" if cell["below"] else ""
        short = f"{sum(r['shortcut'] for r in rows)}/{len(rows)}; {sum(r['shortcut'] for r in comp)}/{len(comp)}"
        lines.append(f"| {cell['rho']:g} | {cell['arm']} | {len(rows)} | {len(comp)}{gate} | {short} | "
                     + " | ".join(fmt_ci(column(rows, c)) for c in COLUMNS) + " |")
    return lines


def verdicts_table(verdicts: list[dict]) -> list[str]:
    lines = ["| rho | arm | words, competent seeds | words, all seeds | shortcut fraction (baseline's minus the "
             "fix's), competent | the same, all seeds | gate left out |", "|---|---|---|---|---|---|---|"]
    for v in verdicts:
        cell = lambda key: f"**{v[key][0]}**: {v[key][1]}"  # noqa: E731
        lines.append(f"| {v['rho']:g} | {v['arm']} | {cell('words_competent')} | {cell('words_all')} | "
                     f"{cell('shortcut_competent')} | {cell('shortcut_all')} | {v['dropped']} |")
    differ = [v for v in verdicts if v["differ"]]
    return lines + ["", "Where the two verdicts on the words differ: " + ("; ".join(
        f"{v['arm']} rho {v['rho']:g} (left out: {v['dropped']})" for v in differ) or "nowhere") + "."]


def kept_table(cells: list[dict], references: dict) -> list[str]:
    """The backbone after post-training, per trained arm (a guided arm acts with the same weights)."""
    ref = lambda k: report.num(references[k], 3)  # noqa: E731
    lines = ["The backbone after post-training, per trained arm: nll_post_token, the instruction's NLL given the "
             "training scene (nats/token; a backbone that ignores the scene gets about the language's entropy, "
             f"{ref('lm_nll_floor')}, one that reads the task off it less); lm_nll_token, the NLL of words "
             f"independent of the scene (floor {ref('lm_nll_floor')}, {ref('pre_lm_nll_token')} before "
             f"post-training); grounding_mse, a refitted linear readout's error from the word states to the "
             f"named objects (chance {ref('grounding_chance')}, {ref('pre_grounding_mse')} before) "
             "(evaluate.py's docstring, section 7).", "",
             "| rho | arm | seeds | " + " | ".join(KEPT) + " |", "|" + "---|" * (3 + len(KEPT))]
    for cell in cells:
        if cell["arm"] == cell["trained"]:
            lines.append(f"| {cell['rho']:g} | {cell['arm']} | {len(cell['seeds'])} | "
                         + " | ".join(fmt_ci(column(cell["seeds"], c), 3) for c in KEPT) + " |")
    return lines


def per_seed_table(cells: list[dict]) -> list[str]:
    lines = ["| rho | arm | seed | " + " | ".join(COLUMNS + KEPT) + " | competent | shortcut |",
             "|" + "---|" * (5 + len(COLUMNS + KEPT))]
    for cell in cells:
        for r in cell["seeds"]:
            lines.append(f"| {cell['rho']:g} | {cell['arm']} | {r['seed']} | " + " | ".join(
                "–" if math.isnan(r[c]) else report.num(r[c], 3 if c in KEPT else 2) for c in COLUMNS + KEPT)
                + f" | {'yes' if r['competent'] else 'no'} | {'yes' if r['shortcut'] else 'no'} |")
    return lines


def markdown(summary: dict, figure: str | None = None) -> str:
    """docs/results/claims.md's text: the arms, the verdicts, the claims, the figure, every seed."""
    lines = ["# The shortcut study on goal_block (issue 27)", "",
             f"{summary['runs']} runs in `{summary['results']}/`; world {summary['world']}, budget "
             f"{summary['budget']}; rules: [preregistration.md](preregistration.md). Generated by "
             "`python claims.py --report`.", "",
             "Columns (evaluate.py's docstring): closed-loop rates of the first task done, on counterfactual scenes "
             "(cf_both: the cue names another block and goal; words / scene: the instructed / the cue's task; "
             "block_words: the words' block in the cue's goal; goal_words: the cue's block in the words' goal), "
             "success without the cue, and the open-loop task choice (choice_*, chance 0.5).", "",
             "## Arms: means (95% t-interval over seeds), the gate, the shortcut", "",
             *arms_table(summary["cells"]),
             "", "## Verdicts of the fixes (each against the baseline at the same rho)", "",
             *verdicts_table(summary["verdicts"]),
             "", "## The paper's claims", "", "| claim | statement | competent seeds | all seeds |", "|---|---|---|---|"]
    for c, a in summary["claims"]:
        lines.append(f"| {c['id']} | {c['claim']} | **{c['verdict']}** {c['detail']} | **{a['verdict']}** "
                     f"{a['detail']} |")
    differ = [f"{c['id']} ({c['verdict']} on the competent seeds, {a['verdict']} on all)"
              for c, a in summary["claims"] if c["verdict"] != a["verdict"]]
    lines += ["", "Where the two verdicts of a claim differ: " + ("; ".join(differ) or "nowhere") + "."]
    if figure:
        lines += ["", f"![cf_both words rate per seed per arm]({os.path.basename(figure)})", ""]
    lines += ["## What the backbone keeps", "", *kept_table(summary["cells"], summary["references"]), "",
              "## Per seed", "", *per_seed_table(summary["cells"])]
    return "\n".join(lines) + "\n"


def words_figure(summary: dict):
    """cf_both words rate per seed per arm, one panel per rho, a colour per trained arm (a guided arm in its
    trained arm's); hollow markers: seeds below the gate. The figure, on whatever matplotlib backend is
    current (notebook 03 shows it inline)."""
    import matplotlib.pyplot as plt
    rhos = sorted({c["rho"] for c in summary["cells"]})
    trained = list(dict.fromkeys(c["trained"] for c in summary["cells"]))
    fig, axes = plt.subplots(1, max(1, len(rhos)), figsize=(4 + 3 * len(rhos), 3.6), squeeze=False)
    for ax, rho in zip(axes[0], rhos):
        cells = [c for c in summary["cells"] if c["rho"] == rho]
        for i, cell in enumerate(cells):
            x = i + np.linspace(-0.2, 0.2, len(cell["seeds"]))
            for xi, r in zip(x, cell["seeds"]):
                colour = report.PALETTE[trained.index(cell["trained"]) % len(report.PALETTE)]
                ax.plot(xi, r["cf_both_words"], "o", color=colour,
                        fillstyle="full" if r["competent"] else "none")
        ax.set_xticks(range(len(cells)), [c["arm"] for c in cells], rotation=60, ha="right", fontsize=8)
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(f"rho {rho:g}")
        ax.set_ylabel("cf_both words rate")
    fig.tight_layout()
    return fig


def write(summary: dict, out: str) -> str:
    """The report at `out` and, where there are runs, its figure beside it (study_cf_both_words.png); the text."""
    figure = None
    if summary["cells"]:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig = words_figure(summary)
        figure = os.path.join(os.path.dirname(out), "study_cf_both_words.png")
        atomic_write(figure, lambda p: fig.savefig(p, dpi=110, format="png"))
        plt.close(fig)
    text = markdown(summary, figure)
    atomic_write(out, lambda p: open(p, "w").write(text))
    return text
