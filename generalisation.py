"""generalisation.py: what the VLM knew and post-training never showed (the paper's generalisation
claims).

    python generalisation.py
        every run not yet in docs/results/generalisation/, then the report
    python generalisation.py --rho 1 --seeds 0-7 --commit
        the ambiguous regime's first 8 seeds
    python generalisation.py --report
        docs/results/generalisation.md from the result files, no training

The paper's headline results are out of distribution: +8.8 / +11.3 points on SimplerEnv; on a real
robot a block colour held out of every demonstration (red: 9/30 against QwenGR00T's 2/30); its
control, an auxiliary p(l | v) loss on QwenGR00T, 56.9 against LangForce's 66.5 ("preserving generic
language alone is insufficient"); "+ Action Query" 57.5 against the full method's 63.5. Here the
stand-in VLM is pretrained on every template and every colour (pretrain.world holds nothing out),
and post-training shows it less: one template (`paraphrase` 0) and three of the palette's four
colours (`palette` 4, `held_out_colour` red). Each run is measured on the ID scenes in the two other
templates (held_out_phrasing_success) and on scenes where one block is red and the words name it
(held_out_colour_success), beside ID success (evaluate.held_out_measures). Each seed pretrains its
own backbone (`pretrain_seed` = seed), so the spread over seeds holds the pretraining's.

The rules are those of docs/results/preregistration_generalisation.md, committed before the first
run:
- the competence gate, per seed: ID success >= COMPETENCE; an arm with fewer than COMPETENT_SHARE of
  its seeds competent is "not decidable: below competence" in the gated verdict;
- an arm generalises better than another on a held-out kind if, over >= MIN_SEEDS seeds a side
  (MORE_SEEDS where the interval straddles 0), its mean held-out success is >= GAIN higher with the
  95% Welch interval of the difference above 0, and its mean ID success at most ID_KEPT lower; on
  the competent seeds and on all; the paired difference over the seeds both ran is shown beside it
  (the arms of one seed share its data and its pretrained backbone);
- vision-only, the floor: at chance on ambiguous data if its mean ID success's 95% interval lies
  below 1 / n_tasks + FLOOR_BAND.
Each finished run writes its measures to docs/results/generalisation/<arm>_rho<r>_s<seed>.json (rho
1: the ambiguous regime); a run whose file is there is skipped, so the study resumes where it
stopped.
"""
import argparse
import json
import math
import os
import sys

import numpy as np
import torch

import pretrain
import train
from machinery import flags, folders, pool, report, study
from runconfig import RunConfig

HELD_OUT = dict(paraphrase=0, palette=4, held_out_colour="red")  # what post-training never shows
# twice the default steps: at 1500 the pilot's baseline (seed 100, not a study seed) was below
# competence
BUDGET = dict(steps=3000, cmi_scenes=0, guidance=False, pretrain=True)  # and RunConfig's defaults
RHOS = (1.0, 0.3)  # the ambiguous regime first (only the words tell the task), then graded rho 0.3
# MIN_SEEDS; where a verdict's interval straddles 0, seeds 8-15 follow
FIRST_SEEDS = tuple(range(8))
ARMS = {                                          # the run order within a seed
    "baseline": dict(mode="baseline"),            # QwenGR00T: the head reads [v, l]
    "langforce": dict(mode="langforce"),          # the paper's settings
    "queries": dict(mode="queries"),              # "+ Action Query": no dual branch
    "aux_lm": dict(mode="baseline", aux_lm=0.1),  # baseline + auxiliary p(l | v) loss
    "beta0": dict(mode="langforce", beta=0.0),    # the dual branch, no LLR
    "lam0": dict(mode="langforce", lam=0.0),      # no prior FM term
    "langforce_gate": dict(mode="langforce",      # the public code's gate, as released
                           shortcut_gate=True),
    "vision_only": dict(mode="vision_only"),      # the floor
}
KINDS = {"phrasing": "held_out_phrasing_success", "colour": "held_out_colour_success"}
# (arm, against): each arm against the baseline; LangForce against what the paper says it adds to
COMPARISONS = ([(arm, "baseline") for arm in ARMS if arm not in ("baseline", "vision_only")]
               + [("langforce", "queries"), ("langforce", "beta0"), ("langforce", "aux_lm")])
