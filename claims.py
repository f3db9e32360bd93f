"""claims.py: the claims study, and the calibration of the cue against the words that comes before it.

    python claims.py                 every claim of the paper, with a verdict (calibrates first if needed)
    python claims.py --calibrate     the cue against the words only (docs/notes.md section 6)

For every claim of the paper: the toy's number (mean and 95% interval over seeds), the paper's figure, and a
verdict by a rule that is written here, before any run. The rules compare paired per-seed differences
(same seed, same data, same evaluation scenes and noise) through their 95% t-interval [lo, hi]:

    "A > B"   reproduced if lo > 0; not reproduced if the mean difference is <= 0; else inconclusive.
    "A ~ B"   reproduced if [lo, hi] lies inside +-EQUIV; not reproduced if it lies outside; else inconclusive.

The competence gate, applied before any rule: a comparison between policies that cannot do the task says
nothing about which signal they act on. So a claim is decided only where every arm it compares reaches a
mean closed-loop in-distribution success of at least COMPETENCE on the data it was trained on (C2's
vision-only arm is the exception the claim is about: it is gated on goal-driven data, where the scene
tells it the task); elsewhere the verdict is "not decidable: below competence", naming the arms and their
success. C4's cells are gated one by one.

Measures. The verdicts use the open-loop task choice of evaluate.task_choice: which task's expert chunk the
policy's first sampled chunk is nearer to, pairwise (chance 1/2); the closed-loop numbers are reported
beside them, and the competence gate above decides whether a verdict is drawn at all (the README gives
the steps a competent policy needs). The "words score" is the mean of the task-choice accuracy with no
cue (ood_nocue) and the rate of choosing the instructed task when block and goal both contradict the cue
(cf_both).

The grid: the ambiguous fraction rho in RHOS x pretraining {off, on} x {baseline, langforce} x SEEDS, plus
vision-only on goal-driven and ambiguous data, plus the ablations (beta = 0, lambda = 0, K) at one cell.
The budgets (steps, demos, episodes) are fixed in GRID_BUDGET and STUDY_MINUTES caps the wall time; they
were set from the timing of one run, not from any result, and at GRID_BUDGET's steps the policies are
below the competence gate (README, "The claims study"), so a study at these budgets decides nothing. A
study that decides needs 4000 steps a run and the five values of rho of docs/notes.md section 6: by the
README's timing about 4 hours on 2 cores for the rho sweep, 5.5 for the whole study.
"""

import argparse
import dataclasses
import json
import math
import os
import sys
import time

import numpy as np
import torch

import evaluate
from machinery import report
from machinery import folders
import train
from langforce import LangForceConfig
from train import RunConfig

RHOS = (0.0, 0.1, 0.3)  # NOTE: docs/notes.md section 6 sweeps 0, 0.05, 0.1, 0.2, 0.3; three fit STUDY_MINUTES at
                        # GRID_BUDGET (a deciding study needs all five at 4000 steps: README, "The claims study")
SEEDS = (0, 1, 2)
ABLATION_CELL = dict(rho=0.1, pretrain=True)
EQUIV = 0.15            # "about equal" band for success rates
COMPETENCE = 0.8        # the gate: mean closed-loop ID success every compared arm must reach
GRID_BUDGET = dict(steps=1000, eval_episodes=40, cmi_scenes=0, guidance=False)  # and RunConfig.n_demos
STUDY_MINUTES = 45      # no run is waited for past this; claims without their runs are reported "not run"
CALIBRATION_STRENGTHS = (0.25, 0.5, 1.0)
CALIBRATION_THRESHOLD = 0.7   # open-loop pairwise task-choice accuracy that counts as "solved" (chance 0.5)


# -----------------------------------------------------------------------------
# rules

def paired(a: list[float], b: list[float]) -> tuple[float, float, float]:
    """Mean and 95% interval of the per-seed differences a - b (NaN unless both have the same seeds)."""
    if len(a) != len(b) or not a:
        return float("nan"), float("nan"), float("nan")
    d = np.asarray(a, float) - np.asarray(b, float)
    mean, ci = report.mean_ci(d)
    ci = 0.0 if math.isnan(ci) else ci
    return mean, mean - ci, mean + ci


def greater(a, b) -> tuple[str, str]:
    mean, lo, hi = paired(a, b)
    verdict = "reproduced" if lo > 0 else "not reproduced" if mean <= 0 else "inconclusive"
    return verdict, f"diff {mean:+.3f} [{lo:+.3f}, {hi:+.3f}]"


