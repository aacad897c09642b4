"""Message definitions as rosbag2 stores them in MCAP schemas.

This mirrors ``rosbag2_cpp::LocalMessageDefinitionSource`` (rosbag2_cpp,
``src/rosbag2_cpp/message_definitions/local_message_definition_source.cpp``,
and its test ``test_local_message_definition_source.cpp``):

* The root definition is the raw text of ``<share>/<pkg>/msg/<Type>.msg``,
  unmodified (comments, blank lines and the trailing newline are kept).
* Dependencies are found with the regex
  ``(?:^|\\n)\\s*([a-zA-Z0-9_/]+)(?:\\[[^\\]]*\\])?\\s+`` -- i.e. the first
  token of every line, with an optional array suffix (``[]``, ``[3]``,
  ``[<=5]``) stripped.  Comment lines never match (``#`` is not in the class).
  A bounded string (``string<=10 name``) does not match at all, which is fine
  because ``string`` is primitive anyway.
* Tokens in the primitive set ``bool byte char float32 float64 int8 uint8
  int16 uint16 int32 uint32 int64 uint64 string`` are skipped.  Nothing else is
  special: ``builtin_interfaces/Time``/``Duration`` are ordinary dependencies
  (ROS 2 .msg files spell them out; the ROS 1 ``time``/``duration`` keywords
  and ``wstring`` are *not* in rosbag2's primitive set, so they are treated as
  a same-package message type and the lookup fails).
* A token without ``/`` gets the current package prepended (``Pose`` inside
  geometry_msgs -> ``geometry_msgs/Pose``).
* Dependencies of one file are visited in ``std::set`` (sorted) order, depth
  first; a type already emitted anywhere in the tree is not repeated.
* Each dependency is appended as ``"\\n" + "=" * 80 + "\\n" + "MSG: " + name +
  "\\n" + text`` where ``name`` is the dependency exactly as spelled in the
  .msg file (normally ``pkg/Type``, no ``/msg/``).  Because .msg files end
  with a newline, there is a blank line before each separator.
* If any .msg file is missing, rosbag2 falls back to the ``ros2idl`` encoding
  for the whole tree (every definition, the root included, preceded by an
  ``IDL: pkg/msg/Type`` delimiter, dependencies from ``#include`` lines).
  :func:`full_message_definition` does the same; :func:`message_definition`
  insists on ``ros2msg``.
"""

from __future__ import annotations

import os
import re
from typing import Dict, Optional, Set, Tuple

__all__ = [
    "MSG_SEPARATOR",
    "PRIMITIVE_TYPES",
    "full_message_definition",
    "message_definition",
    "msg_dependencies",
    "normalize_type_name",
    "split_type_name",
    "type_description_hash",
]

MSG_SEPARATOR = "=" * 80

# rosbag2_cpp PRIMITIVE_TYPES (exactly; note: no wstring, no time/duration).
PRIMITIVE_TYPES = frozenset(
    {
        "bool", "byte", "char", "float32", "float64", "int8", "uint8",
        "int16", "uint16", "int32", "uint32", "int64", "uint64", "string",
    }
)

_MSG_FIELD_TYPE_RE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_IDL_INCLUDE_RE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)')
_ROS_NAME = r"[a-zA-Z][a-zA-Z0-9_]*"
_TYPE_NAME_RE = re.compile(rf"^({_ROS_NAME})/(?:({_ROS_NAME})/)?({_ROS_NAME})$")
_MAX_DEPTH = 50

# .msg texts of types whose package the ROS wheels do not ship (used only when the
# package is not in the ament index): tf2_msgs/msg/TFMessage.msg of ROS 2 Jazzy.
BUNDLED_MSGS = {
    "tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",
}


class _NotFound(Exception):
    pass


def split_type_name(type_name: str) -> Tuple[str, str, str]:
    """'pkg/msg/Type' or 'pkg/Type' -> ('pkg', 'msg', 'Type'); ValueError otherwise."""
    m = _TYPE_NAME_RE.match(type_name or "")
    if not m:
        raise ValueError(
            f"invalid ROS type name {type_name!r} (expected 'pkg/msg/Type' or 'pkg/Type')"
        )
    return m.group(1), m.group(2) or "msg", m.group(3)


def normalize_type_name(type_name: str) -> str:
    """'pkg/Type' -> 'pkg/msg/Type' (the form rosbag2 uses for topic types)."""
    pkg, ns, name = split_type_name(type_name)
    return f"{pkg}/{ns}/{name}"


