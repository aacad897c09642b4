"""Exceptions of boxpush_ros.bag."""

__all__ = ["BagError", "BagExistsError"]


class BagError(ValueError):
    """A bag cannot be read or written; the message is one line naming the path."""


class BagExistsError(BagError, FileExistsError):
    """The bag directory to create already exists (the writer never overwrites)."""
