"""DDS discovery settings of every boxpush process (stdlib only).

Localhost-only discovery is the default, so that runs on one machine never meet other
machines' ROS graphs; a user who sets ``ROS_AUTOMATIC_DISCOVERY_RANGE`` (``SUBNET``,
``LOCALHOST``, ``OFF``, ``SYSTEM_DEFAULT``) or ``ROS_STATIC_PEERS`` (``host;host``)
keeps them: scripts/env.sh, the team launcher and every node apply the same rule.
With ``LOCALHOST`` and ``ROS_STATIC_PEERS`` a team spans machines (docs/ROS.md).

The same call gives Fast DDS a default writer profile (unless the user names a profiles
file of their own) whose heartbeat period is 50 ms instead of 3 s: a reliable writer's
``wait_for_all_acked`` -- how a node makes sure its last messages arrived before it
exits -- otherwise waits up to 3 s for the heartbeat that makes its readers acknowledge
(2.9 s of a tiny team run's teardown; bench/bench_startup.py), and a default participant
profile that announces a new participant 20 times at 50 ms (Fast DDS: 5 at 100 ms) and
then every 0.5 s (3 s): a team's processes start within a second of each other, and a
participant that had finished its initial announcements before a peer existed was found
by that peer only at its next periodic announcement, which delayed the team's first tick
by 1.3-2.9 s (0.07-0.9 s with this profile, same load; BENCHMARKS.md, start-up).
"""

from __future__ import annotations

import hashlib
import os
import tempfile

RANGE = "ROS_AUTOMATIC_DISCOVERY_RANGE"
PEERS = "ROS_STATIC_PEERS"
DEFAULT_RANGE = "LOCALHOST"
# Fast DDS 2.x reads the first, 3.x either
PROFILE_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
HEARTBEAT_PERIOD_NS = 50_000_000
# participant discovery (PDP): a new participant announces itself this many times at this
# period, then every ANNOUNCEMENT_PERIOD_NS (Fast DDS: 5 x 100 ms, then 3 s)
INITIAL_ANNOUNCEMENTS = 20
INITIAL_ANNOUNCEMENT_PERIOD_NS = 50_000_000
ANNOUNCEMENT_PERIOD_NS = 500_000_000
# How long peers keep a silent participant (Fast DDS default: 20 s).  A node stopped for
# longer (SIGSTOP, a network outage) is dropped by its peers, and Fast DDS then sometimes
# never rediscovers some of its links after it resumes (msg_docs/recovery.md, "Stalls":
# 9 of 68 60-s stall runs with the default lease).  The team's own liveness does not
# need DDS to notice a dead member (give_up_after, world_timeout, and a restarted
# member's new identity), so the lease is as long as the longest give-up: a stall the
# team waits out is one DDS waits out too, and the reliable writers repair what was lost.
LEASE_DURATION_S = 120
FASTDDS_PROFILE = f"""<?xml version="1.0" encoding="UTF-8"?>
<!-- boxpush_ros: default participant and DataWriter profiles (nodes/discovery.py) -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="boxpush_default_participant" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>{INITIAL_ANNOUNCEMENTS}</count>
            <period><sec>0</sec><nanosec>{INITIAL_ANNOUNCEMENT_PERIOD_NS}</nanosec></period>
          </initialAnnouncements>
          <leaseDuration><sec>{LEASE_DURATION_S}</sec><nanosec>0</nanosec></leaseDuration>
          <leaseAnnouncement><sec>0</sec><nanosec>{ANNOUNCEMENT_PERIOD_NS}</nanosec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
  <data_writer profile_name="boxpush_default_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>{HEARTBEAT_PERIOD_NS}</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
"""


def apply_discovery_defaults(env) -> None:
    """Set the discovery range to localhost in ``env`` (os.environ or a dict) unless the
    user chose one; ROS_STATIC_PEERS is left as it is.  With Fast DDS and no profiles file
    of the user's, name :data:`FASTDDS_PROFILE`'s file (must happen before rclpy.init)."""
    if not env.get(RANGE):
        env[RANGE] = DEFAULT_RANGE
    rmw = env.get("RMW_IMPLEMENTATION") or "rmw_fastrtps_cpp"
    if rmw.startswith("rmw_fastrtps") and not any(env.get(v) for v in PROFILE_VARS):
        path = fastdds_profile_file()
        if path:
            env[PROFILE_VARS[0]] = path


def fastdds_profile_file() -> str | None:
    """:data:`FASTDDS_PROFILE` in a file of the temp dir named by its hash (written once,
    atomically); None if it cannot be written (then Fast DDS keeps its defaults)."""
    digest = hashlib.sha256(FASTDDS_PROFILE.encode()).hexdigest()[:16]
    path = os.path.join(tempfile.gettempdir(), f"boxpush_ros_fastdds_{digest}.xml")
    if os.path.exists(path):
        return path
    tmp = f"{path}.{os.getpid()}.tmp"
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(FASTDDS_PROFILE)
        os.replace(tmp, path)
    except OSError:
        return None
    return path


def discovery_env(env) -> dict:
    """A copy of ``env`` with the discovery defaults applied."""
    out = dict(env)
    apply_discovery_defaults(out)
    return out


def describe(env) -> str:
    """One line for logs: 'discovery LOCALHOST, static peers a;b'."""
    text = f"discovery {env.get(RANGE) or DEFAULT_RANGE}"
    return text + (f", static peers {env[PEERS]}" if env.get(PEERS) else "")
