"""claims.py: the intervals against hand computations, the pre-registered rules on synthetic seeds, the study's
skip-and-resume on synthetic result files (no training, but the slow run of every arm), the report they give."""
import dataclasses
import json
import math
import os

import pytest

import claims
from machinery import report, study, study_report


def test_workers_are_capped_at_the_machines_cores(capsys, monkeypatch):
    monkeypatch.setattr(os, "cpu_count", lambda: 3)
    with pytest.raises(SystemExit) as e:
        claims.main(["--workers", "4"])
    assert e.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1] == \
        "claims.py: error: --workers must be between 1 and 3 (the cores of this machine), got 4"


def test_paired_interval_by_hand():
    a, b = [0.7, 0.8, 0.75], [0.5, 0.5, 0.5]   # differences 0.2, 0.3, 0.25: sd 0.05
    half = 4.302653 * 0.05 / math.sqrt(3)      # t(0.975, 2 dof) sd / sqrt(n), t tabulated to 7 digits
    assert report.paired(a, b) == pytest.approx((0.25, 0.25 - half, 0.25 + half))


def test_welch_interval_by_hand():
    # equal n and variances: se^2 = 0.01/3 + 0.01/3, Welch's df = 2 (n - 1) = 4, t(0.975, 4) = 2.776445 (table)
    d, lo, hi = report.welch([0.7, 0.8, 0.9], [0.4, 0.5, 0.6])
    half = 2.776445 * math.sqrt(0.02 / 3)
    assert (d, lo, hi) == pytest.approx((0.3, 0.3 - half, 0.3 + half), abs=1e-6)
    # unequal: s_a^2 / n_a = (1/3) / 4, s_b^2 / n_b = (1/2) / 2, df = (1/3)^2 / ((1/12)^2 / 3 + (1/4)^2 / 1)
    d, lo, hi = report.welch([0, 0, 1, 1], [0, 1])
    df = (1 / 3) ** 2 / ((1 / 12) ** 2 / 3 + (1 / 4) ** 2)
    assert df == pytest.approx(1.7142857, abs=1e-6)
    assert d == 0 and hi == pytest.approx(report.t_quantile(0.975, df) * math.sqrt(1 / 3), abs=1e-9)
    assert report.welch([1, 1], [0, 0]) == (1.0, 1.0, 1.0)   # no spread on either side: the point
    assert all(math.isnan(x) for x in report.welch([1.0], [0.0, 1.0]))


def seed(s, id_success, words, nocue, scene=0.0):
    return dict(seed=s, id_success=id_success, cf_both_words=words, cf_both_scene=scene, ood_nocue_success=nocue)


def test_the_shortcut_rule():
    assert claims.takes_shortcut(seed(0, 0.9, 0.8, 0.55))       # no cue 0.35 below ID
    assert not claims.takes_shortcut(seed(0, 0.9, 0.8, 0.65))   # 0.25 below, and words above half
    assert claims.takes_shortcut(seed(0, 0.9, 0.45, 0.9))       # words = half ID
    assert not claims.takes_shortcut(seed(0, 0.9, 0.46, 0.9))


def record(arm, rho, s, id_success, words, nocue, **more):
    """A result file's content, its config the study's own for that run."""
    measures = {k: 0.5 for k in claims.MEASURES} | dict(id_success=id_success, cf_both_words=words,
                                                        ood_nocue_success=nocue) | more
    return dict(arm=arm, rho=rho, seed=s, config=claims.run_config(claims.GUIDED.get(arm, (arm,))[0], rho, s).saved(),
                measures=measures, curve=[], seconds=None)


def rows(arm, values, rho=0.0):
    return claims.arm_seeds([record(arm, rho, s, *v) for s, v in enumerate(values)], arm, rho)


