"""The start handshake of a team, one implementation for every team's nodes.

A lockstep message lost before its reader is matched would stall the team, so nobody
starts early (msg_docs/step_protocol.md section 1, msg_docs/ready.md):

* a learner announces ``ready`` (latched; the stamp is its identity) once each of its
  publishers sees its readers and each of its subscriptions its writer, and it knows
  its peers' identities: :func:`endpoints_matched`, :func:`announce_ready`;
* the world starts once every robot announced itself and its step and episode
  publishers see their readers: :func:`ready_identity`, :func:`learners_matched`.

The single-trial nodes (world_sim.py, learner.py) and the trial-batched ones (batch.py)
call these same functions with their own endpoints, and describe what their DDS sees of
those endpoints in their waiting and giving-up lines with :func:`world_graph_text`,
:func:`waiting_line` and :func:`learner_graph_text`; a learner not ready yet says what it
still waits for with :func:`unmatched_text` and :func:`not_ready_line`.
"""

from __future__ import annotations

from std_msgs.msg import Header

from ..team import protocol as P
from ..team.integrity import header_payload, open_frame, signed_frame

NOT_READY_LOG_S = 5.0      # a learner not ready yet says what it waits for this often


def endpoints_matched(readers=(), writers=()) -> bool:
    """Every ``(publisher, n)`` of ``readers`` has at least n subscriptions matched and
    every ``(subscription, n)`` of ``writers`` at least n publishers."""
    return (all(pub.get_subscription_count() >= n for pub, n in readers)
            and all(sub.get_publisher_count() >= n for sub, n in writers))


def unmatched_text(readers=(), writers=()) -> list[str]:
    """What :func:`endpoints_matched` of the same ``readers`` and ``writers`` still
    misses, one text per endpoint: its topic and the readers / writers its DDS sees of
    those it needs (``/boxpush/step 0/1 writer(s)``)."""
    return ([f"{pub.topic_name} {pub.get_subscription_count()}/{n} reader(s)"
             for pub, n in readers if pub.get_subscription_count() < n]
            + [f"{sub.topic_name} {sub.get_publisher_count()}/{n} writer(s)"
               for sub, n in writers if sub.get_publisher_count() < n])


def not_ready_line(what: str, waited: float, endpoints: dict, peers_unknown, graph: str) -> str:
    """A learner's line while it is not ready yet, K = 1 and batched (``what``: the robot
    as the node names it; every :data:`NOT_READY_LOG_S`, and in its giving-up line): what
    it still waits for -- each endpoint of ``endpoints`` (:func:`endpoints_matched`'s
    arguments) not matched yet (:func:`unmatched_text`) and the peers whose identity it
    has not had (``peers_unknown``) -- and what its DDS sees (``graph``,
    :func:`learner_graph_text`)."""
    missing = unmatched_text(**endpoints)
    if peers_unknown:
        missing.append(f"the progress (identity) of robot(s) {sorted(peers_unknown)}")
    return (f"{what} not ready after {waited:.0f} s: waiting for "
            f"{'; '.join(missing) or 'nothing (ready at the next check)'}; {graph}")


def world_graph_text(node, step_pub, cmd_topics) -> str:
    """Which learners' lockstep endpoints a world's DDS sees now: its step record's
    readers and each robot's command writers (``cmd_topics``, in robot order)."""
    cmd = [node.count_publishers(topic) for topic in cmd_topics]
    return f"{step_pub.get_subscription_count()} step reader(s), cmd writers per robot {cmd}"


def waiting_line(tick: int, missing, stalled: float, every: float | None, graph: str) -> str:
    """A world's line while it waits for commands and re-sends its step records (every
    ``every`` seconds after a rejoin or a replay, None: every step_timeout), K = 1 and
    batched: what it waits for, and what its DDS sees (``graph``, world_graph_text)."""
    how = "" if every is None else f" every {every:g} s"
    return (f"tick {tick}: still waiting for robot(s) {missing} ({stalled:.1f} s; "
            f"re-sending the step records{how}; {graph})")


def learner_graph_text(step_sub, cmd_pub, delta_pub, peers, peer_subs) -> str:
    """Which of its lockstep peers' endpoints a learner's DDS sees now: the world's step
    writer, its command and Q-delta readers, each peer's Q-delta writer (``peers``, their
    subscriptions ``peer_subs``)."""
    text = ", ".join(f"{j}: {sub.get_publisher_count()}" for j, sub in zip(peers, peer_subs))
    return (f"sees {step_sub.get_publisher_count()} step writer(s), "
            f"{cmd_pub.get_subscription_count()} cmd reader(s), "
            f"{delta_pub.get_subscription_count()} q_delta reader(s)"
            + (f", q_delta writers of robots {{{text}}}" if text else ""))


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


def take_restarted(node):
    """The world's restarted robots (new identities, ``node.restarted``) whose replay can
    start now: every learner's step reader and each of theirs ``restore`` reader is
    matched here (a ``ready`` says it sees our writers, not that ours see its readers).
    Then they are taken out of ``node.restarted``, planned together (msg_docs/
    recovery.md, "Several learners lost at once"): (robots, the log's "robots 0, 2
    restarted (new identity)"); else None.  The K = 1 and the batched world call it."""
    if not node.restarted or node.step_pub.get_subscription_count() < node.n_robots \
            or any(node.restore_pubs[r].get_subscription_count() < 1 for r in node.restarted):
        return None
    robots = sorted(node.restarted)
    node.restarted.clear()
    return robots, (f"robot{'s' if len(robots) > 1 else ''} {', '.join(map(str, robots))} "
                    "restarted (new identity)")


def handed_back_text(hand, robots) -> str:
    """A replay's hand-backs [(robot, trial, payload)] in the world's log line."""
    others = sorted({r for r, _t, _d in hand} - set(robots))
    return (f"{len(hand)} snapshot(s) handed back"
            + (f", to robot(s) {others} too" if others else ""))
