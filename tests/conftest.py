"""Test-wide settings.

Hypothesis profiles: "dev" (the default) draws new examples every run, so
property tests keep exploring on developers' machines; "ci" (.ci/run sets
HYPOTHESIS_PROFILE=ci) draws the same examples every run, so a CI result
says what the change did, not what a lucky draw found; "deep" draws 20x the
examples, to go looking for trouble (HYPOTHESIS_PROFILE=deep make test).
"""
import os

from hypothesis import settings

# No per-example deadline: speed is measured by make bench, and a loaded machine must
# not turn a slow example into a failure.
settings.register_profile("dev", deadline=None)
settings.register_profile("ci", derandomize=True, print_blob=True, deadline=None)
settings.register_profile("deep", max_examples=2000, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))


# SocketCAN tests (marked socketcan) skip on a kernel without AF_CAN or vcan0. Inside the
# VM of .ci/vcan-vm (DDMR_REQUIRE_SOCKETCAN=1) they are what is being tested: a skip there
# is a failure, so a broken VM cannot pass by skipping everything.
import pytest  # noqa: E402


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    if (report.skipped and not hasattr(report, "wasxfail") and os.environ.get("DDMR_REQUIRE_SOCKETCAN") == "1"
            and item.get_closest_marker("socketcan") is not None):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        report.outcome = "failed"
        report.longrepr = f"skipped where SocketCAN is required (DDMR_REQUIRE_SOCKETCAN=1): {reason}"
