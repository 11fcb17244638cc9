"""The learners give the metrics and parameters of the runs recorded in
``tests/data/golden_runs.json`` before the learner seam (issue 10) moved them, up to float
rounding (see ``tests/golden_runs.py``)."""

from __future__ import annotations

import json

import pytest

from golden_runs import CASES, GOLDEN, assert_matches, run_case

RECORDED = json.loads(GOLDEN.read_text())
# swimmer/rs: a second MJX program (swimmer/crm shares test_train_swimmer's); toy/crm-rs-rows:
# toy/crm-ground keeps the toy path in the default run.
SLOW = {"swimmer/rs", "toy/crm-rs-rows"}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n
                                  for n in CASES])
def test_run_matches_the_recording(name):
    assert_matches(run_case(name), RECORDED[name])