CLAIMS = {  # the paper's claims, each a comparison read on both held-out kinds
    "G1": ("langforce", "baseline",
           "LangForce generalises better than the baseline (OOD, the held-out red block)"),
    "G2": ("langforce", "queries",
           "the dual branch and the LLR add to the queries (\"+ Action Query\" 57.5 < 63.5)"),
    "G3": ("langforce", "aux_lm",
           "language kept by an auxiliary p(l | v) loss is not enough (56.9 < 66.5)"),
    "G4": ("langforce", "beta0", "the LLR adds to the dual branch"),
}
COMPETENCE, COMPETENT_SHARE = 0.8, 2 / 3
MIN_SEEDS, MORE_SEEDS = 8, 16
GAIN, ID_KEPT = 0.15, 0.05
FLOOR_BAND = 0.15
STUDY_DIR, REPORT = "docs/results/generalisation", "docs/results/generalisation.md"
MEASURES = ("id_success", "held_out_phrasing_success", "phrase1_success", "phrase2_success",
            "held_out_colour_success", "held_out_colour_seen_block", "choice_train_words",
            "choice_phrase1_words", "choice_phrase2_words", "choice_held_out_colour_words",
            "nll_post_token", "lm_nll_token", "lm_nll_token_seen_phrasing",
            "lm_nll_token_held_out_phrasing", "lm_nll_token_held_out_colour", "grounding_mse",
            "grounding_mse_held_out_phrasing", "grounding_mse_held_out_colour")


# -----------------------------------------------------------------------------
# the runs and their files

def rho_dict(rho: float) -> dict:
    return dict(regime="ambiguous", rho=0.0) if rho == 1.0 else dict(regime="graded", rho=rho)


def run_config(arm: str, rho: float, seed: int) -> RunConfig:
    if arm not in ARMS:
        raise ValueError(f"arm {arm!r} is not an arm of this study; one of {', '.join(ARMS)}")
    return RunConfig(seed=seed, pretrain_seed=seed, **HELD_OUT, **BUDGET, **rho_dict(rho),
                     **ARMS[arm])


def result_path(arm: str, rho: float, seed: int, results: str = STUDY_DIR) -> str:
    return os.path.join(results, f"{arm}_rho{rho:g}_s{seed}.json")


def plan(arms=None, rhos=None, seeds=None) -> list[tuple[str, float, int]]:
    """(arm, rho, seed) of every run asked for, in the pre-registered order: by rho, then by seed,
    every arm of a seed together, so that a study stopped anywhere has the same seeds in every arm
    but the last."""
    return [(arm, rho, seed) for rho in (RHOS if rhos is None else rhos)
            for seed in (FIRST_SEEDS if seeds is None else seeds) for arm in (arms or ARMS)]


def pending(runs, results: str = STUDY_DIR) -> list[tuple[str, float, int]]:
    return study.pending(runs, lambda *run: result_path(*run, results), run_config)


def _pretrain_job(seed: int) -> str:
    torch.set_num_threads(1)
    return pretrain.pretrain_backbone(run_config("baseline", RHOS[0], seed))


