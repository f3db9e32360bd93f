"""claims.py: its entry point parses and names a bad flag; the rules give the verdicts they state."""
import math
import os

import pytest

import claims


def test_workers_are_capped_at_the_machines_cores(capsys, monkeypatch):
    monkeypatch.setattr(os, "cpu_count", lambda: 3)
    with pytest.raises(SystemExit) as e:
        claims.main(["--workers", "4"])
    assert e.value.code == 2
    assert capsys.readouterr().err.splitlines()[-1] == \
        "claims.py: error: --workers must be between 1 and 3 (the cores of this machine), got 4"


def test_rules_on_paired_differences():
    a, b = [0.7, 0.8, 0.75], [0.5, 0.5, 0.5]   # differences 0.2, 0.3, 0.25: sd 0.05
    half = 4.302653 * 0.05 / math.sqrt(3)      # t(0.975, 2 dof) sd / sqrt(n) = 0.124 (t tabulated to 7 digits)
    mean, lo, hi = claims.paired(a, b)
    assert (mean, lo, hi) == pytest.approx((0.25, 0.25 - half, 0.25 + half))
    assert claims.greater(a, b)[0] == "reproduced"          # lo > 0
    assert claims.greater(b, a)[0] == "not reproduced"      # mean <= 0
    assert claims.about_equal(a, b)[0] == "inconclusive"    # [0.126, 0.374] neither inside nor outside +-0.15
    assert claims.about_equal(a, b, band=0.1)[0] == "not reproduced"
    assert claims.about_equal(a, a)[0] == "reproduced"
    assert claims.both(("reproduced", ""), ("inconclusive", "")) == "inconclusive"


def fake_run(mode, seed, success, regime="deterministic", **metrics):
    """A result as run_one returns it, with every measure judge() reads set to 0.6 unless given."""
    names = ("choice_train_words", "fm_post_final", "choice_cf_both_scene", "choice_cf_both_words",
             "choice_ood_nocue_words", "ood_nocue_success", "words_score", "nll_post_token", "caption_nll")
    config = dict(mode=mode, seed=seed, regime=regime, rho=0.0, pretrain=False, lam=0.3, beta=0.1, n_queries=8)
    return dict(config=config, id_success=success, **{n: 0.6 for n in names}, **metrics)


def test_competence_gate_decides_only_between_competent_arms():
    """C1 compares vision-only with the baseline on goal-driven data: with identical task choices it is
    'reproduced' (the difference lies in the band) when both arms succeed >= 0.8, and not decidable,
    naming the arm and its success, when one does not."""
    competent = [fake_run(m, s, 0.9) for m in ("baseline", "vision_only") for s in (0, 1, 2)]
    c1 = next(c for c in claims.judge(competent) if c["id"] == "C1")
    assert c1["verdict"] == "reproduced"
    weak = [fake_run("baseline", s, 0.9) for s in (0, 1, 2)] + [fake_run("vision_only", s, 0.5) for s in (0, 1, 2)]
    c1 = next(c for c in claims.judge(weak) if c["id"] == "C1")
    assert c1["verdict"] == f"not decidable: below competence (vision-only 0.50 < {claims.COMPETENCE})"
