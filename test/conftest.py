"""Shared pytest fixtures for boxpush_ros.

Every test that starts ROS 2 processes must isolate them: use the ``ros_env``
fixture (a private ROS_DOMAIN_ID + localhost-only discovery) as the ``env`` of
its subprocesses, or apply it to ``os.environ`` with monkeypatch for
in-process rclpy. Add further fixtures below.

Markers (pytest.ini): ``ros`` for a test that starts a ROS 2 graph (a test using
``ros_env`` gets it automatically), ``slow`` for one that takes more than a few
seconds. ``scripts/test --fast`` runs the rest: ``-m "not ros and not slow"``.

A failed test that kept node logs (``*.log`` anywhere under its ``tmp_path``, as the
team tests' ``log_dir``) shows each log's last lines in its report, and with
``BOXPUSH_KEEP_LOGS=DIR`` its whole log folder is copied to ``DIR`` (pytest keeps only
the last three runs' ``tmp_path``: a loop of runs would lose a failure's logs).
"""
import os
import re
import shutil
import time
from pathlib import Path

import pytest

from boxpush_ros.nodes.launch import DomainLease


@pytest.fixture(scope="session", autouse=True)
def _ros_localhost_discovery(tmp_path_factory):
    """Keep DDS discovery on this host for the whole session, and ROS_HOME (where
    learners keep their default checkpoints) out of the user's ~/.ros."""
    mp = pytest.MonkeyPatch()
    mp.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    mp.setenv("ROS_HOME", str(tmp_path_factory.mktemp("ros_home")))
    yield
    mp.undo()


@pytest.fixture
def ros_env(tmp_path_factory):
    """A copy of os.environ with a ROS_DOMAIN_ID leased for this test and a ROS_HOME of
    its own (a learner killed by one test leaves its default checkpoint to nobody else).

    The lease is an flock shared by every process on the machine (the same one the team
    launcher takes), so concurrent test runs never share a domain."""
    with DomainLease() as lease:
        env = dict(os.environ)
        env["ROS_DOMAIN_ID"] = str(lease.domain_id)
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        env["ROS_HOME"] = str(tmp_path_factory.mktemp("ros_home"))
        yield env


def pytest_collection_modifyitems(items):
    """A test that leases a ROS domain starts ROS 2: mark it ``ros`` even if it forgot."""
    for item in items:
        if "ros_env" in getattr(item, "fixturenames", ()) and item.get_closest_marker("ros") is None:
            item.add_marker(pytest.mark.ros)


LOG_TAIL_LINES = 25     # lines of each node log a failed test's report shows
LOG_LINE_CHARS = 500


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """A failed test's node logs: their tails in its report, all of them kept in
    ``$BOXPUSH_KEEP_LOGS`` if set (the module docstring)."""
    outcome = yield
    report = outcome.get_result()
    tmp = getattr(item, "funcargs", {}).get("tmp_path")
    if report.when != "call" or not report.failed or tmp is None:
        return
    logs = sorted(Path(tmp).rglob("*.log"))
    if not logs:
        return
    keep = os.environ.get("BOXPUSH_KEEP_LOGS")
    if keep:
        name = re.sub(r"[^\w.\[\]-]+", "_", item.nodeid)[-150:]
        dest = Path(keep) / f"{time.strftime('%H%M%S')}_{os.getpid()}_{name}"
        for log in logs:
            (dest / log.relative_to(tmp)).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(log, dest / log.relative_to(tmp))
        report.sections.append(("node logs kept", str(dest)))
    tails = []
    for log in logs:
        lines = log.read_text(errors="replace").splitlines()[-LOG_TAIL_LINES:]
        tails.append(f"--- {log.relative_to(tmp)} (last {len(lines)} lines)\n"
                     + "\n".join(line[:LOG_LINE_CHARS] for line in lines))
    report.sections.append(("node logs", "\n".join(tails)))