def _study_job(job) -> str:
    """One run in its own folder (train.run_one, resumable), then its result file (and its
    commit)."""
    arm, rho, seed, runs_dir, results, commit = job
    torch.set_num_threads(1)
    cfg = run_config(arm, rho, seed)
    run_dir = os.path.join(runs_dir, f"{arm}_rho{rho:g}_s{seed}")
    try:
        metrics = train.run_one((cfg, run_dir, True))
    except FloatingPointError as e:  # reported, no file: the run is not a result
        print(f"  {arm} rho {rho:g} seed {seed} DIVERGED: {e}", flush=True)
        return ""
    seconds_path = os.path.join(run_dir, "seconds.json")
    seconds = json.load(open(seconds_path)) if os.path.exists(seconds_path) else None
    path = result_path(arm, rho, seed, results)
    folders.save_json(study.result_record(arm, rho, seed, metrics, seconds), path)
    if commit:
        m = metrics
        study.commit_file(path, f"generalisation: {arm} rho {rho:g} seed {seed}: "
                                f"ID {m['id_success']:.2f}, "
                                f"held-out phrasing {m['held_out_phrasing_success']:.2f}, colour "
                                f"{m['held_out_colour_success']:.2f} (python generalisation.py, "
                                f"{sum((seconds or {}).values()):.0f} s)")
    return path


def run_study(runs, workers: int = 2, runs_dir: str = "runs/generalisation",
              results: str = STUDY_DIR, commit: bool = False) -> list[str]:
    """Every run of `runs` without its result file: first each seed's backbone, then the runs, in
    parallel one-thread processes; the files written."""
    todo = pending(runs, results)
    print(f"{len(runs) - len(todo)} of {len(runs)} runs already in {results}; {len(todo)} to run "
          f"(each: {study.median_seconds(study.load_results(results), ARMS)})", flush=True)
    if not todo:
        return []
    pool.run_parallel(_pretrain_job, sorted({seed for _, _, seed in todo}), workers)
    jobs = [(arm, rho, seed, runs_dir, results, commit) for arm, rho, seed in todo]
    return [p for p in pool.run_parallel(_study_job, jobs, workers) if p]


# -----------------------------------------------------------------------------
# the pre-registered verdicts

def arm_seeds(records: list[dict], arm: str, rho: float) -> list[dict]:
    """The per-seed measures of `arm` at `rho`, by seed, each with "competent"."""
    rows = [dict({k: r["measures"].get(k, math.nan) for k in MEASURES}, seed=r["seed"])
            for r in records if r["arm"] == arm and r["rho"] == rho]
    return sorted([dict(m, competent=bool(m["id_success"] >= COMPETENCE)) for m in rows],
                  key=lambda m: m["seed"])


def below_competence(rows: list[dict]) -> bool:
    return sum(r["competent"] for r in rows) < COMPETENT_SHARE * len(rows)


def values(rows: list[dict], key: str) -> list[float]:
    return [float(r[key]) for r in rows]


def compare(a: list[dict], b: list[dict], key: str, gate: bool) -> tuple[str, str]:
    """Arm a against arm b on the held-out success `key`: (verdict, the numbers, with the paired
    difference over the seeds both ran beside the Welch interval)."""
    if gate and (below_competence(a) or below_competence(b)):
        counts = "; ".join(f"{name} {sum(r['competent'] for r in rows)}/{len(rows)} seeds competent"
                           for name, rows in (("the arm", a), ("the other", b))
                           if below_competence(rows))
        return "not decidable: below competence", counts
    fa, fb = ([r for r in rows if r["competent"]] if gate else rows for rows in (a, b))
    id_drop = (float(np.mean(values(fb, "id_success")) - np.mean(values(fa, "id_success")))
               if fa and fb else 0.0)
    verdict, detail = study.better(values(fa, key), values(fb, key), GAIN, MIN_SEEDS, MORE_SEEDS,
                                   id_drop, ID_KEPT)
    both = sorted({r["seed"] for r in fa} & {r["seed"] for r in fb})
    if len(both) >= 2:
        by = lambda rows: [float(r[key]) for r in sorted(rows, key=lambda r: r["seed"])
                           if r["seed"] in both]
        d, lo, hi = report.paired(by(fa), by(fb))
        detail += f"; paired over {len(both)} seeds {d:+.3f} [{lo:+.3f}, {hi:+.3f}]"
    return verdict, detail