def _share_dir(pkg: str) -> str:
    from ament_index_python.packages import (  # lazy: only needed for lookups
        PackageNotFoundError,
        get_package_share_directory,
    )

    try:
        return get_package_share_directory(pkg)
    except (PackageNotFoundError, ValueError, LookupError) as exc:
        raise _NotFound(f"package {pkg!r} not found in the ament index ({exc})") from None


def _interface_path(type_name: str, ext: str) -> str:
    try:
        pkg, ns, name = split_type_name(type_name)
    except ValueError as exc:
        raise _NotFound(str(exc)) from None
    return os.path.join(_share_dir(pkg), ns, name + ext)


def _read_text(path: str, type_name: str) -> str:
    try:
        with open(path, "r", encoding="utf-8", newline="") as f:
            return f.read()
    except OSError:
        raise _NotFound(f"no file {path} for {type_name}") from None


def msg_dependencies(text: str, package: str) -> list:
    """Dependencies of one .msg text, sorted, exactly as rosbag2's regex finds them."""
    deps: Set[str] = set()
    for m in _MSG_FIELD_TYPE_RE.finditer(text):
        tok = m.group(1)
        if tok in PRIMITIVE_TYPES:
            continue
        deps.add(tok if "/" in tok else f"{package}/{tok}")
    return sorted(deps)


def _idl_dependencies(text: str) -> list:
    return sorted({m.group(1) for m in _IDL_INCLUDE_RE.finditer(text)})


def _build(root: str, fmt: str) -> str:
    cache: Dict[str, Tuple[str, list]] = {}
    ext = ".msg" if fmt == "MSG" else ".idl"

    def load(name: str) -> Tuple[str, list]:
        if name not in cache:
            try:
                text = _read_text(_interface_path(name, ext), name)
            except _NotFound:
                text = BUNDLED_MSGS.get(normalize_type_name(name)) if fmt == "MSG" else None
                if text is None:
                    raise
            pkg = split_type_name(name)[0]
            deps = msg_dependencies(text, pkg) if fmt == "MSG" else _idl_dependencies(text)
            cache[name] = (text, deps)
        return cache[name]

    seen: Set[str] = set()

    def delimiter(name: str) -> str:
        return f"{MSG_SEPARATOR}\n{fmt}: {name}\n"

    def rec(name: str, depth: int) -> str:
        if depth <= 0:
            raise ValueError(f"maximum recursion depth reached resolving definition of {root}")
        text, deps = load(name)
        parts = [text]
        for dep in deps:
            if dep not in seen:
                seen.add(dep)
                parts.append("\n")
                parts.append(delimiter(dep))
                parts.append(rec(dep, depth - 1))
        return "".join(parts)

    out = rec(root, _MAX_DEPTH)
    if fmt == "IDL":
        out = delimiter(root) + out
    return out


def full_message_definition(type_name: str) -> Tuple[str, str]:
    """Return ``(encoding, text)`` the way rosbag2 builds it: ``('ros2msg', ...)``,
    or ``('ros2idl', ...)`` when some .msg file of the tree is missing but the
    .idl files exist.  Unknown type -> ``ValueError`` naming the type."""
    split_type_name(type_name)  # ValueError for malformed names
    try:
        return "ros2msg", _build(type_name, "MSG")
    except _NotFound as msg_err:
        try:
            return "ros2idl", _build(normalize_type_name(type_name), "IDL")
        except _NotFound:
            raise ValueError(f"unknown message type {type_name!r}: {msg_err}") from None


def message_definition(type_name: str) -> str:
    """Full ``ros2msg`` definition text of ``type_name`` ('pkg/msg/Type').

    Raises ``ValueError`` naming the type if the type (or one of its
    dependencies) has no .msg file in the ament index."""
    split_type_name(type_name)
    try:
        return _build(type_name, "MSG")
    except _NotFound as exc:
        raise ValueError(f"unknown message type {type_name!r}: {exc}") from None


def type_description_hash(type_name: str) -> Optional[str]:
    """RIHS01 type hash from ``<share>/<pkg>/msg/<Type>.json`` (generated by
    rosidl_generator_type_description), or ``None`` if unavailable.  This is the
    value rosbag2 records as ``type_description_hash`` / ``topic_type_hash``."""
    import json

    try:
        path = _interface_path(type_name, ".json")
        with open(path, "r", encoding="utf-8") as f:
            data = json.load(f)
        full = normalize_type_name(type_name)
        for entry in data.get("type_hashes", []):
            if entry.get("type_name") == full:
                return entry.get("hash_string")
    except (_NotFound, OSError, ValueError, AttributeError):
        return None
    return None
