"""claims.py: the shortcut study on the goal_block world, and the cue calibration before it.

    python claims.py              every run not yet in docs/results/study/, then the report
    python claims.py --arms baseline,langforce --rho 0 --seeds 0-7    a subset (the headline)
    python claims.py --report     docs/results/claims.md from the result files there, no training
    python claims.py --calibrate  the cue against the words (docs/notes.md section 6), on goal_block

The question: over many seeds, how often does the goal-driven baseline take the vision shortcut, and
does LangForce, or a fix beyond the paper, make a competent policy follow the words instead. Which
route a seed takes is decided by chance at this budget (docs/notes.md section 6, "Seeds"), so every
figure is a distribution over seeds. The rules below are those of docs/results/preregistration.md,
committed before the first run:

- the competence gate, per seed: ID success >= COMPETENCE; a seed below it is reported and left out
  of the gated verdict; an arm with fewer than COMPETENT_SHARE of its seeds competent is "not
  decidable: below competence";
- a seed takes the shortcut if ood_nocue_success <= id_success - 0.3 or
  cf_both_words <= id_success / 2;
- a fix passes if, over >= MIN_SEEDS seeds per arm (MORE_SEEDS where the interval straddles 0), its
  mean cf_both words rate is >= GAIN above the baseline's with the 95% Welch interval of the
  difference above 0, and its mean ID success is at most ID_KEPT below the baseline's; shortcut
  fractions are compared the same way; every verdict is computed on the competent seeds and on all
  seeds.

Each finished run writes its metrics, small, to docs/results/study/<arm>_rho<r>_s<seed>.json
(`--commit` commits it at once); a run whose file is there is skipped, so the study resumes where it
stopped. Arms read from another arm's runs ("langforce_w2": the langforce runs acting with
prior-negative guidance w = 2) train nothing. NOTE: mode, budget and backbone of every arm are fixed
in ARMS, BUDGET and WORLD, set before any run.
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
import pretrain
import train
from machinery import flags, folders, pool, report, study, study_report
from machinery.study import commit_file, result_record
from runconfig import RunConfig

# the grounded backbone: whatever pretrain.py gives `pretrain`
WORLD = dict(cue_kind="goal_block", pretrain=True)
# the pre-registered budget: RunConfig's defaults (100 episodes, 1500 steps, the grounded backbone's
# rates)
BUDGET = dict(cmi_scenes=0, guidance=True, guided_full=True)
RHOS = (0.0, 0.1, 0.3)       # graded data, rho 0 first
# MIN_SEEDS; where a verdict's interval straddles 0, seeds 8-15 follow
FIRST_SEEDS = tuple(range(8))
ARMS = {                     # the trained arms, in the run order of the pre-registration
    "baseline": dict(mode="baseline"),
    "langforce": dict(mode="langforce"),                   # paper settings: lam 0.3, beta 0.1
    "beta0": dict(mode="langforce", beta=0.0),             # mechanism: the LLR off
    "lam0": dict(mode="langforce", lam=0.0),               # mechanism: no prior FM
    "llr_qh": dict(mode="langforce",                       # mechanism: LLR spares the blocks
                   llr_reaches="queries_and_head"),
    "cfg_null": dict(mode="baseline", p_null=0.15),        # beyond the paper
    "cf_contrast": dict(mode="langforce", cf_weight=0.1),  # beyond the paper (cf_tau 0.1)
    "vision_only": dict(mode="vision_only"),               # C1's comparison arm
}
SWEEP_ARMS = ("baseline", "langforce")  # at rho > 0 (claim C4), unless --arms says otherwise
# evaluation only
GUIDED = {f"{arm}_w{w}": (arm, w) for arm in ("langforce", "cfg_null") for w in (1, 2, 3)}
FIXES = ("langforce", *[a for a in GUIDED if a.startswith("langforce")], "llr_qh", "cfg_null",
         *[a for a in GUIDED if a.startswith("cfg_null")], "cf_contrast")
COMPETENCE = 0.8             # per seed, ID success
COMPETENT_SHARE = 2 / 3      # of an arm's seeds, for a gated verdict
MIN_SEEDS, MORE_SEEDS = 8, 16
GAIN = 0.15                  # cf_both words rate above the baseline's
ID_KEPT = 0.05               # ID success at most this far below the baseline's
EQUIV = 0.15                 # "about equal" band (C1)
STUDY_DIR = "docs/results/study"
MEASURES = ("id_success", "cf_both_words", "cf_both_scene", "cf_block_words", "cf_block_scene",
            "cf_goal_words", "cf_goal_scene", "ood_nocue_success", "choice_train_words",
            "choice_cf_both_words", "choice_cf_both_scene", "choice_ood_nocue_words",
            "nll_post_token", "lm_nll_token", "grounding_mse")
# the same for every run (one pretrained backbone, one world): what the backbone's measures are read
# against
REFERENCES = ("lm_nll_floor", "pre_lm_nll_token", "grounding_chance", "pre_grounding_mse")
MEASURES += ("cf_both_block_words", "cf_both_goal_words")  # cf_both's mixed outcomes
CALIBRATION_STRENGTHS = (0.25, 0.5, 1.0)
# open-loop pairwise task-choice accuracy that counts as "solved" (chance 0.5)
CALIBRATION_THRESHOLD = 0.7


# -----------------------------------------------------------------------------
# the runs and their files

def rho_dict(rho: float) -> dict:
    return dict(regime="deterministic" if rho == 0 else "graded", rho=rho)


def run_config(arm: str, rho: float, seed: int) -> RunConfig:
    if arm not in ARMS:
        raise ValueError(f"arm {arm!r} is not a trained arm; one of {', '.join(ARMS)}")
    return RunConfig(seed=seed, **WORLD, **BUDGET, **rho_dict(rho), **ARMS[arm])


def result_path(arm: str, rho: float, seed: int, results: str = STUDY_DIR) -> str:
    return os.path.join(results, f"{arm}_rho{rho:g}_s{seed}.json")


def plan(arms=None, rhos=None, seeds=None) -> list[tuple[str, float, int]]:
    """(arm, rho, seed) of every run asked for, in the pre-registered order: rho 0 first, the arms
    in ARMS' order (at rho > 0 SWEEP_ARMS unless `arms` is given), seeds ascending."""
    return [(arm, rho, seed) for rho in (RHOS if rhos is None else rhos)
            for arm in (arms or (ARMS if rho == 0 else SWEEP_ARMS))
            for seed in (FIRST_SEEDS if seeds is None else seeds)]