def verdicts(records: list[dict]) -> list[dict]:
    """Every comparison, on each held-out kind, gated and on all seeds, at every rho measured."""
    out = []
    for rho in sorted({r["rho"] for r in records}, reverse=True):
        for arm, other in COMPARISONS:
            a, b = arm_seeds(records, arm, rho), arm_seeds(records, other, rho)
            if a and b:
                out.append(dict(rho=rho, arm=arm, other=other,
                                **{f"{kind}_{tag}": compare(a, b, key, gate)
                                   for kind, key in KINDS.items()
                                   for tag, gate in (("competent", True), ("all", False))}))
    return out


def floor(records: list[dict], rho: float = 1.0) -> tuple[str, str]:
    """Vision-only on ambiguous data: at chance (1 / n_tasks) if its ID success's interval lies
    below chance + FLOOR_BAND."""
    rows = arm_seeds(records, "vision_only", rho)
    if len(rows) < 2:
        return "not run", ""
    chance = 1 / RunConfig().n_tasks
    mean, ci = report.mean_ci(values(rows, "id_success"))
    verdict = "reproduced" if mean + ci < chance + FLOOR_BAND else "not reproduced"
    return verdict, f"ID success {mean:.3f} ± {ci:.3f} over {len(rows)} seeds, chance {chance:.2f}"


# -----------------------------------------------------------------------------
# the report: docs/results/generalisation.md

def fmt(rows: list[dict], key: str, digits: int = 2) -> str:
    v = [x for x in values(rows, key) if not math.isnan(x)]
    if not v:
        return "–"
    mean, ci = report.mean_ci(v)
    return report.num(mean, digits) + ("" if math.isnan(ci) else f" ± {report.num(ci, digits)}")


def markdown(records: list[dict]) -> str:
    rhos = sorted({r["rho"] for r in records}, reverse=True)
    cols = ("id_success", "held_out_phrasing_success", "held_out_colour_success",
            "held_out_colour_seen_block", "choice_phrase1_words", "choice_phrase2_words",
            "choice_held_out_colour_words")
    kept = ("lm_nll_token_seen_phrasing", "lm_nll_token_held_out_phrasing",
            "lm_nll_token_held_out_colour", "grounding_mse_held_out_phrasing",
            "grounding_mse_held_out_colour")
    lines = ["# What the VLM knew and post-training never showed: the generalisation study", "",
             f"{len(records)} runs in `{STUDY_DIR}/`; held out {HELD_OUT}, budget {BUDGET}; rules: "
             "[preregistration_generalisation.md](preregistration_generalisation.md). Generated by "
             "`python generalisation.py --report`. rho 1 is the ambiguous regime.", "",
             "## Arms: means ± 95% t-interval over seeds", "",
             "| rho | arm | seeds | competent | " + " | ".join(cols) + " |",
             "|" + "---|" * (4 + len(cols))]
    for rho in rhos:
        for arm in ARMS:
            rows = arm_seeds(records, arm, rho)
            if rows:
                lines.append(f"| {rho:g} | {arm} | {len(rows)} | "
                             f"{sum(r['competent'] for r in rows)} | "
                             + " | ".join(fmt(rows, c) for c in cols) + " |")
    lines += ["", "## Verdicts (the arm against the other, at the same rho)", "",
              "| rho | arm | against | phrasing, competent | phrasing, all | colour, competent | "
              "colour, all |",
              "|---|---|---|---|---|---|---|"]
    for v in verdicts(records):
        cell = lambda k: f"**{v[k][0]}**: {v[k][1]}"  # noqa: E731
        lines.append(f"| {v['rho']:g} | {v['arm']} | {v['other']} | {cell('phrasing_competent')} | "
                     f"{cell('phrasing_all')} | {cell('colour_competent')} | "
                     f"{cell('colour_all')} |")
    lines += ["", "## The paper's claims", "",
              "| claim | statement | rho | verdicts (phrasing; colour), competent "
              "seeds / all seeds |", "|---|---|---|---|"]
    for cid, (arm, other, text) in CLAIMS.items():
        for v in (v for v in verdicts(records) if (v["arm"], v["other"]) == (arm, other)):
            lines.append(f"| {cid} | {text} | {v['rho']:g} | " + "; ".join(
                f"{kind}: **{v[kind + '_competent'][0]}** / **{v[kind + '_all'][0]}**"
                for kind in KINDS) + " |")
    verdict, detail = floor(records)
    lines += [f"| C2 | vision-only falls to chance on ambiguous data | 1 | **{verdict}** "
              f"{detail} |", "",
              "## The mechanism: held-out success against the language kept, every run a point", "",
              "Pearson r over every trained run of an arm that reads language (all but "
              "vision-only), per rho: held-out success against the backbone's NLL of the held-out "
              "words and its grounding error after post-training (evaluate.kept_measures on the "
              "pretraining's world).", ""]
    for rho in rhos:
        rows = [r for arm in ARMS if arm != "vision_only" for r in arm_seeds(records, arm, rho)]
        for kind, key, nll, mse in (("phrasing", KINDS["phrasing"], kept[1], kept[3]),
                                    ("colour", KINDS["colour"], kept[2], kept[4])):
            pts = [r for r in rows if not any(math.isnan(r[k]) for k in (key, nll, mse))]
            if len(pts) >= 3:
                r_nll = np.corrcoef(values(pts, key), values(pts, nll))[0, 1]
                r_mse = np.corrcoef(values(pts, key), values(pts, mse))[0, 1]
                lines.append(f"- rho {rho:g}, {kind}: r(success, {nll}) = {r_nll:+.2f}, "
                             f"r(success, {mse}) = {r_mse:+.2f} ({len(pts)} runs)")
    lines += ["", "## What the backbone keeps, per arm", "",
              "| rho | arm | " + " | ".join(kept) + " |", "|" + "---|" * (2 + len(kept))]
    for rho in rhos:
        for arm in ARMS:
            rows = arm_seeds(records, arm, rho)
            if rows:
                lines.append(f"| {rho:g} | {arm} | "
                             + " | ".join(fmt(rows, c, 3) for c in kept) + " |")
    lines += ["", "## Per seed", "", "| rho | arm | seed | " + " | ".join(cols + kept) + " |",
              "|" + "---|" * (3 + len(cols + kept))]
    for rho in rhos:
        for arm in ARMS:
            for r in arm_seeds(records, arm, rho):
                lines.append(f"| {rho:g} | {arm} | {r['seed']} | " + " | ".join(
                    "–" if math.isnan(r[c]) else report.num(r[c], 3 if c in kept else 2)
                    for c in cols + kept) + " |")
    return "\n".join(lines) + "\n"


