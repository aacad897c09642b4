"""Shared pytest fixtures for boxpush_ros.

Every test that starts ROS 2 processes must isolate them: use the ``ros_env``
fixture (a private ROS_DOMAIN_ID + localhost-only discovery) as the ``env`` of
its subprocesses, or apply it to ``os.environ`` with monkeypatch for
in-process rclpy. Add further fixtures below.
"""
import itertools
import os

import pytest

# Valid ROS_DOMAIN_IDs used by the tests: 1..101 (0 is the default domain that
# stray ROS processes on the machine use; >101 may clash with ephemeral ports).
_DOMAIN_MIN, _DOMAIN_MAX = 1, 101
_DOMAIN_SPAN = _DOMAIN_MAX - _DOMAIN_MIN + 1
# Start at a pid-derived offset so concurrent pytest runs usually differ, then
# hand out consecutive ids: unique within a run for the first 101 tests.
_domain_counter = itertools.count(os.getpid() % _DOMAIN_SPAN)


def next_ros_domain_id():
    """Return a ROS_DOMAIN_ID not yet handed out in this test run."""
    return _DOMAIN_MIN + next(_domain_counter) % _DOMAIN_SPAN


@pytest.fixture(scope="session", autouse=True)
def _ros_localhost_discovery():
    """Keep DDS discovery on this host for the whole session."""
    mp = pytest.MonkeyPatch()
    mp.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    yield
    mp.undo()


@pytest.fixture
def ros_env():
    """A copy of os.environ with a unique ROS_DOMAIN_ID for this test."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(next_ros_domain_id())
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return env