def about_equal(a, b, band=EQUIV) -> tuple[str, str]:
    mean, lo, hi = paired(a, b)
    verdict = "reproduced" if -band <= lo and hi <= band else \
        "not reproduced" if lo > band or hi < -band else "inconclusive"
    return verdict, f"diff {mean:+.3f} [{lo:+.3f}, {hi:+.3f}] (band ±{band})"


def both(*verdicts) -> str:
    vs = [v for v, _ in verdicts]
    return "reproduced" if all(v == "reproduced" for v in vs) else \
        "not reproduced" if any(v == "not reproduced" for v in vs) else "inconclusive"


# -----------------------------------------------------------------------------
# the grid

def grid(cue_strength: float) -> list[RunConfig]:
    """Every run of the study, most informative first, so that a deadline cuts the least."""
    base = RunConfig(cue_strength=cue_strength, **GRID_BUDGET)
    runs = lambda **kw: [dataclasses.replace(base, seed=s, **kw) for s in SEEDS]
    graded = lambda rho: dict(regime="deterministic" if rho == 0 else "graded", rho=rho)
    cfgs = []
    for regime in ("deterministic", "ambiguous"):          # C1, C2, C3
        cfgs += runs(mode="baseline", regime=regime) + runs(mode="vision_only", regime=regime)
    cell = dict(mode="langforce", regime="graded", **ABLATION_CELL)  # C4-C8 at one cell, with its ablations
    cfgs += runs(mode="baseline", regime="graded", **ABLATION_CELL) + runs(**cell)
    for change in (dict(beta=0.0), dict(lam=0.0), dict(n_queries=2), dict(n_queries=32)):
        cfgs += runs(**cell, **change)
    for rho in RHOS:                                       # C4 over rho, C9 at rho = 0
        for pretrain in (False, True):
            cfgs += [c for mode in ("baseline", "langforce")
                     for c in runs(mode=mode, pretrain=pretrain, **graded(rho)) if c not in cfgs]
    return cfgs


def select(results, **want) -> list[dict]:
    """Results whose config matches `want`, sorted by seed (so lists pair up by seed)."""
    defaults = {k: getattr(LangForceConfig, k) for k in ("lam", "beta", "n_queries")}
    keep = [r for r in results if all(r["config"].get(k) == v for k, v in {**defaults, **want}.items())]
    return sorted(keep, key=lambda r: r["config"]["seed"])


def values(results, metric, **want) -> list[float]:
    return [r[metric] for r in select(results, **want)]