def write_report(results: str = STUDY_DIR, out: str = REPORT) -> str:
    text = markdown(study.load_results(results))
    folders.atomic_write(out, lambda p: open(p, "w").write(text))
    return text


# -----------------------------------------------------------------------------
# command line

def main(argv=None):
    p = argparse.ArgumentParser(prog="generalisation.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--arms", default=None,
                   help=f"comma-separated arms of {', '.join(ARMS)} (default: all)")
    p.add_argument("--rho", default=None,
                   help=f"comma-separated values of rho, 1 the ambiguous regime (default "
                        f"{', '.join(map(str, RHOS))})")
    p.add_argument("--seeds", default=None,
                   help=f"seeds, e.g. 0-7 or 0,2 (default {FIRST_SEEDS[0]}-{FIRST_SEEDS[-1]})")
    p.add_argument("--report", action="store_true",
                   help=f"only write {REPORT} from the result files")
    study.add_run_flags(p)
    args = p.parse_args(argv)
    flags.check_workers(p, args.workers)
    try:
        runs, todo = study.runs_asked(args, run_config, plan, pending, RHOS[0])
    except ValueError as e:
        p.error(str(e))
    torch.set_num_threads(1)
    if args.dry_run:
        for run in runs:
            print(f"{'to run' if run in todo else 'done  '} {result_path(*run)}")
        return
    if not args.report:
        run_study(runs, workers=args.workers, commit=args.commit)
    print(write_report())


if __name__ == "__main__":
    sys.exit(main())
