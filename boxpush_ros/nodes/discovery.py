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
# A node that finds it was stopped for REJOIN_FRACTION of the lease or more creates a new
# participant (nodes/runner.py, "rejoin"), which every peer discovers afresh.
LEASE_DURATION_S = 120
# BOXPUSH_DDS_LEASE=SECONDS sets it (tests use a short one); read by every node and the
# launcher (the profile below and the nodes' rejoin threshold).
LEASE_VAR = "BOXPUSH_DDS_LEASE"
# at least 4 announcement periods: a lease must outlast a few lost announcements, and the
# rejoin threshold (REJOIN_FRACTION of it) must stay below the lease minus one period
MIN_LEASE_S = 2.0
MAX_LEASE_S = 86400.0
REJOIN_FRACTION = 0.75
_PROFILE = """<?xml version="1.0" encoding="UTF-8"?>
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
          <leaseDuration><sec>{lease_sec}</sec><nanosec>{lease_nanosec}</nanosec></leaseDuration>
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


def fastdds_profile(lease_s: float = LEASE_DURATION_S) -> str:
    """The profiles file's text with a participant lease of ``lease_s`` seconds."""
    ns = int(round(lease_s * 1e9))
    return _PROFILE.format(
        INITIAL_ANNOUNCEMENTS=INITIAL_ANNOUNCEMENTS, ANNOUNCEMENT_PERIOD_NS=ANNOUNCEMENT_PERIOD_NS,
        INITIAL_ANNOUNCEMENT_PERIOD_NS=INITIAL_ANNOUNCEMENT_PERIOD_NS,
        HEARTBEAT_PERIOD_NS=HEARTBEAT_PERIOD_NS, lease_sec=ns // 10**9,
        lease_nanosec=ns % 10**9)


FASTDDS_PROFILE = fastdds_profile()


def lease_seconds(env) -> float:
    """The participant lease (``BOXPUSH_DDS_LEASE`` in ``env``, else
    :data:`LEASE_DURATION_S`); ValueError with one line on a bad value."""
    text = (env.get(LEASE_VAR) or "").strip()
    if not text:
        return float(LEASE_DURATION_S)
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not MIN_LEASE_S <= value <= MAX_LEASE_S:     # (also NaN)
        raise ValueError(f"{LEASE_VAR}='{text}': the DDS participant lease must be a number "
                         f"of seconds from {MIN_LEASE_S:g} to {MAX_LEASE_S:g}")
    return value


def rejoin_after(env) -> float:
    """Seconds of its own stall after which a node creates a new DDS participant: its
    peers may have dropped it (they keep a silent participant for the lease, counted
    from its last announcement, at most one announcement period before the stop)."""
    return REJOIN_FRACTION * lease_seconds(env)


def apply_discovery_defaults(env) -> None:
    """Set the discovery range to localhost in ``env`` (os.environ or a dict) unless the
    user chose one; ROS_STATIC_PEERS is left as it is.  With Fast DDS and no profiles file
    of the user's, name the file of :func:`fastdds_profile` with the lease of
    :func:`lease_seconds` (must happen before rclpy.init; ValueError on a bad lease)."""
    if not env.get(RANGE):
        env[RANGE] = DEFAULT_RANGE
    rmw = env.get("RMW_IMPLEMENTATION") or "rmw_fastrtps_cpp"
    if rmw.startswith("rmw_fastrtps") and not any(env.get(v) for v in PROFILE_VARS):
        path = fastdds_profile_file(fastdds_profile(lease_seconds(env)))
        if path:
            env[PROFILE_VARS[0]] = path


def fastdds_profile_file(text: str = FASTDDS_PROFILE) -> str | None:
    """``text`` (a profiles file) in a file of the temp dir named by its hash (written
    once, atomically); None if it cannot be written (then Fast DDS keeps its defaults)."""
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    path = os.path.join(tempfile.gettempdir(), f"boxpush_ros_fastdds_{digest}.xml")
    if os.path.exists(path):
        return path
    tmp = f"{path}.{os.getpid()}.tmp"
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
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
