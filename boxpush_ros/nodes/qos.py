"""QoS of the boxpush topics (msg_docs/ lists them per topic).

Writers and readers of a topic use different depths (depth is not part of QoS
matching).  A writer's history holds only its own samples, of which a lockstep member
has a few unacknowledged at a time: the writer profiles' depths suffice.  A reader's
history is one queue per topic (the topics have no keys) shared by every writer of the
topic, so another participant's junk can push the team's samples out of it before the
reader's callback takes them.  The readers of the team's topics therefore keep
``READER_DEPTH`` samples: more than a burst of 1,000 junk messages per second on the
topic for 10 s (10,000) can push through, even while the reader takes none
(msg_docs/recovery.md, "Junk traffic and history depth").
"""

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# Readers' history depth: twice the 10,000 samples of a 10 s burst at 1,000/s.  It is a
# bound, not an allocation: a reader that keeps up holds a few samples.
READER_DEPTH = 20000

# Lockstep traffic: nothing may be lost, and only a few messages are ever in flight.
STEP_QOS = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
# Late joiners get the latest value (scene, readiness, last Q-table snapshot).
LATCHED_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Episode summaries: every one kept for late subscribers (monitor, recorder).
EPISODE_QOS = QoSProfile(depth=10000, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# As rclcpp::ClockQoS.
CLOCK_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                       reliability=ReliabilityPolicy.BEST_EFFORT,
                       durability=DurabilityPolicy.VOLATILE)
# The world's hand-back of a restarted learner's episode-start snapshot (one 384 KiB
# message, sent when that learner announces itself).
RESTORE_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)


def reader(profile: QoSProfile, depth: int = READER_DEPTH) -> QoSProfile:
    """The reader's side of ``profile``: the same policies, a deep history."""
    return QoSProfile(**{**{k: getattr(profile, k) for k in
                            ("history", "reliability", "durability")}, "depth": depth})


STEP_READER_QOS = reader(STEP_QOS)
LATCHED_READER_QOS = reader(LATCHED_QOS)
RESTORE_READER_QOS = reader(RESTORE_QOS)
EPISODE_READER_QOS = reader(EPISODE_QOS)
