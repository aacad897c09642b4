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
ns, host_ip, domain, log_dir, out, episodes, iterations = sys.argv[1:8]
params = ModelParams().with_overrides(dict(episodes=episodes, max_iterations=iterations))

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


def _start_team(netns, ros_env, tmp_path, params, extra_env=()):
    """The team, learner 2 in ``netns``, from a fresh process: Fast DDS reads
    FASTDDS_BUILTIN_TRANSPORTS once per process, so this one (whose earlier tests used
    the defaults) cannot host it."""
    ns, host_ip, ns_ip, _host_if = netns
    env = dict(ros_env, ROS_STATIC_PEERS=ns_ip, FASTDDS_BUILTIN_TRANSPORTS="UDPv4",
               **dict(extra_env))
    env.pop("ROS_AUTOMATIC_DISCOVERY_RANGE", None)     # the default (LOCALHOST)
    return subprocess.Popen([sys.executable, "-c", TEAM_SCRIPT, ns, host_ip,
                             env["ROS_DOMAIN_ID"], str(tmp_path), str(tmp_path / "team.npz"),
                             str(params.episodes), str(params.max_iterations)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish_team(team, tmp_path, timeout=300):
    """The team's TeamRun once its process ended (exit 0 asserted)."""
    import json

    import numpy as np

    from boxpush_ros.nodes.launch import TeamRun
    _out, err = team.communicate(timeout=timeout)
    assert team.returncode == 0, err[-3000:]
    with np.load(tmp_path / "team.npz") as f:
        headers = {int(k): v for k, v in json.loads(str(f["headers"])).items()}
        return TeamRun(json.loads(str(f["episodes"])),
                       {i: (headers[i], f[f"table_{i}"]) for i in headers}, 0.0, -1, 0.0)


def test_learner_in_another_network_namespace_equals_train(netns, ros_env, tmp_path):
    _ns, _host_ip, _ns_ip, host_if = netns
    before = _bytes(host_if)
    team = _start_team(netns, ros_env, tmp_path, TINY)
    assert_matches_engine(_finish_team(team, tmp_path), TINY, "cooperative", 1)
    # learner 2's Q-table snapshots (384 KiB each) and its lockstep traffic crossed the veth
    assert _bytes(host_if) - before > 3 * 8192 * 6 * 8
    assert "ready" in (tmp_path / "learner_2.log").read_text()


OUTAGE_RUN = ModelParams().with_overrides(dict(episodes=30, max_iterations=400))


@pytest.mark.parametrize("outage_s, lease_s", [(15, 5)], ids=["15s_past_a_5s_lease"])
def test_network_outage_of_a_learner_recovers_exactly(netns, ros_env, tmp_path, outage_s,
                                                      lease_s):
    """A network outage (issue 9 s1, "Stalls"): learner 2's link, the veth, goes down
    while the team runs and comes back after ``outage_s``, past the DDS lease
    (``BOXPUSH_DDS_LEASE``): the peers drop learner 2 and rediscover it when the link
    is back.  No clock jumps here, so no node rejoins (nodes/runner.py StallWatch).  The
    results equal train's.  (A 60 s outage within the default 120 s lease recovered
    exactly too, run by hand with ``(60, None)`` here; it is left out of the suite for
    its minute: the 60 s SIGSTOP tests cover a stop within the lease.)"""
    import glob
    import time
    _ns, _host_ip, _ns_ip, host_if = netns
    team = _start_team(netns, ros_env, tmp_path, OUTAGE_RUN,
                       {"BOXPUSH_DDS_LEASE": str(lease_s)} if lease_s else {})
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and team.poll() is None:
            logs = glob.glob(str(tmp_path / "world_sim*.log"))
            if logs and "all learners ready" in open(logs[0]).read():
                break
            time.sleep(0.1)
        assert team.poll() is None, "the team ended before the outage"
        assert _ip("link", "set", host_if, "down").returncode == 0
        time.sleep(outage_s)
        assert team.poll() is None, "the team ended during the outage"
        assert _ip("link", "set", host_if, "up").returncode == 0
        run = _finish_team(team, tmp_path)
    finally:
        if team.poll() is None:
            team.kill()
    assert_matches_engine(run, OUTAGE_RUN, "cooperative", 1)
    world_log = open(glob.glob(str(tmp_path / "world_sim*.log"))[0]).read()
    assert "still waiting for robot(s) [2]" in world_log      # the outage stopped the team