def pending(runs, results: str = STUDY_DIR) -> list[tuple[str, float, int]]:
    """The runs whose result file is not there yet (study.pending: a file of other settings is
    refused)."""
    return study.pending(runs, lambda *run: result_path(*run, results), run_config)


def _study_job(job) -> str:
    """One run in its own folder (train.run_one, resumable), then its result file (and its
    commit)."""
    arm, rho, seed, runs_dir, results, commit = job
    torch.set_num_threads(1)
    cfg, run_dir = run_config(arm, rho, seed), os.path.join(runs_dir, f"{arm}_rho{rho:g}_s{seed}")
    try:
        metrics = train.run_one((cfg, run_dir, True))
    # reported, no file: the run is not a result (a lower lr may train)
    except FloatingPointError as e:
        print(f"  {arm} rho {rho:g} seed {seed} DIVERGED: {e}", flush=True)
        return ""
    seconds_path = os.path.join(run_dir, "seconds.json")
    seconds = json.load(open(seconds_path)) if os.path.exists(seconds_path) else None
    path = result_path(arm, rho, seed, results)
    folders.save_json(result_record(arm, rho, seed, metrics, seconds), path)
    if commit:
        commit_file(path, f"study: {arm} rho {rho:g} seed {seed}: ID {metrics['id_success']:.2f}, "
                          f"cf_both words {metrics['cf_both_words']:.2f}, "
                          f"no cue {metrics['ood_nocue_success']:.2f} "
                          f"(python claims.py, {sum((seconds or {}).values()):.0f} s)")
    return path


