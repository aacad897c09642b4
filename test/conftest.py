"""Shared pytest fixtures for boxpush_ros.

Every test that starts ROS 2 processes must isolate them: use the ``ros_env``
fixture (a private ROS_DOMAIN_ID + localhost-only discovery) as the ``env`` of
its subprocesses, or apply it to ``os.environ`` with monkeypatch for
in-process rclpy. Add further fixtures below.
"""
import os

import pytest

from boxpush_ros.nodes.launch import DomainLease


@pytest.fixture(scope="session", autouse=True)
def _ros_localhost_discovery():
    """Keep DDS discovery on this host for the whole session."""
    mp = pytest.MonkeyPatch()
    mp.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    yield
    mp.undo()


@pytest.fixture
def ros_env():
    """A copy of os.environ with a ROS_DOMAIN_ID leased for this test.

    The lease is an flock shared by every process on the machine (the same one the team
    launcher takes), so concurrent test runs never share a domain."""
    with DomainLease() as lease:
        env = dict(os.environ)
        env["ROS_DOMAIN_ID"] = str(lease.domain_id)
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        yield env
