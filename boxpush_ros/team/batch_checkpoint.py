"""A batched learner's checkpoint file: each row's last snapshots, written small.

A trial-batched learner (team/batch.py ``BatchLearnerCore``, nodes/batch.py) ends its K
trials' episodes at different ticks; each end's snapshot (the row's table and decision
counter, what ``q_table`` carries) is the row's state at the start of its next episode.
Writing the whole 384 KiB table of every row at each of its episode ends would be
~1 GB per learner for a default run (K = 30, 80 episodes).  The file is instead an
**append-only journal** (msg_docs/recovery.md, "The batched learner's checkpoint"):

* a file header: ``b"BPJ0"``, then uint32 format version, trials K, robot, table cells;
* one record per snapshot: ``b"BPJ1"``, uint32 payload length, uint32 CRC-32 of the
  payload, and the payload: the SNAPSHOT_HEADER values (float64), uint32 n, then the
  n table entries that differ (bit for bit) from the same row's previous record in the
  file (int32 flat indices, float64 values).  A row's first record is against a table
  of zeros (what a trial starts from).

An episode changes a few hundred entries, so a record is a few KiB.  A kill while a
record is appended leaves a torn last record, which a reader recognises (short, or its
CRC does not match) and ignores: every earlier record is whole, so the file then holds
the snapshot before it.  When the journal has grown past ``compact_factor`` times what a
fresh copy would take (and ``compact_min`` bytes), the writer replaces it by a fresh
copy (``util.atomic_path``, the K = 1 checkpoint's atomic write): each row's last two
snapshots, the second against the first.  A restarted learner's journal is rewritten
the same way once loaded (no torn tail stays behind).

What is kept per row: its newest snapshot, and the newest one of an earlier episode
(after a replay the same episode's snapshot replaces the older copy).  A restarted
learner restores each row from its newest snapshot, except a row whose newest is its
trial's last episode: that row restores the one before (the start of the trial's last
episode, :func:`restore_rows`), so that a world lost before every learner took the
trial's end can replay that episode with them (``BatchWorldSim.resume``).

The writes are made by a thread of its own (:class:`CheckpointJournal`): the lockstep
only hands it the snapshots it already copied for ``q_table``.  The node waits for it in
one place (:meth:`CheckpointJournal.wait`): before a command, for the snapshots of the
records before that command's, so that a row's file never lags its newest episode end
by the time the row acts in the next episode (what the world's common-start rule
needs; msg_docs/recovery.md).
"""

from __future__ import annotations

import os
import struct
import threading
import time
import zlib
from collections import deque

import numpy as np

from ..core.state import N_STATES
from ..core.world import N_ACTIONS
from ..util import atomic_path
from . import protocol as P

FILE_MAGIC, RECORD_MAGIC = b"BPJ0", b"BPJ1"
VERSION = 1
CELLS = N_STATES * N_ACTIONS
_FILE_HEAD = struct.Struct("<4sIIII")
_RECORD_HEAD = struct.Struct("<4sII")
_N_HEAD = len(P.SNAPSHOT_HEADER)


def _record(header: dict, table: np.ndarray, base: np.ndarray) -> bytes:
    """One journal record: ``table``'s entries that differ from ``base`` (bit for bit)."""
    flat, old = table.reshape(-1), base.reshape(-1)
    changed = np.flatnonzero(flat.view(np.int64) != old.view(np.int64))
    payload = b"".join((np.array(P.pack(P.SNAPSHOT_HEADER, header), dtype="<f8").tobytes(),
                        struct.pack("<I", changed.size),
                        changed.astype("<i4").tobytes(), flat[changed].astype("<f8").tobytes()))
    return _RECORD_HEAD.pack(RECORD_MAGIC, len(payload), zlib.crc32(payload)) + payload


def _keep(kept: list, header: dict, table: np.ndarray) -> None:
    """A row's kept snapshots after a new one: the newest, and the newest of an earlier
    episode (a replayed episode's snapshot replaces its first attempt's)."""
    key = (header["trial"], header["episode"])
    kept[:] = [s for s in kept if (s[0]["trial"], s[0]["episode"]) < key][-1:]
    kept.append((header, table))