def run_study(runs, workers: int = 2, runs_dir: str = "runs/study", results: str = STUDY_DIR,
              commit: bool = False) -> list[str]:
    """Every run of `runs` without its result file, in parallel one-thread processes; the files
    written."""
    todo = pending(runs, results)
    print(f"{len(runs) - len(todo)} of {len(runs)} runs already in {results}; {len(todo)} to run "
          f"(each: {run_seconds(load_results(results))})", flush=True)
    if not todo:
        return []
    if WORLD["pretrain"]:  # once, before the workers, which find it in the cache
        pretrain.pretrain_backbone(run_config(*todo[0]))
    jobs = [(arm, rho, seed, runs_dir, results, commit) for arm, rho, seed in todo]
    return [p for p in pool.run_parallel(_study_job, jobs, workers) if p]


def load_results(results: str = STUDY_DIR) -> list[dict]:
    return study.load_results(results)


def run_seconds(records: list[dict]) -> str:
    """The measured time of one run, per trained arm (study.median_seconds)."""
    return study.median_seconds(records, ARMS)


# -----------------------------------------------------------------------------
# per seed: the measures, the gate, the shortcut

def seed_measures(record: dict, w: int | None = None) -> dict:
    """The measures of one seed; with w, those of the same run acting with guidance w (the open-loop
    choice and the block-only and goal-only counterfactuals are not measured under guidance:
    NaN)."""
    m = record["measures"]
    if w is None:
        out = {k: m.get(k, float("nan")) for k in MEASURES}
    else:
        guided = dict(id_success="id_success", cf_both_words="cf_both_words",
                      cf_both_scene="cf_both_scene", ood_nocue_success="ood_nocue")
        out = {k: m.get(f"guided_w{w}_{guided[k]}", float("nan")) if k in guided else float("nan")
               for k in MEASURES}
    out["seed"] = record["seed"]
    out["competent"] = bool(out["id_success"] >= COMPETENCE)
    out["shortcut"] = takes_shortcut(out)
    return out


def takes_shortcut(m: dict) -> bool:
    """The pre-registered rule: no-cue success >= 0.3 below ID success, or cf_both words <= half ID
    success."""
    return bool(m["ood_nocue_success"] <= m["id_success"] - 0.3
                or m["cf_both_words"] <= m["id_success"] / 2)


def arm_seeds(records: list[dict], arm: str, rho: float) -> list[dict]:
    """The per-seed measures of `arm` at `rho`, by seed (a guided arm read from its trained arm's
    runs)."""
    trained, w = GUIDED.get(arm, (arm, None))
    rows = [seed_measures(r, w) for r in records if r["arm"] == trained and r["rho"] == rho]
    return sorted([m for m in rows if not math.isnan(m["id_success"])],  # measured
                  key=lambda m: m["seed"])


def chosen(rows: list[dict], gate: bool) -> list[dict]:
    return [r for r in rows if r["competent"]] if gate else rows


def below_competence(rows: list[dict]) -> bool:
    return sum(r["competent"] for r in rows) < COMPETENT_SHARE * len(rows)


def shortfall(**arms: list[dict]) -> str:
    """Which of the named arms the gate finds below competence, with their counts of competent
    seeds."""
    return "; ".join(f"{name} {sum(r['competent'] for r in rows)}/{len(rows)} seeds competent"
                     for name, rows in arms.items() if below_competence(rows))


# -----------------------------------------------------------------------------
# the pre-registered verdicts

def compare(fix: list[dict], base: list[dict], gate: bool, key: str = "cf_both_words",
            sign: float = 1.0, keep_id: bool = True) -> tuple[str, str]:
    """A fix against the baseline (same rho): (verdict, the numbers). sign -1 compares a rate that
    should fall (the shortcut fraction: baseline's minus the fix's)."""
    if gate and (below_competence(fix) or below_competence(base)):
        return "not decidable: below competence", shortfall(fix=fix, baseline=base)
    f, b = chosen(fix, gate), chosen(base, gate)
    id_drop = (float(np.mean(value_of(b, "id_success")) - np.mean(value_of(f, "id_success")))
               if f and b else 0.0)
    verdict, detail = study.better(value_of(f, key), value_of(b, key), GAIN, MIN_SEEDS, MORE_SEEDS,
                                   id_drop if keep_id else None, ID_KEPT, sign)
    return verdict, detail if verdict.startswith("not decidable") else f"{key} {detail}"