def test_a_fix_passes_fails_or_asks_for_more_seeds_by_the_preregistered_rule():
    base = rows("baseline", [(0.9, 0.2 + 0.02 * s, 0.5) for s in range(8)])
    good = rows("langforce", [(0.88, 0.6 + 0.02 * s, 0.8) for s in range(8)])   # +0.4, ID -0.02
    assert claims.compare(good, base, gate=True)[0] == "passes"
    costly = rows("langforce", [(0.82, 0.6 + 0.02 * s, 0.8) for s in range(8)])  # ID -0.08 > 0.05
    assert claims.compare(costly, base, gate=True)[0] == "fails (ID success drops > 0.05)"
    small = rows("langforce", [(0.9, 0.3 + 0.02 * s, 0.8) for s in range(8)])    # +0.1 < 0.15, interval > 0
    assert claims.compare(small, base, gate=True)[0] == "fails (gain < 0.15)"
    noisy = rows("langforce", [(0.9, [0.0, 1.0][s % 2], 0.8) for s in range(8)])  # +0.43 but straddles 0?
    verdict, detail = claims.compare(noisy, base, gate=True)
    d, lo, hi = report.welch([[0.0, 1.0][s % 2] for s in range(8)], [0.2 + 0.02 * s for s in range(8)])
    assert lo < 0 < hi and verdict == "undecided: the interval straddles 0; run seeds to 16"
    assert claims.compare(good[:7], base, gate=True)[0] == "not decidable: too few seeds"


def test_the_competence_gate_per_seed_and_per_arm():
    base = rows("baseline", [(0.9, 0.2, 0.5)] * 8)
    weak = rows("langforce", [(0.9, 0.8, 0.8)] * 5 + [(0.5, 0.8, 0.8)] * 3)   # 5 of 8 < 2/3 competent
    assert claims.compare(weak, base, gate=True)[0] == "not decidable: below competence"
    assert claims.compare(weak, base, gate=False)[0] != "not decidable: below competence"
    ok = rows("langforce", [(0.9, 0.8, 0.8)] * 6 + [(0.5, 0.0, 0.1)] * 2)     # 6 of 8: decidable, on 6 seeds
    assert claims.compare(ok, base, gate=True) == ("not decidable: too few seeds", "6 and 8 seeds < 8")
    assert claims.dropped(ok) == "s6 (ID 0.50, shortcut), s7 (ID 0.50, shortcut)"


def test_a_claim_below_competence_names_the_arm_and_its_count():
    base = [record("baseline", 0.0, s, 0.9, 0.6, 0.8) for s in range(8)]
    vo = [record("vision_only", 0.0, s, id_success, 0.0, 0.0)      # 5 of 6 seeds at 0.6: 1/6 competent
          for s, id_success in enumerate((0.81, 0.6, 0.6, 0.6, 0.6, 0.6))]
    gated, = [c for c in claims.claims(base + vo, gate=True) if c["id"] == "C1"]
    assert (gated["verdict"], gated["detail"]) == ("not decidable: below competence",
                                                   "vision_only 1/6 seeds competent")
    every, = [c for c in claims.claims(base + vo, gate=False) if c["id"] == "C1"]
    d, lo, hi = report.welch([0.81] + [0.6] * 5, [0.9] * 8)
    assert hi < -claims.EQUIV                                           # wholly outside the band
    assert every["verdict"] == "not reproduced" and f"{d:+.3f} [{lo:+.3f}, {hi:+.3f}]" in every["detail"]
    text = study_report.markdown(claims.summary(base + vo))
    assert "Where the two verdicts of a claim differ: C1 (not decidable: below competence on the competent " \
           "seeds, not reproduced on all)." in text


def test_guided_arms_read_the_guided_measures_of_their_trained_arm():
    r = record("langforce", 0.0, 3, 0.9, 0.1, 0.9, guided_w2_id_success=0.7, guided_w2_cf_both_words=0.6,
               guided_w2_cf_both_scene=0.1, guided_w2_ood_nocue=0.65)
    m, = claims.arm_seeds([r], "langforce_w2", 0.0)
    assert (m["seed"], m["id_success"], m["cf_both_words"], m["cf_both_scene"], m["ood_nocue_success"]) == \
        (3, 0.7, 0.6, 0.1, 0.65)
    assert not m["competent"] and math.isnan(m["choice_cf_both_words"])