def load(path: str, trials: int, robot: int) -> tuple[dict, int]:
    """({row: [(header, table), ...] its kept snapshots, oldest first}, bytes of a torn
    last record ignored) of the journal at ``path``.  ValueError (one line) when it is
    not a journal of this robot's K trials or a record is not a valid snapshot."""
    name = f"parameter 'checkpoint': '{path}'"
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise ValueError(f"{name}: cannot read it ({e.strerror})") from None
    if len(data) < _FILE_HEAD.size:
        raise ValueError(f"{name} is not a batched learner's checkpoint (too short)")
    magic, version, k, r, cells = _FILE_HEAD.unpack_from(data)
    if magic != FILE_MAGIC or version != VERSION or cells != CELLS:
        raise ValueError(f"{name} is not a batched learner's checkpoint (format "
                         f"{magic!r} version {version})")
    if (k, r) != (trials, robot):
        raise ValueError(f"{name} holds robot {r}'s {k} trials, not robot {robot}'s "
                         f"{trials}")
    rows, pos = {}, _FILE_HEAD.size
    while pos < len(data):
        if len(data) - pos < _RECORD_HEAD.size:
            break
        magic, n, crc = _RECORD_HEAD.unpack_from(data, pos)
        payload = data[pos + _RECORD_HEAD.size:pos + _RECORD_HEAD.size + n]
        if magic != RECORD_MAGIC or len(payload) < n or zlib.crc32(payload) != crc:
            break       # torn: the kill came while it was appended (the last record)
        pos += _RECORD_HEAD.size + n
        head = np.frombuffer(payload, "<f8", _N_HEAD)
        header = dict(zip(P.SNAPSHOT_HEADER, head.tolist()))
        (m,) = struct.unpack_from("<I", payload, _N_HEAD * 8)
        at = _N_HEAD * 8 + 4
        if n != at + 12 * m:
            raise ValueError(f"{name}: a record of {n} bytes holds {m} entries")
        idx = np.frombuffer(payload, "<i4", m, at)
        val = np.frombuffer(payload, "<f8", m, at + 4 * m)
        k = header["trial"]
        if not (k == int(k) and 0 <= k < trials and header["robot"] == robot
                and np.isfinite(head).all() and header["n_tables"] == 1
                and ((idx >= 0) & (idx < CELLS)).all() and np.isfinite(val).all()):
            raise ValueError(f"{name}: a record is not a finite snapshot of robot {robot}'s "
                             f"trials 0-{trials - 1} ({header})")
        kept = rows.setdefault(int(k), [])
        table = (kept[-1][1] if kept else np.zeros((N_STATES, N_ACTIONS))).copy()
        table.reshape(-1)[idx] = val
        _keep(kept, header, table)
    return rows, len(data) - pos


def restore_rows(core, rows: dict) -> dict:
    """Restore each row of ``core`` (a BatchLearnerCore that has observed nothing) from
    its kept snapshots (:func:`load`): the newest, or, when the newest ends the trial's
    last episode, the one that starts it (so the row can replay that episode with the
    others).  A row restored from its newest keeps the one before as well: the file can
    be one episode end ahead of the other learners (it took a record they never got
    before the world died), and the new world may then hand the row the episode before
    (BatchLearnerCore.restore_from_file).  Returns {row: the episode of the snapshot it
    took}."""
    last = core.cfg.n_episodes - 1
    out = {}
    for k, kept in sorted(rows.items()):
        header, table = kept[-1]
        before = kept[0] if len(kept) > 1 and kept[0][0]["episode"] == header["episode"] - 1 \
            else None
        if header["episode"] == last:
            if last == 0:
                continue        # its last episode's start is the trial's: a fresh row's
            header, table, before = (*before, None) if before else (header, table, None)
        if core.restore_from_file(header, table, before):
            out[k] = int(header["episode"])
    return out


