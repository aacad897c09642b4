"""Shared pytest fixtures for boxpush_ros.

Every test that starts ROS 2 processes must isolate them: use the ``ros_env``
fixture (a private ROS_DOMAIN_ID + localhost-only discovery) as the ``env`` of
its subprocesses, or apply it to ``os.environ`` with monkeypatch for
in-process rclpy. Add further fixtures below.

Markers (pytest.ini): ``ros`` for a test that starts a ROS 2 graph (a test using
``ros_env`` gets it automatically), ``slow`` for one that takes more than a few
seconds. ``scripts/test --fast`` runs the rest: ``-m "not ros and not slow"``.
"""
import os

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
