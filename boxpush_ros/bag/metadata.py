"""rosbag2 (Jazzy) bag metadata and QoS serialisation, without rclpy.

Formats mirrored (rosbag2 Jazzy, metadata version 9):

* ``metadata.yaml`` -- ``rosbag2_storage/include/rosbag2_storage/yaml.hpp``
  ``convert<BagMetadata>::encode``: top key ``rosbag2_bagfile_information``
  with, in this order, ``version, storage_identifier, duration{nanoseconds},
  starting_time{nanoseconds_since_epoch}, message_count,
  topics_with_message_count[{topic_metadata{name, type, serialization_format,
  offered_qos_profiles, type_description_hash}, message_count}],
  compression_format, compression_mode, relative_file_paths, files[{path,
  starting_time, duration, message_count}], custom_data, ros_distro``.
  From version 9 on, ``offered_qos_profiles`` inside metadata.yaml is a YAML
  *sequence of maps* (rosbag2 PR #1476; older versions stored a YAML string
  there, and Jazzy's decoder for v9 requires a sequence).
* MCAP channel metadata ``offered_qos_profiles`` -- still a YAML *string*:
  ``rosbag2_storage::serialize_rclcpp_qos_vector`` = ``YAML::Dump`` of that
  same sequence (``rosbag2_storage/src/rosbag2_storage/qos.cpp``), with policy
  names from ``rmw/qos_string_conversions`` (keep_last, reliable, volatile,
  automatic, ...) and durations as ``{sec, nsec}``.
"""

from __future__ import annotations

from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Union

import yaml

__all__ = [
    "METADATA_VERSION",
    "RECORDED_DEFAULT_QOS",
    "build_bag_metadata",
    "dump_metadata_yaml",
    "qos_profile_to_dict",
    "qos_profiles_from_yaml",
    "qos_profiles_yaml",
]

METADATA_VERSION = 9
_INFINITE_NS = 9223372036854775807  # RMW_DURATION_INFINITE

# rmw qos_string_conversions names, indexed by the rmw/rclpy enum integer.
_HISTORY = {0: "system_default", 1: "keep_last", 2: "keep_all", 3: "unknown"}
_RELIABILITY = {0: "system_default", 1: "reliable", 2: "best_effort", 3: "unknown",
                4: "best_available"}
_DURABILITY = {0: "system_default", 1: "transient_local", 2: "volatile", 3: "unknown",
               4: "best_available"}
# 2 = MANUAL_BY_NODE (deprecated, rmw has no string for it -> unknown)
_LIVELINESS = {0: "system_default", 1: "automatic", 2: "unknown", 3: "manual_by_topic",
               4: "unknown", 5: "best_available"}


def _rmw_time(ns: int) -> Dict[str, int]:
    ns = int(ns)
    if ns < 0:
        ns = 0
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


# What `ros2 bag record` (Jazzy, Fast DDS) stores for a publisher created with
# the default QoS: the graph API reports no history/depth and infinite durations.
RECORDED_DEFAULT_QOS: Dict[str, Any] = {
    "history": "unknown",
    "depth": 0,
    "reliability": "reliable",
    "durability": "volatile",
    "deadline": _rmw_time(_INFINITE_NS),
    "lifespan": _rmw_time(_INFINITE_NS),
    "liveliness": "automatic",
    "liveliness_lease_duration": _rmw_time(_INFINITE_NS),
    "avoid_ros_namespace_conventions": False,
}

_KEYS = ("history", "depth", "reliability", "durability", "deadline", "lifespan",
         "liveliness", "liveliness_lease_duration", "avoid_ros_namespace_conventions")


def _policy(value: Any, table: Mapping[int, str]) -> str:
    if isinstance(value, str):
        return value.strip().lower()
    name = getattr(value, "name", None)  # rclpy IntEnum (QoSHistoryPolicy.KEEP_LAST)
    if isinstance(name, str):
        name = name.lower()
        if name in table.values():
            return name
    try:
        return table.get(int(value), "unknown")
    except (TypeError, ValueError):
        return "unknown"


def _duration(value: Any) -> Dict[str, int]:
    if isinstance(value, Mapping):
        return {"sec": int(value.get("sec", 0)), "nsec": int(value.get("nsec", 0))}
    if hasattr(value, "nanoseconds"):  # rclpy.duration.Duration
        return _rmw_time(value.nanoseconds)
    if hasattr(value, "sec") and hasattr(value, "nanosec"):  # builtin_interfaces Duration
        return {"sec": int(value.sec), "nsec": int(value.nanosec)}
    if value is None:
        return {"sec": 0, "nsec": 0}
    return _rmw_time(int(value))  # plain integer nanoseconds


def qos_profile_to_dict(profile: Any) -> Dict[str, Any]:
    """One QoS profile (rclpy ``QoSProfile``, duck-typed, or a mapping) -> the
    ordered dict rosbag2 Jazzy serialises (``convert<Rosbag2QoS>::encode``)."""
    get = (lambda k, d=None: profile.get(k, d)) if isinstance(profile, Mapping) else (
        lambda k, d=None: getattr(profile, k, d))
    return {
        "history": _policy(get("history", 3), _HISTORY),
        "depth": int(get("depth", 0) or 0),
        "reliability": _policy(get("reliability", 3), _RELIABILITY),
        "durability": _policy(get("durability", 3), _DURABILITY),
        "deadline": _duration(get("deadline")),
        "lifespan": _duration(get("lifespan")),
        "liveliness": _policy(get("liveliness", 4), _LIVELINESS),
        "liveliness_lease_duration": _duration(get("liveliness_lease_duration")),
        "avoid_ros_namespace_conventions": bool(get("avoid_ros_namespace_conventions", False)),
    }


