"""Message classes by type name and CDR deserialisation (rclpy, imported lazily)."""

from __future__ import annotations

from typing import Any, Dict

_MSG_CLASSES: Dict[str, Any] = {}


def get_message_class(type_name: str):
    """Message class for 'pkg/msg/Type' (or 'pkg/Type'), via
    ``rosidl_runtime_py.utilities.get_message`` when available, else by
    importing ``pkg.msg`` directly (what get_message does).  ValueError naming the
    type when it is not installed."""
    cls = _MSG_CLASSES.get(type_name)
    if cls is not None:
        return cls
    from .schema import normalize_type_name, split_type_name

    full = normalize_type_name(type_name)
    try:
        from rosidl_runtime_py.utilities import get_message  # type: ignore

        cls = get_message(full)
    except ImportError:
        import importlib

        pkg, ns, name = split_type_name(full)
        try:
            cls = getattr(importlib.import_module(f"{pkg}.{ns}"), name)
        except (ImportError, AttributeError):
            raise ValueError(f"message type {type_name!r} is not available in Python") from None
    except (AttributeError, ModuleNotFoundError, ValueError):
        raise ValueError(f"message type {type_name!r} is not available in Python") from None
    _MSG_CLASSES[type_name] = cls
    return cls


def deserialize(type_name: str, cdr_bytes) -> Any:
    """CDR bytes -> rclpy message object (``rclpy.serialization.deserialize_message``)."""
    from rclpy.serialization import deserialize_message

    return deserialize_message(bytes(cdr_bytes), get_message_class(type_name))