def judge(results: list[dict]) -> list[dict]:
    """Apply the rules. Every claim: id, statement, the paper's figure, the toy's numbers, verdict."""
    det = dict(regime="deterministic", rho=0.0, pretrain=False)
    amb = dict(regime="ambiguous", rho=0.0, pretrain=False)
    pre = dict(regime="graded", **ABLATION_CELL)
    fmt = lambda xs: " ± ".join(map(report.num, report.mean_ci(xs)))
    out = []

    def get(metric, mode, **want):
        return values(results, metric, mode=mode, **want)

    def claim(cid, text, paper, toy, verdict, detail, needs=(), arms=()):
        """arms: (label, mode, selector) of every policy the claim compares, for the competence gate."""
        if any(len(x) == 0 for x in needs):
            verdict, toy = "not run", "the study's deadline came before its runs"
        elif (low := below_competence(arms)):
            verdict = f"not decidable: below competence ({low})"
        out.append(dict(id=cid, claim=text, paper=paper, toy=toy, verdict=verdict, rule=detail))

    def below_competence(arms) -> str:
        """'' if every arm's mean ID success reaches COMPETENCE, else the arms that do not, with theirs."""
        low = [(label, np.mean(s)) for label, mode, want in arms
               if (s := [r["id_success"] for r in select(results, mode=mode, **want)])
               and np.mean(s) < COMPETENCE]
        return ", ".join(f"{label} {m:.2f} < {COMPETENCE}" for label, m in low)

    v, b = get("choice_train_words", "vision_only", **det), get("choice_train_words", "baseline", **det)
    fv, fb = get("fm_post_final", "vision_only", **det), get("fm_post_final", "baseline", **det)
    sv, sb = get("id_success", "vision_only", **det), get("id_success", "baseline", **det)
    verdict, detail = about_equal(v, b)
    claim("C1", "vision-only ~ baseline on goal-driven data", "RoboCasa 44.6 vs 47.8; action loss 0.13 vs 0.08",
          f"task choice {fmt(v)} vs {fmt(b)}; final FM loss {fmt(fv)} vs {fmt(fb)}; success {fmt(sv)} vs {fmt(sb)}",
          verdict, "task choice: " + detail, needs=(v, b),
          arms=(("vision-only", "vision_only", det), ("baseline", "baseline", det)))

    v, b = get("choice_train_words", "vision_only", **amb), get("choice_train_words", "baseline", **amb)
    sv, sb = get("id_success", "vision_only", **amb), get("id_success", "baseline", **amb)
    g = greater(b, v)
    at_chance = ("reproduced" if v and report.mean_ci(v)[0] <= 0.5 + 0.1 else "not reproduced", "")
    claim("C2", "vision-only falls to chance on ambiguous data, the baseline succeeds", "LIBERO-Goal 9.8 vs 97.4",
          f"task choice {fmt(v)} vs {fmt(b)} (chance 0.5); success {fmt(sv)} vs {fmt(sb)}", both(g, at_chance),
          "baseline > vision-only: " + g[1] + "; vision-only <= chance + 0.1", needs=(v, b),
          arms=(("baseline (ambiguous)", "baseline", amb), ("vision-only (goal-driven)", "vision_only", det)))

    scene, words = get("choice_cf_both_scene", "baseline", **det), get("choice_cf_both_words", "baseline", **det)
    ood, idd = get("choice_ood_nocue_words", "baseline", **det), get("choice_train_words", "baseline", **det)
    g1, g2 = greater(scene, words), greater(idd, ood)
    claim("C3", "goal-driven baseline follows the scene on counterfactuals and fails without the cue", "Sec. 2, Exp. 1-3",
          f"CF: scene {fmt(scene)} vs words {fmt(words)}; task choice ID {fmt(idd)} vs no cue {fmt(ood)}; success "
          f"ID {fmt(get('id_success', 'baseline', **det))} vs no cue {fmt(get('ood_nocue_success', 'baseline', **det))}",
          both(g1, g2), f"scene > words: {g1[1]}; ID > no cue: {g2[1]}", needs=(scene, words),
          arms=(("baseline", "baseline", det),))

    cells, band = [], []
    for pretrain in (False, True):
        for rho in RHOS:
            want = dict(regime="deterministic" if rho == 0 else "graded", rho=rho, pretrain=pretrain)
            lw, bw = get("words_score", "langforce", **want), get("words_score", "baseline", **want)
            li, bi = get("choice_train_words", "langforce", **want), get("choice_train_words", "baseline", **want)
            if not lw or not bw:
                continue
            g = greater(lw, bw)
            kept = paired(li, bi)[1] >= -0.1  # in-distribution task choice kept: lo(langforce - baseline) >= -0.1
            in_band = 0.6 < np.mean(bw) < 0.9
            verdict = g[0] if kept or g[0] != "reproduced" else "not reproduced"
            if (low := below_competence((("langforce", "langforce", want), ("baseline", "baseline", want)))):
                verdict, in_band = f"not decidable: below competence ({low})", False
            cells.append(dict(pretrain=pretrain, rho=rho, langforce=fmt(lw), baseline=fmt(bw), verdict=verdict,
                              in_band=bool(in_band), kept=bool(kept), rule=g[1]))
            if in_band:
                band.append(verdict)
    n_rep = sum(v == "reproduced" for v in band)
    verdict = "not reproduced" if not n_rep else "reproduced" if n_rep * 2 >= len(band) else "inconclusive"
    claim("C4", "LangForce follows the words more than the baseline (OOD, counterfactual), ID kept",
          "SimplerEnv +11.3", "; ".join(f"{'pre' if c['pretrain'] else 'scratch'} rho {c['rho']}: {c['langforce']} vs "
                                        f"{c['baseline']} ({c['verdict']}{'' if c['in_band'] else ', out of band'})"
                                        for c in cells), verdict,
          f"words score per cell (langforce vs baseline); reproduced in {n_rep} of the {len(band)} cells where the "
          f"baseline is in the band (0.6, 0.9) between the floor (chance 0.5) and the ceiling", needs=(cells,))

    ln, bn = get("nll_post_token", "langforce", **pre), get("nll_post_token", "baseline", **pre)
    verdict, detail = greater(ln, bn)
    claim("C5", "LangForce keeps the instruction less predictable from vision", "NLL 9.47 vs 8.51 nats/token",
          f"NLL(l|v) {fmt(ln)} vs {fmt(bn)} nats/token (pretrained, rho {ABLATION_CELL['rho']})", verdict, detail,
          needs=(ln, bn), arms=(("langforce", "langforce", pre), ("baseline", "baseline", pre)))

    bw = get("words_score", "baseline", **pre)
    b0 = [r["words_score"] for r in select(results, mode="langforce", beta=0.0, **pre)]
    l0 = [r["words_score"] for r in select(results, mode="langforce", lam=0.0, **pre)]
    g1, g2 = greater(b0, bw), greater(l0, bw)
    claim("C6", "the dual branch alone (beta = 0) and the LLR alone (lambda = 0) each help", "61.3 and 63.3 vs 55.2",
          f"words score: beta=0 {fmt(b0)}, lambda=0 {fmt(l0)} vs baseline {fmt(bw)}", both(g1, g2),
          f"beta=0: {g1[1]}; lambda=0: {g2[1]}", needs=(b0, l0, bw),
          arms=(("beta=0", "langforce", dict(pre, beta=0.0)), ("lambda=0", "langforce", dict(pre, lam=0.0)),
                ("baseline", "baseline", pre)))

    ks = {k: [r["words_score"] for r in select(results, mode="langforce", n_queries=k, **pre)] for k in (2, 8, 32)}
    g = greater(ks[8], ks[2])
    flat = bool(ks[32] and ks[8] and paired(ks[32], ks[8])[0] <= 0.05)
    claim("C7", "more queries help up to a point", "K 16: 49.7 ... 64: 57.5, 128: 57.5",
          "words score " + ", ".join(f"K={k} {fmt(v)}" for k, v in ks.items()),
          both(g, ("reproduced" if flat else "not reproduced", "")), g[1] + f" (K=8 > K=2); K=32 - K=8 <= 0.05: {flat}",
          needs=tuple(ks.values()), arms=tuple((f"K={k}", "langforce", dict(pre, n_queries=k)) for k in ks))

    lc, bc = get("caption_nll", "langforce", **pre), get("caption_nll", "baseline", **pre)
    verdict, detail = greater(bc, lc)
    claim("C8", "with pretraining, LangForce keeps the captioning ability better", "text ability preserved",
          f"held-out caption NLL {fmt(lc)} vs baseline {fmt(bc)} nats/token", verdict, detail + " (baseline - langforce)",
          needs=(lc, bc), arms=(("langforce", "langforce", pre), ("baseline", "baseline", pre)))

    parts, zeros = [], []
    for pretrain in (False, True):
        zero = dict(regime="deterministic", rho=0.0, pretrain=pretrain)
        zeros += [get("words_score", "langforce", **zero), get("words_score", "baseline", **zero)]
        mean, lo, hi = paired(*zeros[-2:])
        parts.append(("reproduced" if hi < 0.1 else "not reproduced" if lo > 0 else "inconclusive",
                      f"{'pre' if pretrain else 'scratch'}: diff {mean:+.3f} [{lo:+.3f}, {hi:+.3f}]"))
    claim("C9", "with rho = 0 there is no headroom: no gain", "(theory, docs/notes.md section 4)",
          "; ".join(p[1] for p in parts), both(*parts), "reproduced if the gain's upper bound < 0.1 in both arms",
          needs=zeros, arms=tuple((f"{m} {'pre' if p else 'scratch'}", m, dict(regime="deterministic", rho=0.0, pretrain=p))
                                  for p in (False, True) for m in ("langforce", "baseline")))
    return out


