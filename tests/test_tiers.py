"""The tier guard (tests/tiers.py): a unit test that starts a process fails, naming the call; an e2e test
may start one; an unmarked test is a unit test."""

from __future__ import annotations

import pytest
from tiers import unguarded

pytest_plugins = ["pytester"]

INNER = '''
import os, subprocess, sys
import pytest

def test_unit_starts_interpreter():
    subprocess.run([sys.executable, "-c", "pass"], check=True)

def test_unit_os_system():
    os.system("true")

def test_unit_pure():
    assert 1 + 1 == 2

@pytest.mark.e2e
def test_e2e_may_start_one():
    assert subprocess.Popen._execute_child.__name__ != "_blocked"
    assert os.system.__name__ != "_blocked"

@pytest.mark.integration
def test_integration_is_not_guarded_by_the_unit_rule():
    assert True
'''


def test_a_unit_test_that_starts_a_process_fails(pytester, monkeypatch):
    unguarded(monkeypatch)  # this test's own guard: the inner session installs its own
    pytester.makepyfile(test_inner=INNER)
    result = pytester.runpytest_inprocess("test_inner.py", "-p", "tiers", "-q", "-p", "no:cacheprovider")
    result.assert_outcomes(passed=3, failed=2)
    text = result.stdout.str()
    assert "a unit test may not start a process (subprocess" in text
    assert "os.system" in text


def test_tiers_select_by_marker(pytester, monkeypatch):
    unguarded(monkeypatch)
    pytester.makepyfile(test_inner=INNER)
    result = pytester.runpytest_inprocess("test_inner.py", "-p", "tiers", "-q", "-m", "e2e", "-p", "no:cacheprovider")
    result.assert_outcomes(passed=1, deselected=4)
    result = pytester.runpytest_inprocess("test_inner.py", "-p", "tiers", "-q", "-m", "unit", "-p", "no:cacheprovider")
    result.assert_outcomes(passed=1, failed=2, deselected=2)


def test_two_tier_marks_are_refused(pytester):
    pytester.makepyfile(
        test_inner="import pytest\n\n@pytest.mark.e2e\n@pytest.mark.integration\ndef test_x():\n    pass\n"
    )
    result = pytester.runpytest_inprocess("test_inner.py", "-p", "tiers", "-q", "-p", "no:cacheprovider")
    assert "several tier marks" in result.stdout.str() + result.stderr.str()


@pytest.mark.parametrize("unused", [0])
def test_this_module_runs_as_unit(request, unused):
    assert request.node.get_closest_marker("unit") is not None
