"""Dropped-message counts of a node, on ``/boxpush/status`` and in its log.

Every world_sim and learner counts the messages it drops (stale, duplicate, foreign,
malformed, unknown robot, ...).  :class:`DropReport` publishes those counts as JSON
(``{"node": ..., "dropped": {...}, "final": false}``, msg_docs/status.md) once a
second when they changed and once more, ``final``, when the node stops; it logs them
whenever they changed, so they show while a run is waiting, not only at its end.  The
team monitor collects them (run.json ``dropped``).
"""

from __future__ import annotations

import json

from rclpy.duration import Duration
from std_msgs.msg import String

from ..team import protocol as P
from . import qos


def status_json(node: str, dropped: dict, final: bool) -> str:
    return json.dumps({"node": node, "dropped": {k: int(v) for k, v in dropped.items()},
                       "final": bool(final)}, sort_keys=True)


def parse_status(text: str):
    """(node, dropped counts, final) of a status message, or None if it is not one."""
    try:
        doc = json.loads(text)
        node, dropped, final = doc["node"], doc["dropped"], doc["final"]
        if not isinstance(node, str) or not isinstance(dropped, dict) \
                or not all(isinstance(k, str) and isinstance(v, int) and not isinstance(v, bool)
                           for k, v in dropped.items()):
            return None
        return node, dropped, bool(final)
    except (ValueError, TypeError, KeyError):
        return None


def dropped_text(dropped: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(dropped.items()) if v) or "none"


class DropReport:
    """Publishes and logs ``counts`` (a Counter the node keeps) for ``node``."""

    def __init__(self, node, counts, period: float = 1.0):
        self.node, self.counts = node, counts
        self.name = node.get_name()
        self.pub = node.create_publisher(String, P.STATUS_TOPIC, qos.LATCHED_QOS)
        self.sent = None
        self.closed = False
        self.timer = node.create_timer(period, self.publish)

    def publish(self, final: bool = False):
        now = {k: v for k, v in self.counts.items() if v}
        if now == self.sent and not final:
            return
        if now and now != self.sent and not final:
            self.node.get_logger().warn(f"dropped so far: {dropped_text(now)}")
        self.sent = now
        self.pub.publish(String(data=status_json(self.name, now, final)))

    def close(self) -> str:
        """The final report (published and acknowledged if the context is still up);
        returns the counts as text for the node's last log line."""
        text = dropped_text(self.counts)
        if not self.closed:
            self.closed = True
            self.timer.cancel()
            try:
                self.publish(final=True)
                self.pub.wait_for_all_acked(Duration(seconds=2))
            except Exception:  # noqa: BLE001 - the context is gone (Ctrl-C): log only
                pass
        return text
