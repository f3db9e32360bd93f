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
    half = 4.303 * 0.05 / math.sqrt(3)         # t(0.975, 2 dof) sd / sqrt(n) = 0.124
    mean, lo, hi = claims.paired(a, b)
    assert (mean, lo, hi) == pytest.approx((0.25, 0.25 - half, 0.25 + half))
    assert claims.greater(a, b)[0] == "reproduced"          # lo > 0
    assert claims.greater(b, a)[0] == "not reproduced"      # mean <= 0
    assert claims.about_equal(a, b)[0] == "inconclusive"    # [0.126, 0.374] neither inside nor outside +-0.15
    assert claims.about_equal(a, b, band=0.1)[0] == "not reproduced"
    assert claims.about_equal(a, a)[0] == "reproduced"
    assert claims.both(("reproduced", ""), ("inconclusive", "")) == "inconclusive"