def write(results, rec):
    os.makedirs(results, exist_ok=True)
    with open(claims.result_path(rec["arm"], rec["rho"], rec["seed"], results), "w") as f:
        json.dump(rec, f)


def test_the_plan_is_in_the_preregistered_order():
    runs = claims.plan(seeds=(0, 1))
    assert runs[:4] == [("baseline", 0.0, 0), ("baseline", 0.0, 1), ("langforce", 0.0, 0), ("langforce", 0.0, 1)]
    assert [r for r in runs if r[1] > 0] == [(a, rho, s) for rho in (0.1, 0.3) for a in claims.SWEEP_ARMS
                                             for s in (0, 1)]
    assert claims.plan(["cfg_null"], (0.3,), (5,)) == [("cfg_null", 0.3, 5)]
    assert study.parse_seeds("0-2,7") == (0, 1, 2, 7)
    with pytest.raises(ValueError, match="'3-1'"):
        study.parse_seeds("3-1")


def test_the_study_skips_what_is_there_and_runs_the_rest(tmp_path, monkeypatch):
    results = str(tmp_path / "study")
    write(results, record("baseline", 0.0, 0, 0.9, 0.5, 0.8))
    ran = []

    def fake_run_one(job):  # what train.run_one returns, without training
        cfg, run_dir, resume = job
        ran.append((cfg.mode, cfg.seed, cfg.cue_kind, cfg.steps, resume, len(pretrained)))
        return dict(config=cfg.saved(), log=[dict(step=1000, id_success=0.4)], id_success=0.85, cf_both_words=0.3,
                    ood_nocue_success=0.7)
    monkeypatch.setattr(claims.train, "run_one", fake_run_one)
    pretrained = []  # the backbone is made once, before the first run (whose training then finds it cached)
    monkeypatch.setattr(claims.pretrain, "pretrain_backbone", lambda cfg: pretrained.append(cfg) or "grounded.pt")
    runs = claims.plan(["baseline"], (0.0,), (0, 1, 2))
    written = claims.run_study(runs, workers=1, runs_dir=str(tmp_path / "runs"), results=results)
    assert ran == [("baseline", s, "goal_block", claims.RunConfig().steps, True, 1) for s in (1, 2)]
    assert written == [claims.result_path("baseline", 0.0, s, results) for s in (1, 2)]
    stored = json.load(open(written[0]))
    assert stored["measures"]["cf_both_words"] == 0.3 and stored["curve"] == [[1000, 0.4]]
    ran.clear()
    assert claims.run_study(runs, workers=1, runs_dir=str(tmp_path / "runs"), results=results) == [] and not ran
    other = record("baseline", 0.0, 1, 0.9, 0.5, 0.8)
    other["config"] = dict(other["config"], steps=99)
    write(results, other)
    with pytest.raises(ValueError, match=r"baseline_rho0_s1.json holds a run of other settings \(steps 99 there, "):
        claims.pending(runs, results)
    same = record("baseline", 0.0, 1, 0.9, 0.5, 0.8)  # the same run stored with a field at its default spelt out
    same["config"] = dict(same["config"], ema=0.0)
    write(results, same)
    assert claims.pending(runs, results) == []  # every seed there, s1 read as the same run


def test_the_time_per_run_is_the_median_of_the_result_files():
    runs = [dict(record("baseline", 0.0, s, 0.9, 0.5, 0.8), seconds=dict(data=1.0, train=t, evaluate=9.0))
            for s, t in enumerate((100.0, 300.0, 140.0))]               # totals 110, 310, 150: median 150
    runs.append(dict(record("lam0", 0.0, 0, 0.9, 0.5, 0.8), seconds=dict(train=500.0, evaluate=100.0)))
    runs.append(record("beta0", 0.0, 0, 0.9, 0.5, 0.8))                  # seconds None: not measured
    assert claims.run_seconds(runs) == ("medians of the study's result files: baseline 150 s (3 runs), "
                                        "lam0 600 s (1 run) (one thread, the other core busy)")
    assert claims.run_seconds([]) == "no run measured yet"


