"""A team across "hosts": one learner in another Linux network namespace (issue 9 s4).

The test creates a network namespace and a veth pair with link-local addresses
(169.254.<domain>.1 here, .2 inside), runs learner 2 of a cooperative team in the
namespace and everything else here, and removes both afterwards.  Discovery is what a
user would set for two machines: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (the
default) plus ``ROS_STATIC_PEERS`` naming the other side; Fast DDS is held to UDPv4
(``FASTDDS_BUILTIN_TRANSPORTS``) so that no shared-memory shortcut bypasses the veth.
The results must equal ``train``'s.  Only traffic between this machine's own
namespaces; skipped (with the reason printed) where namespaces cannot be created.
"""
import os
import shutil
import subprocess

import pytest

from boxpush_ros.core.params import ModelParams
from boxpush_ros.nodes.launch import run_team_processes

from test_ros_team import assert_matches_engine  # noqa: I100 (test helper)

pytestmark = [pytest.mark.slow]
TINY = ModelParams().with_overrides(dict(episodes=2, max_iterations=60))


def _ip(*args, ns=None):
    cmd = ["ip", *(["netns", "exec", ns, "ip"] if ns else []), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=20)


@pytest.fixture
def netns(ros_env):
    """(namespace, host address, namespace address, host-side veth) for this test."""
    if shutil.which("ip") is None:
        pytest.skip("no 'ip' command (iproute2): cannot create a network namespace")
    tag = f"{os.getpid() % 100000}"
    ns, host_if, ns_if = f"bpns{tag}", f"bph{tag}", f"bpn{tag}"
    octet = int(ros_env["ROS_DOMAIN_ID"])     # leased: unique among concurrent runs here
    host_ip, ns_ip = f"169.254.{octet}.1", f"169.254.{octet}.2"
    r = _ip("netns", "add", ns)
    if r.returncode != 0:
        print(f"skipping: cannot create a network namespace: {r.stderr.strip()}")
        pytest.skip(f"cannot create a network namespace ({r.stderr.strip()})")
    try:
        steps = [((("link", "add", host_if, "type", "veth", "peer", "name", ns_if)), None),
                 (("link", "set", ns_if, "netns", ns), None),
                 (("addr", "add", f"{host_ip}/30", "dev", host_if), None),
                 (("link", "set", host_if, "up"), None),
                 (("addr", "add", f"{ns_ip}/30", "dev", ns_if), ns),
                 (("link", "set", ns_if, "up"), ns),
                 (("link", "set", "lo", "up"), ns)]
        for args, where in steps:
            r = _ip(*args, ns=where)
            assert r.returncode == 0, f"ip {' '.join(args)}: {r.stderr}"
        yield ns, host_ip, ns_ip, host_if
    finally:
        _ip("link", "del", host_if)           # removes the peer too
        _ip("netns", "del", ns)


def _bytes(interface):
    with open(f"/sys/class/net/{interface}/statistics/rx_bytes") as f:
        rx = int(f.read())
    with open(f"/sys/class/net/{interface}/statistics/tx_bytes") as f:
        return rx + int(f.read())


def test_learner_in_another_network_namespace_equals_train(netns, ros_env, monkeypatch,
                                                           tmp_path):
    ns, host_ip, ns_ip, host_if = netns
    # this process (the monitor) and every child here reach the namespace via its address
    for k, v in (("ROS_STATIC_PEERS", ns_ip), ("FASTDDS_BUILTIN_TRANSPORTS", "UDPv4")):
        monkeypatch.setenv(k, v)
    monkeypatch.delenv("ROS_AUTOMATIC_DISCOVERY_RANGE", raising=False)   # the default

    def wrap(k, cmd):   # learner 2 runs "on the other host", peering back with this one
        if k != 2:
            return cmd
        return ["ip", "netns", "exec", ns, "env", f"ROS_STATIC_PEERS={host_ip}", *cmd]

    before = _bytes(host_if)
    run = run_team_processes(TINY, "cooperative", trials=1, timeout=240, log_dir=str(tmp_path),
                             domain_id=int(ros_env["ROS_DOMAIN_ID"]), wrap=wrap)
    assert_matches_engine(run, TINY, "cooperative", 1)
    # learner 2's Q-table snapshots (384 KiB each) and its lockstep traffic crossed the veth
    assert _bytes(host_if) - before > 3 * 8192 * 6 * 8
    log = (tmp_path / "learner_2.log").read_text()
    assert "ready" in log
