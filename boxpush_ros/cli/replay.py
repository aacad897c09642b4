"""``replay``: publish a bag's messages back on their topics, for live tools.

    ros2 run boxpush_ros replay runs/ros/bags/cooperative --rate 2
    ros2 run boxpush_ros replay BAG --fast --topics /boxpush/box_pose /boxpush/scene

Original timing by default (log-time gaps, scaled by ``--rate``), or as fast as
possible with ``--fast``.  A bag world_sim recorded has simulated time as its log time
(``tick_period``, 0.1 s, per tick: ``--rate 1`` plays 10 ticks/s); a recorder bag has
the receipt time.  Serialized bytes are published as they were recorded,
with each boxpush topic's contract QoS (transient-local topics stay latched for
late subscribers such as Foxglove).
"""

from __future__ import annotations

import math
import os
import sys
import time

from .common import CliError, Parser, run_cli

PROG = "replay"


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Publish a recorded bag back on its topics.")
    p.add_argument("bag", help="bag directory (metadata.yaml + .mcap) or .mcap file")
    timing = p.add_mutually_exclusive_group()
    timing.add_argument("--rate", type=float, default=1.0, help="speed factor (default: 1)")
    timing.add_argument("--fast", action="store_true", help="as fast as possible")
    p.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    p.add_argument("--trial", type=int, metavar="N",
                   help="a trial-batched bag: play trial N as a single-trial world would "
                        "have published it, tool topics included (see `extract`)")
    p.add_argument("--wait-subscribers", type=int, default=0, metavar="N",
                   help="before publishing, wait (up to --wait-timeout) until every replayed "
                        "topic has N subscribers")
    p.add_argument("--wait-timeout", type=float, default=10.0, help="seconds (default: 10)")
    p.add_argument("--quiet", action="store_true")
    return p


def topic_qos(name: str):
    """The contract QoS of a boxpush topic (else reliable), with KEEP_ALL history.

    Keep-all makes a fast replay wait for slow reliable readers instead of
    overwriting samples they have not taken yet.
    """
    import copy

    from rclpy.qos import HistoryPolicy, QoSProfile

    from ..nodes import qos
    from ..team.protocol import team_topics
    topics = team_topics(3)
    profile = copy.copy(getattr(qos, topics[name][1])) if name in topics else QoSProfile(depth=100)
    if profile.durability != qos.LATCHED_QOS.durability:
        profile.history = HistoryPolicy.KEEP_ALL
    return profile


def message_class(type_name: str, required: bool = True):
    """The rclpy class of ``type_name``; not installed: CliError, or None if not required."""
    from ..bag import get_message_class
    try:
        return get_message_class(type_name)
    except ValueError as e:
        if not required:
            return None
        raise CliError(str(e)) from None


def replay(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if not (math.isfinite(args.rate) and args.rate > 0):
        raise CliError(f"--rate must be a finite number > 0, got {args.rate}")
    if args.wait_subscribers < 0:
        raise CliError(f"--wait-subscribers must be >= 0, got {args.wait_subscribers}")
    if not (math.isfinite(args.wait_timeout) and args.wait_timeout >= 0):
        raise CliError(f"--wait-timeout must be a finite number >= 0, got {args.wait_timeout}")
    from ..bag import BagError, BagReader
    if args.trial is not None:
        from .extract import open_view, view_messages
        view = open_view(args.bag, args.trial)
        types = view.topic_types
        stream = view_messages(view)
    else:
        try:
            reader = BagReader(args.bag)
            types = reader.topic_types
        except BagError as e:
            raise CliError(str(e)) from None
        stream = None       # read once the topics are known (a filtered read skips chunks)
    wanted = args.topics or list(types)
    missing = [t for t in wanted if t not in types]
    if missing:
        raise CliError(f"{args.bag}: no topic {', '.join(missing)} (has: {', '.join(types)})")
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from ..nodes.discovery import apply_discovery_defaults
    try:
        apply_discovery_defaults(os.environ)
    except ValueError as e:     # a bad BOXPUSH_DDS_LEASE
        raise CliError(str(e)) from None
    # no rclpy signal handlers: Ctrl-C / SIGTERM raise KeyboardInterrupt here (run_cli),
    # between two publishes, and the replay closes cleanly with exit 0 (its normal stop)
    from rclpy.signals import SignalHandlerOptions
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("replay")
    count = 0
    try:
        # Without --topics, topics whose type is not installed (e.g. /tf: tf2_msgs is not
        # in the ROS wheels; foxglove_bridge derives it from /boxpush/step) are skipped.
        classes = {t: message_class(types[t], required=bool(args.topics)) for t in wanted}
        skipped = [t for t, c in classes.items() if c is None]
        if skipped and not args.quiet:
            print(f"{PROG}: skipping {', '.join(skipped)} (message type not installed)",
                  file=sys.stderr)
        wanted = [t for t in wanted if classes[t] is not None]
        pubs = {t: node.create_publisher(classes[t], t, topic_qos(t)) for t in wanted}
        if args.wait_subscribers:
            end = time.monotonic() + args.wait_timeout
            while time.monotonic() < end and any(
                    p.get_subscription_count() < args.wait_subscribers for p in pubs.values()):
                time.sleep(0.02)
        if stream is None:
            stream = ((m.topic, m.log_time_ns, m.data) for m in reader.messages(topics=wanted))
        t_wall = time.monotonic()
        t_bag = None
        for topic, log_time, data in stream:
            if topic not in pubs:
                continue
            if not args.fast:
                t_bag = log_time if t_bag is None else t_bag
                delay = (log_time - t_bag) / 1e9 / args.rate - (time.monotonic() - t_wall)
                if delay > 0:
                    time.sleep(delay)
            pubs[topic].publish(bytes(data))   # serialized: published as recorded
            count += 1
        for p in pubs.values():
            p.wait_for_all_acked(rclpy.duration.Duration(seconds=5))
        if not args.quiet:
            print(f"{PROG}: published {count} messages on {len(pubs)} topics", file=sys.stderr)
        return 0
    except BagError as e:
        raise CliError(str(e)) from None
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def main(argv=None) -> int:
    return run_cli(replay, argv, PROG)


if __name__ == "__main__":
    sys.exit(main())