def claims_markdown(claims: list[dict], wall: float, n_runs: int) -> str:
    lines = ["| claim | statement | paper | toy (mean ± 95% CI over seeds) | verdict |", "|---|---|---|---|---|"]
    lines += [f"| {c['id']} | {c['claim']} | {c['paper']} | {c['toy']} | **{c['verdict']}** |" for c in claims]
    rules = "\n".join(f"- {c['id']}: {c['rule']}" for c in claims)
    return (f"# Claims study\n\n{n_runs} runs, {len(SEEDS)} seeds, budgets {GRID_BUDGET}; wall time {wall / 60:.1f} min "
            f"on 2 cores.\n\n" + "\n".join(lines) + f"\n\nRules applied (paired differences over seeds):\n{rules}\n")


# -----------------------------------------------------------------------------
# calibration of the cue against the words

def steps_to_solve(cfg: RunConfig, out_dir: str, every: int) -> tuple[int | None, list]:
    """Train in slices of `every` steps, measuring the in-distribution task choice after each; the first
    step at which it reaches the threshold (None if never)."""
    curve = []
    for stop in range(every, cfg.steps + 1, every):
        policy = train.train_policy(cfg, out_dir, resume=True, stop_after=stop)
        curve.append((stop, evaluate.task_choice(evaluate.policy_fn(policy, seed=2), cfg, "train")["choice_train_words"]))
        if curve[-1][1] >= CALIBRATION_THRESHOLD:
            return stop, curve
    return None, curve


