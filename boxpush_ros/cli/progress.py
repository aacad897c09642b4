"""Progress of long runs: a tqdm bar on a terminal, plain periodic lines in logs and CI.

    progress = Progress("train", unit="episodes")
    for done in ...:
        progress(done, total)          # a callback as core.engine.run_batch calls it
    progress.close()                   # final line (plain) / closes the bar

On a terminal (the stream is a tty) it draws a ``tqdm`` bar; otherwise (a log file, a
pipe, CI) it prints one line at most every ``interval`` seconds (default 10, and the
first only after ``delay`` seconds, so short runs stay silent), in the form

    train: 1200/4000 episodes (30.0%), 412.3 episodes/s, elapsed 3 s, ETA 7 s

``BOXPUSH_PROGRESS`` = ``bar`` | ``plain`` | ``off`` overrides the choice;
``BOXPUSH_PROGRESS_INTERVAL`` and ``BOXPUSH_PROGRESS_DELAY`` set the plain lines' period
and the delay before the first one, in seconds.
"""

from __future__ import annotations

import math
import os
import sys
import time

MODES = ("auto", "bar", "plain", "off")


def _duration(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


def progress_line(label: str, done: int, total: int, elapsed: float, unit: str = "",
                  detail: str = "", rate: float | None = None) -> str:
    """One plain progress line: done/total, percentage, rate, elapsed time and ETA.

    ``rate`` defaults to done / elapsed."""
    u = f" {unit}" if unit else ""
    pct = 100.0 * done / total if total else 100.0
    if rate is None:
        rate = done / elapsed if elapsed > 0 else math.nan
    eta = (total - done) / rate if rate > 0 and total else math.nan
    r = f"{rate:.1f}" if math.isfinite(rate) else "?"
    line = (f"{label}: {done}/{total}{u} ({pct:.1f}%), "
            f"{r}{u or ' items'}/s, elapsed {_duration(elapsed)}, ETA {_duration(eta)}")
    return f"{line} {detail}".rstrip()


def _env_seconds(name: str, default: float) -> float:
    try:
        return max(0.0, float(os.environ[name]))
    except (KeyError, ValueError):
        return default


def resolve_mode(mode: str, stream) -> str:
    """``auto`` -> ``bar`` on a terminal, ``plain`` otherwise; BOXPUSH_PROGRESS overrides."""
    env = os.environ.get("BOXPUSH_PROGRESS", "").strip().lower()
    if mode == "auto" and env in MODES[1:]:
        mode = env
    if mode not in MODES:
        raise ValueError(f"progress mode must be one of {', '.join(MODES)}, got {mode!r}")
    if mode == "auto":
        isatty = getattr(stream, "isatty", None)
        mode = "bar" if isatty is not None and isatty() else "plain"
    return mode


class Progress:
    """Progress of one run on ``stream`` (stderr): call it with (done, total)."""

    def __init__(self, label: str, total: int | None = None, unit: str = "",
                 stream=None, mode: str = "auto", interval: float | None = None,
                 delay: float = 2.0):
        self.label, self.unit, self.total = label, unit, total
        self.stream = stream if stream is not None else sys.stderr
        self.mode = resolve_mode(mode, self.stream)
        self.interval = _env_seconds("BOXPUSH_PROGRESS_INTERVAL", 10.0) if interval is None \
            else interval
        self.delay = _env_seconds("BOXPUSH_PROGRESS_DELAY", delay)
        self.t0 = time.monotonic()
        self.last_line = -math.inf
        self.done, self.detail = 0, ""
        self.first = None       # (time, done) of the first report: the rate excludes start-up
        self.printed = None     # done of the last plain line
        self.lines = 0          # plain lines printed
        self._bar = None

    def __call__(self, done: int, total: int | None = None, detail: str = "") -> None:
        if total is not None:
            self.total = total
        self.done, self.detail = int(done), detail
        if self.mode == "off" or self.total is None:
            return
        if self.first is None:
            self.first = (time.monotonic(), self.done)
        if self.mode == "bar":
            self._update_bar()
            return
        now = time.monotonic()
        if now - self.t0 < self.delay or now - self.last_line < self.interval:
            return
        self._print_line(now)

    def update(self, n: int = 1, detail: str = "") -> None:
        """Advance by ``n`` (for loops that count rather than report totals)."""
        self(self.done + n, None, detail)

    def rate(self, now: float) -> float:
        """Items per second since the first report (start-up such as JIT compiling and
        discovery excluded); NaN (printed '?') until a second report came."""
        t1, d1 = self.first or (self.t0, 0)
        return (self.done - d1) / (now - t1) if self.done > d1 and now > t1 else math.nan

    def _print_line(self, now: float) -> None:
        self.last_line, self.printed = now, self.done
        self.lines += 1
        # one write per line: progress of teams side by side comes from their threads
        self.stream.write(progress_line(self.label, self.done, self.total, now - self.t0,
                                        self.unit, self.detail, self.rate(now)) + "\n")
        self.stream.flush()

    def _update_bar(self) -> None:
        if self._bar is None:
            from tqdm import tqdm
            self._bar = tqdm(total=self.total, desc=self.label, unit=f" {self.unit}".rstrip()
                             or "it", file=self.stream, dynamic_ncols=True, leave=True,
                             mininterval=0.2)
        if self._bar.total != self.total:
            self._bar.total = self.total
        if self.detail:
            self._bar.set_postfix_str(self.detail, refresh=False)
        self._bar.update(self.done - self._bar.n)

    def close(self) -> None:
        """Close the bar; in plain mode a last line if earlier lines were printed."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.mode == "plain" and self.lines and self.printed != self.done:
            self._print_line(time.monotonic())

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