def _as_profile_list(profiles: Any) -> List[Dict[str, Any]]:
    if profiles is None:
        return [dict(RECORDED_DEFAULT_QOS)]
    if isinstance(profiles, str):
        return qos_profiles_from_yaml(profiles)
    if isinstance(profiles, Mapping) or hasattr(profiles, "reliability"):
        profiles = [profiles]
    return [qos_profile_to_dict(p) for p in profiles]


def qos_profiles_yaml(profiles: Any = None) -> str:
    """QoS profile(s) -> rosbag2's ``offered_qos_profiles`` YAML string, byte for
    byte what ``YAML::Dump`` of yaml-cpp produces in
    ``serialize_rclcpp_qos_vector`` (no trailing newline; ``[]`` when empty).

    ``profiles``: an rclpy ``QoSProfile`` (duck-typed), a mapping, a list of
    those, an existing YAML string (re-normalised), or ``None`` for the profile
    ``ros2 bag record`` stores for a default publisher."""
    items = _as_profile_list(profiles)
    if not items:
        return "[]"
    out: List[str] = []
    for p in items:
        lines = [f"- history: {p['history']}",
                 f"  depth: {p['depth']}",
                 f"  reliability: {p['reliability']}",
                 f"  durability: {p['durability']}"]
        for key in ("deadline", "lifespan"):
            lines += [f"  {key}:", f"    sec: {p[key]['sec']}", f"    nsec: {p[key]['nsec']}"]
        lines.append(f"  liveliness: {p['liveliness']}")
        lld = p["liveliness_lease_duration"]
        lines += ["  liveliness_lease_duration:", f"    sec: {lld['sec']}",
                  f"    nsec: {lld['nsec']}"]
        lines.append("  avoid_ros_namespace_conventions: "
                     + ("true" if p["avoid_ros_namespace_conventions"] else "false"))
        out.append("\n".join(lines))
    return "\n".join(out)


def qos_profiles_from_yaml(text: Union[str, Sequence, None]) -> List[Dict[str, Any]]:
    """Parse an ``offered_qos_profiles`` value (string of any metadata version,
    or an already-parsed v9 sequence) into normalised dicts."""
    if text is None or text == "":
        return []
    data = yaml.safe_load(text) if isinstance(text, str) else text
    if not data:
        return []
    if not isinstance(data, list):
        raise ValueError("offered_qos_profiles is not a YAML sequence")
    return [qos_profile_to_dict(p) for p in data]


def build_bag_metadata(
    *,
    relative_file_paths: Sequence[str],
    files: Sequence[Mapping[str, Any]],
    topics: Iterable[Mapping[str, Any]],
    starting_time_ns: int,
    duration_ns: int,
    message_count: int,
    custom_data: Optional[Mapping[str, str]] = None,
    ros_distro: str = "jazzy",
    compression_format: str = "",
    compression_mode: str = "",
) -> Dict[str, Any]:
    """The ``rosbag2_bagfile_information`` mapping (version 9), keys in rosbag2's order.

    ``topics``: mappings with name, type, offered_qos_profiles (YAML string or
    list), type_description_hash, message_count.
    ``files``: mappings with path, starting_time_ns, duration_ns, message_count."""
    return {
        "version": METADATA_VERSION,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": int(duration_ns)},
        "starting_time": {"nanoseconds_since_epoch": int(starting_time_ns)},
        "message_count": int(message_count),
        "topics_with_message_count": [
            {
                "topic_metadata": {
                    "name": t["name"],
                    "type": t["type"],
                    "serialization_format": t.get("serialization_format", "cdr"),
                    "offered_qos_profiles": qos_profiles_from_yaml(
                        t.get("offered_qos_profiles") or ""),
                    "type_description_hash": t.get("type_description_hash") or "",
                },
                "message_count": int(t["message_count"]),
            }
            for t in topics
        ],
        "compression_format": compression_format,
        "compression_mode": compression_mode,
        "relative_file_paths": list(relative_file_paths),
        "files": [
            {
                "path": f["path"],
                "starting_time": {"nanoseconds_since_epoch": int(f["starting_time_ns"])},
                "duration": {"nanoseconds": int(f["duration_ns"])},
                "message_count": int(f["message_count"]),
            }
            for f in files
        ],
        # yaml-cpp writes an empty map node as `~`
        "custom_data": dict(custom_data) if custom_data else None,
        "ros_distro": ros_distro,
    }


class _Dumper(yaml.SafeDumper):
    """yaml-cpp-like layout: sequences indented under their key."""

    def increase_indent(self, flow: bool = False, indentless: bool = False):  # noqa: D401
        return super().increase_indent(flow, False)


def dump_metadata_yaml(info: Mapping[str, Any], wrap: bool = True) -> str:
    """Serialise bag metadata as YAML (block style, rosbag2 key order)."""
    doc = {"rosbag2_bagfile_information": dict(info)} if wrap else dict(info)
    return yaml.dump(doc, Dumper=_Dumper, sort_keys=False, default_flow_style=False,
                     allow_unicode=True, width=1 << 16)