def _calibration_job(job):
    torch.set_num_threads(1)
    cfg, out_dir, every = job
    return steps_to_solve(cfg, out_dir, every)


def calibrate(out: str = "runs/calibration", steps: int = GRID_BUDGET["steps"], n_demos: int = RunConfig.n_demos,
              workers: int = 2) -> dict:
    """Steps a vision-only policy needs to solve goal-driven data by reading the cue, per cue strength,
    against the steps the baseline needs when the cue is removed and only the words tell the task."""
    import multiprocessing as mp
    base = RunConfig(regime="deterministic", steps=steps, n_demos=n_demos, eval_episodes=40, cmi_scenes=0)
    every = max(50, steps // 6)
    jobs = [(dataclasses.replace(base, mode="vision_only", cue_strength=s), f"{out}/cue_{s:g}", every)
            for s in CALIBRATION_STRENGTHS]
    jobs.append((dataclasses.replace(base, mode="baseline", cue_strength=0.0), f"{out}/words_only", every))
    t0 = time.time()
    with mp.get_context("spawn").Pool(workers) as processes:
        res = processes.map(_calibration_job, jobs)
    words_steps = res[-1][0]
    rows = {f"{s:g}": dict(steps=r[0], curve=r[1]) for s, r in zip(CALIBRATION_STRENGTHS, res[:-1])}
    cap = base.steps * 2
    dist = {s: abs((r["steps"] or cap) - (words_steps or cap)) for s, r in rows.items()}
    chosen = float(min(dist, key=lambda s: (dist[s], -float(s))))
    result = dict(threshold=CALIBRATION_THRESHOLD, vision_only_by_strength=rows,
                  words_only=dict(steps=words_steps, curve=res[-1][1]), chosen_cue_strength=chosen,
                  wall_s=time.time() - t0)
    folders.save_json(result, f"{out}/calibration.json")
    print(json.dumps(result, indent=1))
    return result


# -----------------------------------------------------------------------------
# the study

def study(out: str = "runs/claims", workers: int = 2) -> list[dict]:
    t0 = time.time()
    cal_path = "runs/calibration/calibration.json"
    if not os.path.exists(cal_path):  # the cue is calibrated against the words before the study
        calibrate(workers=workers)
    cue = json.load(open(cal_path))["chosen_cue_strength"]
    cfgs = grid(cue)
    results = [r for r in train.run_all(cfgs, out, resume=True, workers=workers, deadline=t0 + STUDY_MINUTES * 60)
               if r is not None]  # None: a run that diverged (train.run_guarded reported it)
    claims = judge(results)
    wall = time.time() - t0
    # the paper's pilot figure (vision-only vs full on goal-driven data) and the method comparison
    for name, want in (("pilot_goal_driven", dict(regime="deterministic", rho=0.0, pretrain=False)),
                       ("pilot_ambiguous", dict(regime="ambiguous", rho=0.0, pretrain=False)),
                       ("langforce_vs_baseline_pretrained_rho0.1", dict(regime="graded", **ABLATION_CELL))):
        rs = [r for m in ("baseline", "vision_only", "langforce") for r in select(results, mode=m, **want)]
        os.makedirs(f"{out}/{name}", exist_ok=True)
        report.plot_results(rs, f"{out}/{name}")
    folders.save_json(dict(claims=claims, cue_strength=cue, budget=GRID_BUDGET, wall_s=wall,
                         runs=[{k: v for k, v in r.items() if k != "log"} for r in results]), f"{out}/claims.json")
    text = claims_markdown(claims, wall, len(results))
    folders.atomic_write(f"{out}/claims.md", lambda p: open(p, "w").write(text))
    print(text)
    return claims


# -----------------------------------------------------------------------------
# command line

def main(argv=None):
    p = argparse.ArgumentParser(prog="claims.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--calibrate", action="store_true", help="only calibrate the cue against the words")
    p.add_argument("--out", default=None, help="output directory (default runs/claims, or runs/calibration)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1),
                   help="parallel one-thread processes, at most the machine's cores (default: 2 where there are 2)")
    args = p.parse_args(argv)
    train.check_workers(p, args.workers)
    torch.set_num_threads(1)
    if args.calibrate:
        calibrate(out=args.out or "runs/calibration", workers=args.workers)
    else:
        study(out=args.out or "runs/claims", workers=args.workers)


if __name__ == "__main__":
    sys.exit(main())
