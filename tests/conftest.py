"""Shared test setup: one thread (the machine has 2 cores and pytest runs beside other work), repo on sys.path,
and `in_tmp`, the fixture of the tests that write data/ and runs/ caches or results folders."""
import os
import sys

import pytest
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
torch.set_num_threads(1)


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    """The test runs in its own folder (data/ and runs/ stay inside it), on one thread again (a run under
    test may have set more)."""
    monkeypatch.chdir(tmp_path)
    torch.set_num_threads(1)
