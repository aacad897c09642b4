"""Small stdlib-only helpers every layer uses: atomic file writes, one-line error text.

    with atomic_path("out/run.json") as tmp:      # write tmp; it replaces the file on success
        json.dump(doc, open(tmp, "w"))
    with atomic_open("out/summary.csv", newline="") as f:
        f.write(...)
    write_text("out/report.md", text)

A reader never sees half a file, and a crash (or an exception) while writing leaves the
previous file intact: the data goes to ``<path>.partial<suffix>`` first, which
``os.replace`` moves over ``path`` (atomic on POSIX) once complete.
"""

from __future__ import annotations

import contextlib
import os
from typing import IO, Iterator

__all__ = ["atomic_open", "atomic_path", "one_line", "startup_mark", "write_text"]


@contextlib.contextmanager
def atomic_path(path: "os.PathLike[str] | str", suffix: str = "") -> Iterator[str]:
    """A temporary path next to ``path`` to write to; it replaces ``path`` when the block
    ends without an exception, and is removed otherwise.  ``suffix`` keeps the extension
    for writers that go by it (``np.savez`` adds .npz, matplotlib picks the format)."""
    path = os.fspath(path)
    tmp = f"{path}.partial{suffix}"
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_open(path: "os.PathLike[str] | str", mode: str = "w", **open_kwargs) -> Iterator[IO]:
    """``open(path, mode)`` whose content appears at ``path`` only once complete."""
    if "b" not in mode:
        open_kwargs.setdefault("encoding", "utf-8")
    with atomic_path(path) as tmp:
        with open(tmp, mode, **open_kwargs) as f:
            yield f


def write_text(path: "os.PathLike[str] | str", text: str) -> None:
    with atomic_open(path) as f:
        f.write(text)


def one_line(error: BaseException) -> str:
    """An exception's message on one line (its type name when it has none)."""
    return " ".join((str(error) or type(error).__name__).split())


STARTUP_TRACE = "BOXPUSH_STARTUP_TRACE"


def startup_mark(label: str) -> None:
    """Append ``<wall-clock s> <pid> <CPU s of this process> <label>`` to the file named by
    ``$BOXPUSH_STARTUP_TRACE`` (bench/bench_startup.py splits a run's start-up and
    teardown with it); nothing when it is unset."""
    path = os.environ.get(STARTUP_TRACE)
    if not path:
        return
    import time
    cpu = sum(os.times()[:2])
    with open(path, "a") as f:      # one short line per write: appends do not interleave
        f.write(f"{time.time():.6f} {os.getpid()} {cpu:.3f} {label}\n")
