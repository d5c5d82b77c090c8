"""The test session's own set-up (tests/conftest.py): the XLA option of the default suite."""

from __future__ import annotations

import os

from conftest import SUITE_XLA_FLAG, selects_only_fast_tests, suite_xla_flags


def test_the_default_suite_adds_the_flag_and_keeps_the_callers():
    assert suite_xla_flags("", "not slow") == SUITE_XLA_FLAG
    flags = "--xla_force_host_platform_device_count=2"
    assert suite_xla_flags(flags, "not slow") == f"{flags} {SUITE_XLA_FLAG}"
    assert suite_xla_flags(flags, " not   slow ") == f"{flags} {SUITE_XLA_FLAG}"


def test_a_level_of_the_caller_or_a_run_with_the_slow_tests_is_left_alone():
    level2 = "--xla_backend_optimization_level=2"
    assert suite_xla_flags(level2, "not slow") == level2
    for markexpr in ("slow", "slow or not slow", "", "not slow and slow"):
        assert not selects_only_fast_tests(markexpr)
        assert suite_xla_flags("", markexpr) == ""
        assert suite_xla_flags("--a", markexpr) == "--a"


def test_this_session_runs_with_the_flags_the_rule_gives(request):
    """pytest_configure applied the rule to the caller's XLA_FLAGS before the tests ran (and so
    before this worker's XLA backend started); the default suite has the flag."""
    markexpr = request.config.getoption("markexpr") or ""
    before = request.config.hiacc_xla_flags_before
    assert os.environ.get("XLA_FLAGS", "") == suite_xla_flags(before, markexpr)
    # (in a pytest-xdist worker ``before`` already holds the controller's flag: only a level
    # other than it is the caller's own)
    if selects_only_fast_tests(markexpr) and "optimization_level" not in before.replace(
        SUITE_XLA_FLAG, ""
    ):
        assert SUITE_XLA_FLAG in os.environ["XLA_FLAGS"].split()