def test_the_report_from_synthetic_files(tmp_path):
    results, out = str(tmp_path / "study"), str(tmp_path / "claims.md")
    for s in range(8):
        write(results, record("baseline", 0.0, s, 0.9, 0.1 + 0.02 * s, 0.5))          # every seed a shortcut
        write(results, record("langforce", 0.0, s, 0.9 if s < 6 else 0.6, 0.7 + 0.02 * s, 0.85,
                              guided_w2_id_success=0.9, guided_w2_cf_both_words=0.2, guided_w2_cf_both_scene=0.5,
                              guided_w2_ood_nocue=0.9))
    text = claims.write_report(results, out)
    assert open(out).read() == text and os.path.getsize(str(tmp_path / "study_cf_both_words.png")) > 0
    assert "| 0 | baseline | 8 | 8 | 8/8; 8/8 |" in text
    assert "| 0 | langforce | 8 | 6 |" in text                       # two seeds below the gate, reported
    assert "| 0 | langforce | 7 | 0.60 | 0.84 |" in text              # ... and their figures
    line = next(l for l in text.splitlines() if l.startswith("| 0 | langforce | **"))
    words_gated, words_all, short_gated, short_all = line.split(" | ")[2:6]
    assert words_gated == "**not decidable: too few seeds**: 6 and 8 seeds < 8"          # 6 competent seeds
    assert words_all.startswith("**fails (ID success drops > 0.05)**: cf_both_words diff +0.600")  # ID 0.825
    assert short_all.startswith("**passes**: shortcut diff +1.000 [+1.000, +1.000]")   # 8/8 against 0/8
    assert "langforce_w1" not in text                                  # guidance w = 1 not measured here
    kept = text.split("## What the backbone keeps")[1].split("## Per seed")[0]
    assert "| 0 | baseline | 8 | 0.500 ± 0.000 | 0.500 ± 0.000 | 0.500 ± 0.000 |" in kept
    assert "langforce_w2" not in kept                                  # a guided arm acts with the same weights
    assert "Where the two verdicts on the words differ: langforce rho 0" in text
    assert "| C4 |" in text and "| C2 | vision-only falls to chance on ambiguous data | **not read**" in text


@pytest.mark.slow
def test_every_arm_of_the_study_runs_end_to_end(tmp_path, monkeypatch):
    """Each trained arm at rho 0, and LangForce at rho 0.1 (graded data), through the study's own path
    (pretraining, data, train.run_one, evaluation, the result file) at a tiny budget: every measure the report
    reads is in each file, and the guided readings are in the files of the arms acting with guidance. (The
    counterfactual contrast once stopped at its first training step here, unseen until its first real run.)"""
    monkeypatch.chdir(tmp_path)  # the data and pretrained-backbone caches stay inside the test's folder
    monkeypatch.delenv("LANGFORCE_DATA_DIR", raising=False)
    real = claims.run_config
    tiny = dict(steps=3, batch_size=4, n_demos=4, eval_episodes=1, pretrain_steps=2, max_steps=8)
    monkeypatch.setattr(claims, "run_config", lambda *a: dataclasses.replace(real(*a), **tiny))
    runs = claims.plan(list(claims.ARMS), (0.0,), (0,)) + claims.plan(["langforce"], (0.1,), (0,))
    written = claims.run_study(runs, workers=1, runs_dir="runs", results="study")
    assert written == [claims.result_path(*run, "study") for run in runs]
    guided = {trained for trained, _ in claims.GUIDED.values()}
    for (arm, rho, seed), path in zip(runs, written):
        stored = json.load(open(path))
        assert (stored["arm"], stored["rho"], stored["seed"]) == (arm, rho, seed)
        missing = [k for k in claims.MEASURES if k not in stored["measures"]]
        if arm in guided:
            missing += [f"guided_w{w}_{k}" for w in (1, 2, 3)
                        for k in ("id_success", "cf_both_words", "cf_both_scene", "ood_nocue")
                        if f"guided_w{w}_{k}" not in stored["measures"]]
        assert not missing, f"{arm} rho {rho:g}: {missing}"
        assert 0.0 <= stored["measures"]["id_success"] <= 1.0