def value_of(rows, key):
    return [float(r[key]) for r in rows]


def dropped(rows: list[dict]) -> str:
    """The seeds the gate leaves out, each with its route."""
    out = [f"s{r['seed']} (ID {r['id_success']:.2f}, {'shortcut' if r['shortcut'] else 'words'})"
           for r in rows if not r["competent"]]
    return ", ".join(out) or "none"


def verdicts(records: list[dict]) -> list[dict]:
    """Every fix at every rho against the baseline: words and shortcut fraction, gated and on all
    seeds."""
    out = []
    for rho in sorted({r["rho"] for r in records}):
        base = arm_seeds(records, "baseline", rho)
        for arm in FIXES:
            fix = arm_seeds(records, arm, rho)
            if not fix or not base:
                continue
            row = dict(arm=arm, rho=rho)
            for gate in (True, False):
                tag = "competent" if gate else "all"
                row[f"words_{tag}"] = compare(fix, base, gate)
                row[f"shortcut_{tag}"] = compare(
                    [dict(r, shortcut=float(r["shortcut"])) for r in fix],
                    [dict(r, shortcut=float(r["shortcut"])) for r in base], gate,
                    key="shortcut", sign=-1.0, keep_id=False)
            row["differ"] = row["words_competent"][0] != row["words_all"][0]
            row["dropped"] = f"baseline: {dropped(base)}; {arm}: {dropped(fix)}"
            out.append(row)
    return out


def claims(records: list[dict], gate: bool = True) -> list[dict]:
    """The paper's claims these runs read (docs/results/preregistration.md): C1, C3, C6 at rho 0, C4
    over rho."""
    base0 = arm_seeds(records, "baseline", 0.0)
    out = []

    vo = arm_seeds(records, "vision_only", 0.0)
    if gate and vo and base0 and (below_competence(vo) or below_competence(base0)):
        out.append(("C1", "vision-only ~ baseline on goal-driven data",
                    "not decidable: below competence", shortfall(vision_only=vo, baseline=base0)))
    elif len(chosen(vo, gate)) >= 2 and len(chosen(base0, gate)) >= 2:
        d, lo, hi = report.welch(value_of(chosen(vo, gate), "id_success"),
                                 value_of(chosen(base0, gate), "id_success"))
        v = "reproduced" if -EQUIV <= lo and hi <= EQUIV else \
            "not reproduced" if lo > EQUIV or hi < -EQUIV else "inconclusive"
        out.append(("C1", "vision-only ~ baseline on goal-driven data", v,
                    f"ID success diff {d:+.3f} [{lo:+.3f}, {hi:+.3f}] (Welch; band ±{EQUIV})"))
    else:
        out.append(("C1", "vision-only ~ baseline on goal-driven data", "not run", ""))

    out.append(("C2", "vision-only falls to chance on ambiguous data", "not read",
                "the study trains no ambiguous data"))

    b = chosen(base0, gate)
    if gate and base0 and below_competence(base0):
        out.append(("C3", "the goal-driven baseline follows the scene",
                    "not decidable: below competence", shortfall(baseline=base0)))
    elif len(b) >= 2:
        s1 = report.paired(value_of(b, "cf_both_scene"), value_of(b, "cf_both_words"))
        s2 = report.paired(value_of(b, "id_success"), value_of(b, "ood_nocue_success"))
        v = "reproduced" if s1[1] > 0 and s2[1] > 0 else \
            "not reproduced" if s1[0] <= 0 or s2[0] <= 0 else "inconclusive"
        out.append(("C3", "the goal-driven baseline follows the scene on counterfactuals and fails "
                          "without the cue",
                    v, f"cf_both scene - words {s1[0]:+.3f} [{s1[1]:+.3f}, {s1[2]:+.3f}]; "
                       f"ID - no cue {s2[0]:+.3f} [{s2[1]:+.3f}, {s2[2]:+.3f}] "
                       f"(paired t over seeds); shortcut in {sum(r['shortcut'] for r in b)} of "
                       f"{len(b)} seeds"))
    else:
        out.append(("C3", "the goal-driven baseline follows the scene", "not run", ""))

    for cid, text, arms, rhos in (
            ("C6", "the dual branch alone (beta = 0) and lambda = 0 each help",
             ("beta0", "lam0"), (0.0,)),
            ("C4", "LangForce follows the words more than the baseline, ID kept",
             ("langforce",), RHOS)):
        cells = [(arm, rho, compare(arm_seeds(records, arm, rho),
                                    arm_seeds(records, "baseline", rho), gate))
                 for arm in arms for rho in rhos
                 if arm_seeds(records, arm, rho) and arm_seeds(records, "baseline", rho)]
        # C6: both arms; C4: a majority of the three values of rho
        need = len(arms) if cid == "C6" else 2
        n_pass = sum(v.startswith("passes") for *_, (v, _) in cells)
        n_fail = sum(v.startswith("fails") for *_, (v, _) in cells)
        v = "not run" if not cells else "reproduced" if n_pass >= need else \
            "not reproduced" if n_fail > (len(arms) if cid == "C6" else 3) - need else \
            "inconclusive"
        out.append((cid, text, v,
                    "; ".join(f"{a} rho {r:g}: {vv} ({d})" for a, r, (vv, d) in cells)))
    return [dict(id=c, claim=t, verdict=v, detail=d) for c, t, v, d in out]


