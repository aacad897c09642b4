"""rosbag2-compatible (ROS 2 Jazzy, MCAP storage) bag writing and robust reading.

No rclpy import at module level: rclpy is imported lazily, only by
:func:`deserialize` / :meth:`BagWriter.write_message`.

    from boxpush_ros.bag import BagWriter, BagReader, deserialize

    with BagWriter("/tmp/run1") as bag:
        bag.add_topic("/pose", "geometry_msgs/msg/PoseStamped")
        bag.write("/pose", cdr_bytes, log_time_ns)

    with BagReader("/tmp/run1") as bag:          # or a bare .mcap file
        bag.topics, bag.message_count, bag.custom_data
        for topic, type_name, data, t_ns in bag.messages(["/pose"]):
            msg = deserialize(type_name, data)

Writing: writer.py (bag directory, metadata.yaml) over mcap_writer.py (chunked MCAP).
Reading: reader.py (``BagReader``; why a reader of our own is in its docstring) over
bag_dir.py, mcap_file.py, mcap_index.py, mcap_recovery.py, mcap_format.py;
messages.py deserialises.
"""

from .errors import BagError, BagExistsError
from .metadata import (
    METADATA_VERSION,
    RECORDED_DEFAULT_QOS,
    build_bag_metadata,
    dump_metadata_yaml,
    qos_profile_to_dict,
    qos_profiles_from_yaml,
    qos_profiles_yaml,
)
from .messages import deserialize, get_message_class
from .reader import BagMessage, BagReader, TopicInfo
from .schema import (
    MSG_SEPARATOR,
    full_message_definition,
    message_definition,
    normalize_type_name,
    type_description_hash,
)
from .writer import DEFAULT_CHUNK_SIZE, BagWriter

__all__ = [
    "BagError",
    "BagExistsError",
    "BagMessage",
    "BagReader",
    "BagWriter",
    "DEFAULT_CHUNK_SIZE",
    "METADATA_VERSION",
    "MSG_SEPARATOR",
    "RECORDED_DEFAULT_QOS",
    "TopicInfo",
    "build_bag_metadata",
    "deserialize",
    "dump_metadata_yaml",
    "full_message_definition",
    "get_message_class",
    "message_definition",
    "normalize_type_name",
    "qos_profile_to_dict",
    "qos_profiles_from_yaml",
    "qos_profiles_yaml",
    "type_description_hash",
]
