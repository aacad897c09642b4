"""The start handshake of a team, one implementation for every team's nodes.

A lockstep message lost before its reader is matched would stall the team, so nobody
starts early (msg_docs/step_protocol.md section 1, msg_docs/ready.md):

* a learner announces ``ready`` (latched; the stamp is its identity) once each of its
  publishers sees its readers and each of its subscriptions its writer, and it knows
  its peers' identities: :func:`endpoints_matched`, :func:`announce_ready`;
* the world starts once every robot announced itself and its step and episode
  publishers see their readers: :func:`ready_identity`, :func:`learners_matched`.

The single-trial nodes (world_sim.py, learner.py) and the trial-batched ones (batch.py)
call these same functions with their own endpoints.
"""

from __future__ import annotations

from std_msgs.msg import Header

from ..team import protocol as P
from ..team.integrity import header_payload, open_frame, signed_frame


def endpoints_matched(readers=(), writers=()) -> bool:
    """Every ``(publisher, n)`` of ``readers`` has at least n subscriptions matched and
    every ``(subscription, n)`` of ``writers`` at least n publishers."""
    return (all(pub.get_subscription_count() >= n for pub, n in readers)
            and all(sub.get_publisher_count() >= n for sub, n in writers))


def announce_ready(node, ready_pub, robot_id: int, identity: int, timer, what: str,
                   key=None) -> None:
    """Publish this learner's ``ready`` (frame ``robot_<i>``, with the team ``key``'s MAC
    when it has one; stamp = its identity), stop the readiness timer and log it
    (``what``: the robot, as the node names it)."""
    msg = Header()
    msg.stamp.sec, msg.stamp.nanosec = P.split_stamp(identity)
    msg.frame_id = signed_frame(key, P.robot_topic(robot_id, "ready"), P.robot_frame(robot_id),
                                header_payload(msg.stamp.sec, msg.stamp.nanosec))
    ready_pub.publish(msg)
    timer.cancel()
    node.get_logger().info(f"{what} ready")


def ready_identity(robot: int, msg: Header, key=None):
    """(the identity a ``ready`` of ``robot``'s topic announces, None), or (None, the
    drop counter) when the message is not that robot's: ``forged`` (the team ``key``'s
    MAC missing or wrong), ``foreign`` (a wrong frame or an invalid stamp)."""
    frame, bad = open_frame(key, P.robot_topic(robot, "ready"), msg.frame_id,
                            header_payload(msg.stamp.sec, msg.stamp.nanosec))
    if bad:
        return None, bad
    identity = P.stamp_ns(msg.stamp.sec, msg.stamp.nanosec)
    if P.parse_robot_frame(frame) != robot or not P.valid_identity(identity):
        return None, "foreign"
    return float(identity), None


def learners_matched(node, observers: int) -> bool:
    """The world's side: every robot ready (``node.ready_robots``), the step record's
    readers (one per robot) and the episode topic's ``observers`` matched."""
    return len(node.ready_robots) >= node.n_robots and endpoints_matched(
        readers=[(node.step_pub, node.n_robots), (node.episode_pub, observers)])
