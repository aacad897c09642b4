"""A world's own recording (``record:=``), for the single-trial and the batched world.

The world writes what it publishes (the same serialized bytes) and what it receives
from the learners into one rosbag2 bag (:class:`~boxpush_ros.bag.BagWriter`: MCAP, zstd
chunks), a fraction of a recorder process's cost.  One time base: a message's log and
publish time are the simulated time of the tick in which the world wrote it.
"""

from __future__ import annotations

import json

from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray

from ..bag import BagError, BagWriter
from . import qos


# the learners' traffic (commands and Q deltas): half a batched bag's bytes, which the
# analysis (analysis/bagdata.py) does not read
_TRAFFIC = ("cmd", "cmd_batch", "q_delta")


def chunk_group(topic: str) -> int:
    """The bag chunk group of a recorded topic: 1 for the learners' commands and deltas
    (chunks of their own, which the analysis then does not decompress), 0 for the rest."""
    return 1 if topic.rsplit("/", 1)[-1] in _TRAFFIC else 0


def open_world_bag(node, path: str, metadata: str, topics: dict, listen: dict,
                   record, background_chunks: bool = False) -> BagWriter:
    """The bag at ``path`` (appended to if it exists: a restarted world continues it),
    with ``metadata`` (a JSON object) as its custom_data and ``topics`` (name -> (type,
    QoS name in nodes/qos.py)) registered; for each topic of ``listen`` (name -> QoS
    profile) ``node`` subscribes (raw) and hands what arrives to ``record(topic, data)``.
    ``background_chunks``: the bag's chunks are compressed and written off the caller's
    thread (BagWriter). ValueError naming the parameter on a bad ``metadata`` or
    ``path``."""
    try:
        custom = json.loads(metadata)
        if not isinstance(custom, dict):
            raise ValueError
    except ValueError:
        raise ValueError("parameter 'record_metadata' must be a JSON object") from None
    try:
        bag = BagWriter(path, append=True, background_chunks=background_chunks, custom_data={
            k: v if isinstance(v, str) else json.dumps(v) for k, v in custom.items()})
    except (BagError, OSError) as e:
        raise ValueError(f"parameter 'record': {e}") from None
    for topic, (type_name, qos_name) in topics.items():
        bag.add_topic(topic, type_name, getattr(qos, qos_name), chunk_group=chunk_group(topic))
    listen_for_bag(node, listen, record)
    return bag


def listen_for_bag(node, listen: dict, record) -> None:
    """``node`` subscribes (raw) to each topic of ``listen`` (name -> QoS profile) and
    hands what arrives to ``record(topic, data)`` (also a rejoined world, whose bag stays
    open: nodes/runner.py)."""
    for topic, profile in listen.items():
        node.create_subscription(Float64MultiArray, topic,
                                 lambda data, topic=topic: record(topic, data), profile,
                                 raw=True)


def write_record(bag: BagWriter, topic: str, data, now_ns: int) -> None:
    """Serialized bytes (or an rclpy message, serialized here) into ``bag`` at ``now_ns``."""
    bag.write(topic, data if isinstance(data, bytes) else serialize_message(data), now_ns,
              now_ns)
