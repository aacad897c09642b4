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
import sys

import pytest

from boxpush_ros.core.params import ModelParams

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
                 (("link", "set", "lo", "up"), ns),
                 # the "other host" reaches every address of this one through the veth
                 # (DDS announces all of a participant's interface addresses; the ones
                 # of eth0 etc. are this machine's own, delivered locally)
                 (("route", "add", "default", "via", host_ip), ns)]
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


TEAM_SCRIPT = """
import json, sys
import numpy as np
from boxpush_ros.core.params import ModelParams
from boxpush_ros.nodes.launch import run_team_processes
ns, host_ip, domain, log_dir, out = sys.argv[1:6]
params = ModelParams().with_overrides(dict(episodes=2, max_iterations=60))

def wrap(k, cmd):   # learner 2 runs "on the other host", peering back with this one
    if k != 2:
        return cmd
    return ["ip", "netns", "exec", ns, "env", "ROS_STATIC_PEERS=" + host_ip, *cmd]

run = run_team_processes(params, "cooperative", trials=1, timeout=240, log_dir=log_dir,
                         domain_id=int(domain), wrap=wrap)
np.savez(out, episodes=json.dumps(run.episodes),
         headers=json.dumps({i: h for i, (h, _t) in run.tables.items()}),
         **{f"table_{i}": t for i, (_h, t) in run.tables.items()})
"""


def test_learner_in_another_network_namespace_equals_train(netns, ros_env, tmp_path):
    """The team runs from a fresh process: Fast DDS reads FASTDDS_BUILTIN_TRANSPORTS once
    per process, so this one (whose earlier tests used the defaults) cannot host it."""
    import json

    import numpy as np

    from boxpush_ros.nodes.launch import TeamRun
    ns, host_ip, ns_ip, host_if = netns
    env = dict(ros_env, ROS_STATIC_PEERS=ns_ip, FASTDDS_BUILTIN_TRANSPORTS="UDPv4")
    env.pop("ROS_AUTOMATIC_DISCOVERY_RANGE", None)     # the default (LOCALHOST)
    out = tmp_path / "team.npz"
    before = _bytes(host_if)
    r = subprocess.run([sys.executable, "-c", TEAM_SCRIPT, ns, host_ip, env["ROS_DOMAIN_ID"],
                        str(tmp_path), str(out)], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    with np.load(out) as f:
        headers = {int(k): v for k, v in json.loads(str(f["headers"])).items()}
        run = TeamRun(json.loads(str(f["episodes"])),
                      {i: (headers[i], f[f"table_{i}"]) for i in headers}, 0.0, -1, 0.0)
    assert_matches_engine(run, TINY, "cooperative", 1)
    # learner 2's Q-table snapshots (384 KiB each) and its lockstep traffic crossed the veth
    assert _bytes(host_if) - before > 3 * 8192 * 6 * 8
    assert "ready" in (tmp_path / "learner_2.log").read_text()
