"""DDS discovery settings of every boxpush process (stdlib only).

Localhost-only discovery is the default, so that runs on one machine never meet other
machines' ROS graphs; a user who sets ``ROS_AUTOMATIC_DISCOVERY_RANGE`` (``SUBNET``,
``LOCALHOST``, ``OFF``, ``SYSTEM_DEFAULT``) or ``ROS_STATIC_PEERS`` (``host;host``)
keeps them: scripts/env.sh, the team launcher and every node apply the same rule.
With ``LOCALHOST`` and ``ROS_STATIC_PEERS`` a team spans machines (docs/ROS.md).
"""

from __future__ import annotations

RANGE = "ROS_AUTOMATIC_DISCOVERY_RANGE"
PEERS = "ROS_STATIC_PEERS"
DEFAULT_RANGE = "LOCALHOST"


def apply_discovery_defaults(env) -> None:
    """Set the discovery range to localhost in ``env`` (os.environ or a dict) unless the
    user chose one; ROS_STATIC_PEERS is left as it is."""
    if not env.get(RANGE):
        env[RANGE] = DEFAULT_RANGE


def discovery_env(env) -> dict:
    """A copy of ``env`` with the discovery defaults applied."""
    out = dict(env)
    apply_discovery_defaults(out)
    return out


def describe(env) -> str:
    """One line for logs: 'discovery LOCALHOST, static peers a;b'."""
    text = f"discovery {env.get(RANGE) or DEFAULT_RANGE}"
    return text + (f", static peers {env[PEERS]}" if env.get(PEERS) else "")