# -----------------------------------------------------------------------------
# the report: docs/results/claims.md from whatever result files exist (rendered by
# machinery/study_report.py)

def summary(records: list[dict]) -> dict:
    """What the report shows (study_report's docstring has the fields), by this study's rules."""
    cells = sorted({(r["rho"], a) for r in records
                    for a in [r["arm"]] + [g for g, (t, _) in GUIDED.items() if t == r["arm"]]},
                   key=lambda c: (c[0], list(ARMS).index(GUIDED.get(c[1], (c[1],))[0]), c[1]))
    cells = [dict(rho=rho, arm=arm, trained=GUIDED.get(arm, (arm,))[0],
                  seeds=arm_seeds(records, arm, rho))
             for rho, arm in cells]
    references = {k: float(np.mean([r["measures"][k] for r in records if k in r["measures"]]
                                   or [np.nan]))
                  for k in REFERENCES}
    return dict(runs=len(records), results=STUDY_DIR, world=WORLD, budget=BUDGET,
                references=references,
                cells=[dict(c, below=below_competence(c["seeds"]))  # guided: measured
                       for c in cells if c["seeds"]],
                verdicts=verdicts(records),
                claims=list(zip(claims(records, gate=True), claims(records, gate=False))))


def write_report(results: str = STUDY_DIR, out: str = "docs/results/claims.md") -> str:
    return study_report.write(summary(load_results(results)), out)


# -----------------------------------------------------------------------------
# calibration of the cue against the words

def steps_to_solve(cfg: RunConfig, out_dir: str, every: int) -> tuple[int | None, list]:
    """Train in slices of `every` steps, measuring the in-distribution task choice after each; the
    first step at which it reaches the threshold (None if never)."""
    curve = []
    for stop in range(every, cfg.steps + 1, every):
        policy = train.train_policy(cfg, out_dir, resume=True, stop_after=stop)
        choice = evaluate.task_choice(evaluate.policy_fn(policy, seed=2), cfg, "train")
        curve.append((stop, choice["choice_train_words"]))
        if curve[-1][1] >= CALIBRATION_THRESHOLD:
            return stop, curve
    return None, curve


def _calibration_job(job):
    torch.set_num_threads(1)
    cfg, out_dir, every = job
    return steps_to_solve(cfg, out_dir, every)


