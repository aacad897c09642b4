"""Which MCAP files make up a bag: a rosbag2 bag directory or a bare ``.mcap`` file.

A bag directory lists its files in ``metadata.yaml``; without a readable one (a recorder
killed before it wrote it) its ``*.mcap`` files are used, in split order.
"""

from __future__ import annotations

import os
import re
from typing import Any, Dict, List, Optional, Tuple

from ..util import one_line
from .errors import BagError

_IDX_RE = re.compile(r"_(\d+)\.mcap$")


def _file_order(name: str):
    m = _IDX_RE.search(name)
    return (int(m.group(1)) if m else -1, name)


def bag_files(path: str) -> Tuple[str, List[str], Optional[Dict[str, Any]], List[str]]:
    """(bag path, MCAP files, metadata.yaml's rosbag2_bagfile_information or None,
    warnings) of a bag directory, its metadata.yaml, or a bare .mcap file."""
    if not os.path.exists(path):
        raise BagError(f"{path}: no such file or directory")
    if os.path.isdir(path):
        return (path, *_bag_dir_files(path))
    if os.path.isfile(path):
        if os.path.basename(path) == "metadata.yaml":
            d = os.path.dirname(os.path.abspath(path))
            return (d, *_bag_dir_files(d))
        return path, [path], None, []
    raise BagError(f"{path}: not a regular file or directory")


def _bag_dir_files(d: str) -> Tuple[List[str], Optional[Dict[str, Any]], List[str]]:
    meta_path = os.path.join(d, "metadata.yaml")
    mcaps = sorted((n for n in os.listdir(d) if n.endswith(".mcap")), key=_file_order)
    warnings: List[str] = []
    info = None
    if os.path.isfile(meta_path):
        try:
            info = read_metadata_yaml(meta_path)
        except Exception as exc:  # unreadable metadata: fall back to the .mcap files
            if not mcaps:
                raise BagError(f"{meta_path}: invalid rosbag2 metadata ({one_line(exc)}) "
                               "and no .mcap file in the directory") from None
            warnings.append(f"{meta_path}: ignored invalid metadata ({one_line(exc)})")
        else:
            storage = info.get("storage_identifier", "mcap")
            if storage != "mcap":
                raise BagError(f"{d}: storage {storage!r} is not supported (only mcap)")
            if info.get("compression_mode") or info.get("compression_format"):
                if str(info.get("compression_mode", "")).lower() not in ("", "none"):
                    raise BagError(f"{d}: rosbag2 file/message compression "
                                   f"({info.get('compression_format')!r}) is not supported")
            listed = [os.path.join(d, os.path.basename(str(r)))
                      for r in info.get("relative_file_paths") or []]
            missing = [x for x in listed if not os.path.isfile(x)]
            if missing:
                raise BagError(f"{d}: file(s) listed in metadata.yaml missing: "
                               + ", ".join(os.path.basename(x) for x in missing))
            if listed:
                extra = [os.path.join(d, n) for n in mcaps if os.path.join(d, n) not in listed]
                if extra:
                    warnings.append(f"{d}: .mcap files not in metadata.yaml ignored: "
                                    + ", ".join(os.path.basename(x) for x in extra))
                return listed, info, warnings
    if not mcaps:
        raise BagError(f"{d}: not a rosbag2 bag (no metadata.yaml and no .mcap file)")
    return [os.path.join(d, n) for n in mcaps], info, warnings


def read_metadata_yaml(path: str) -> Dict[str, Any]:
    """``rosbag2_bagfile_information`` of a metadata.yaml; raises on anything else."""
    with open(path, "r", encoding="utf-8") as f:
        return parse_metadata_yaml(f.read())


def parse_metadata_yaml(text: str, wrapped: bool = True) -> Dict[str, Any]:
    """The bag information in ``text``: metadata.yaml's ``rosbag2_bagfile_information``
    mapping, or (``wrapped=False``) the mapping itself, as rosbag2 embeds it in the MCAP
    file (metadata record ``rosbag2``, ``serialized_metadata``)."""
    import yaml

    # libyaml's loader when PyYAML has it: the same documents, ~40x faster than the pure
    # Python one (0.5 s for a team bag's 20 KB metadata.yaml)
    doc = yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    info = doc["rosbag2_bagfile_information"] if wrapped else doc
    if not isinstance(info, dict):
        raise TypeError("rosbag2_bagfile_information is not a mapping")
    return info