class CheckpointJournal:
    """The journal of one batched learner, written by a thread of its own.

    ``rows``: the kept snapshots to start from (:func:`load`'s, or {}); the file is
    (re)written from them at once.  :meth:`submit` hands the thread a snapshot (the
    caller's copy: it must not change it), :meth:`wait` waits until the ones submitted so
    far (or up to a sequence number) are in the file.  The counters (``bytes_written``,
    ``records``, ``compactions``, ``waits``, ``wait_s``, the thread's ``cpu_s``) say what
    it cost."""

    def __init__(self, path: str, trials: int, robot: int, rows: dict | None = None,
                 compact_factor: float = 4.0, compact_min: int = 8 << 20):
        self.path, self.trials, self.robot = path, trials, robot
        self.compact_factor, self.compact_min = compact_factor, compact_min
        self._rows = {k: list(v) for k, v in (rows or {}).items()}
        self._nonzero = {k: int(np.count_nonzero(v[-1][1])) for k, v in self._rows.items()}
        self.bytes_written = self.records = self.compactions = self.waits = 0
        self.wait_s = self.cpu_s = 0.0       # the lockstep's waits, the thread's CPU
        self._queue = deque()
        self._submitted = self._written = 0
        self._error = None
        self._closing = False
        self._cv = threading.Condition()
        self._file = None
        self._compact()
        self._thread = threading.Thread(target=self._run, name="checkpoint", daemon=True)
        self._thread.start()

    # --- the lockstep's side ------------------------------------------------------
    def submit(self, header: dict, table: np.ndarray) -> int:
        """Queue a row's snapshot (its table not to be changed by the caller); returns
        its sequence number."""
        with self._cv:
            self._raise()
            self._submitted += 1
            self._queue.append((self._submitted, header, table))
            self._cv.notify_all()
            return self._submitted

    def wait(self, seq: int | None = None) -> float:
        """Until every snapshot submitted up to ``seq`` (default: all) is in the file;
        the seconds waited (counted in ``waits``/``wait_s`` when > 0).  Raises what the
        thread could not write."""
        if seq is None and self._written >= self._submitted and self._error is None:
            return 0.0      # the lockstep's usual case, without the lock (ints under the GIL)
        with self._cv:
            seq = self._submitted if seq is None else seq
            if self._written >= seq:
                self._raise()
                return 0.0
            t0 = time.monotonic()
            while self._written < seq and self._error is None:
                self._cv.wait()
            waited = time.monotonic() - t0
            self.waits += 1
            self.wait_s += waited
            self._raise()
            return waited

    @property
    def submitted(self) -> int:
        return self._submitted

    def close(self, remove: bool = False) -> None:
        """Write what is queued, stop the thread, close the file (``remove``: and delete
        it: the run is done)."""
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        self._thread.join()
        if self._file is not None:
            self._file.close()
            self._file = None
        if remove:
            os.unlink(self.path)
        self._raise()

    def _raise(self):
        if self._error is not None:
            raise self._error

    # --- the thread's side --------------------------------------------------------
    def _run(self):
        while True:
            with self._cv:
                while not self._queue and not self._closing:
                    self._cv.wait()
                if not self._queue:
                    return
                items = list(self._queue)
                self._queue.clear()
            cpu = time.thread_time()
            try:
                data = b"".join(self._append(h, t) for _seq, h, t in items)
                self._file.write(data)
                self._file.flush()          # in the OS's hands: a killed process loses none
                self.bytes_written += len(data)
                self.records += len(items)
                self._size += len(data)
                if self._size > max(self.compact_min, self.compact_factor * self._fresh_size()):
                    self._compact()
                self.cpu_s += time.thread_time() - cpu
            except BaseException as e:      # noqa: BLE001 (raised in the lockstep's thread)
                with self._cv:
                    self._error = e
                    self._cv.notify_all()
                return
            with self._cv:
                self._written = items[-1][0]
                self._cv.notify_all()

    def _append(self, header, table) -> bytes:
        kept = self._rows.setdefault(int(header["trial"]), [])
        base = kept[-1][1] if kept else np.zeros_like(table)
        rec = _record(header, table, base)
        _keep(kept, header, table)
        self._nonzero[int(header["trial"])] = int(np.count_nonzero(table))
        return rec

    def _fresh_size(self) -> int:
        """About the bytes a fresh copy takes: each row's newest table's entries."""
        return _FILE_HEAD.size + 12 * sum(self._nonzero.values())

    def _compact(self):
        """The file afresh, atomically: each row's kept snapshots (the second against the
        first), then appends continue on it."""
        chunks = [_FILE_HEAD.pack(FILE_MAGIC, VERSION, self.trials, self.robot, CELLS)]
        for k in sorted(self._rows):
            base = None
            for header, table in self._rows[k]:
                chunks.append(_record(header, table,
                                      np.zeros_like(table) if base is None else base))
                base = table
        data = b"".join(chunks)
        with atomic_path(self.path) as tmp:
            with open(tmp, "wb") as f:
                f.write(data)
        if self._file is not None:
            self._file.close()
        self._file = open(self.path, "ab")
        self._size = len(data)
        self.bytes_written += len(data)
        self.compactions += 1