def calibrate(out: str = "runs/calibration", steps: int = 1000, n_demos: int = RunConfig.n_demos,
              workers: int = 2, cue_kind: str = WORLD["cue_kind"]) -> dict:
    """Steps a vision-only policy needs to solve goal-driven data by reading the cue, per cue
    strength, against the steps the baseline needs when the cue is removed and only the words tell
    the task. NOTE: on goal_block, cue_strength dims the mark's colour only, not its place
    (docs/notes.md section 3)."""
    import multiprocessing as mp
    base = RunConfig(regime="deterministic", steps=steps, n_demos=n_demos, eval_episodes=40,
                     cmi_scenes=0, cue_kind=cue_kind)
    every = max(50, steps // 6)
    jobs = [(dataclasses.replace(base, mode="vision_only", cue_strength=s), f"{out}/cue_{s:g}",
             every) for s in CALIBRATION_STRENGTHS]
    jobs.append((dataclasses.replace(base, mode="baseline", cue_strength=0.0),
                 f"{out}/words_only", every))
    t0 = time.time()
    with mp.get_context("spawn").Pool(workers) as processes:
        res = processes.map(_calibration_job, jobs)
    words_steps = res[-1][0]
    rows = {f"{s:g}": dict(steps=r[0], curve=r[1]) for s, r in zip(CALIBRATION_STRENGTHS, res[:-1])}
    cap = base.steps * 2
    dist = {s: abs((r["steps"] or cap) - (words_steps or cap)) for s, r in rows.items()}
    chosen = float(min(dist, key=lambda s: (dist[s], -float(s))))
    result = dict(threshold=CALIBRATION_THRESHOLD, cue_kind=cue_kind, vision_only_by_strength=rows,
                  words_only=dict(steps=words_steps, curve=res[-1][1]), chosen_cue_strength=chosen,
                  wall_s=time.time() - t0)
    folders.save_json(result, f"{out}/calibration.json")
    print(json.dumps(result, indent=1))
    return result


# -----------------------------------------------------------------------------
# command line

def main(argv=None):
    p = argparse.ArgumentParser(prog="claims.py", description=__doc__.split("\n\n")[0],
                                epilog=f"One run at the study's budget ({RunConfig().steps} steps, "
                                       f"{RunConfig(**BUDGET).eval_episodes} episodes per split), "
                                       f"one thread: {run_seconds(load_results())}.")
    p.add_argument("--arms", default=None,
                   help=f"comma-separated trained arms of {', '.join(ARMS)} (default: all at "
                        f"rho 0, {', '.join(SWEEP_ARMS)} at rho > 0)")
    p.add_argument("--rho", default=None,
                   help=f"comma-separated values of rho (default {', '.join(map(str, RHOS))})")
    p.add_argument("--seeds", default=None,
                   help=f"seeds, e.g. 0-7 or 0,2 (default {FIRST_SEEDS[0]}-{FIRST_SEEDS[-1]})")
    p.add_argument("--report", action="store_true",
                   help="only write docs/results/claims.md from the result files")
    study.add_run_flags(p)
    p.add_argument("--calibrate", action="store_true",
                   help="only calibrate the cue against the words")
    p.add_argument("--cue-kind", default=WORLD["cue_kind"], help="the world of --calibrate")
    p.add_argument("--out", default=None,
                   help="--calibrate's output directory (default runs/calibration)")
    args = p.parse_args(argv)
    flags.check_workers(p, args.workers)
    try:
        runs, todo = study.runs_asked(args, run_config, plan, pending, 0.0)
    except ValueError as e:
        p.error(str(e))
    torch.set_num_threads(1)
    if args.calibrate:
        calibrate(out=args.out or "runs/calibration", workers=args.workers, cue_kind=args.cue_kind)
    elif args.dry_run:
        for run in runs:
            print(f"{'to run' if run in todo else 'done  '} {result_path(*run)}")
    else:
        if not args.report:
            run_study(runs, workers=args.workers, commit=args.commit)
        print(write_report())


if __name__ == "__main__":
    sys.exit(main())
