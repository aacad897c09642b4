"""Progress helper: a tqdm bar on a terminal, plain periodic lines elsewhere."""

import io
import os
import re
import subprocess
import sys

import pytest

from boxpush_ros.cli.progress import Progress, progress_line, resolve_mode


class FakeTty(io.StringIO):
    def isatty(self):
        return True


LINE = re.compile(r"^x: (\d+)/(\d+) eps \((\d+\.\d)%\), ([\d.]+|\?) eps/s, elapsed .+, ETA .+$")


def test_progress_line_fields():
    line = progress_line("train", 30, 120, 10.0, "episodes")
    assert line == "train: 30/120 episodes (25.0%), 3.0 episodes/s, elapsed 10 s, ETA 30 s"
    assert progress_line("t", 0, 10, 0.0).endswith("ETA ?")     # no rate yet


def test_auto_mode_follows_isatty(monkeypatch):
    monkeypatch.delenv("BOXPUSH_PROGRESS", raising=False)
    assert resolve_mode("auto", FakeTty()) == "bar"
    assert resolve_mode("auto", io.StringIO()) == "plain"
    monkeypatch.setenv("BOXPUSH_PROGRESS", "off")
    assert resolve_mode("auto", FakeTty()) == "off"
    assert resolve_mode("plain", FakeTty()) == "plain"     # an explicit mode wins


def test_plain_lines_are_periodic_and_end_with_a_final_line(monkeypatch):
    monkeypatch.delenv("BOXPUSH_PROGRESS", raising=False)
    out = io.StringIO()
    p = Progress("x", unit="eps", stream=out, interval=3600.0, delay=0.0)
    for done in range(1, 11):
        p(done, 10)
    p.close()
    lines = out.getvalue().splitlines()
    # the first call prints, the rest fall inside the interval; close() prints the last
    assert len(lines) == 2, lines
    assert [LINE.match(l).group(1) for l in lines] == ["1", "10"]
    assert " ? eps/s" in lines[0] and "ETA ?" in lines[0]   # no rate from one report


def test_silent_within_delay_and_when_off(monkeypatch):
    monkeypatch.delenv("BOXPUSH_PROGRESS", raising=False)
    out = io.StringIO()
    with Progress("x", stream=out, delay=3600.0) as p:
        p(5, 10)
    with Progress("x", stream=out, mode="off", delay=0.0) as p:
        p(5, 10)
    assert out.getvalue() == ""


def test_bar_on_a_terminal(monkeypatch):
    monkeypatch.delenv("BOXPUSH_PROGRESS", raising=False)
    tty = FakeTty()
    with Progress("train", unit="episodes", stream=tty) as p:
        for done in (4, 8):
            p(done, 8)
    text = tty.getvalue()
    assert "\r" in text and "8/8" in text and "train" in text    # tqdm redraws in place


@pytest.mark.slow
def test_train_prints_plain_progress_lines_in_a_log(tmp_path):
    env = {"BOXPUSH_PROGRESS": "plain", "BOXPUSH_PROGRESS_INTERVAL": "0",
           "BOXPUSH_PROGRESS_DELAY": "0"}
    proc = subprocess.run([sys.executable, "-m", "boxpush_ros", "train", "--algorithm", "single",
                           "--episodes", "3", "--max-iterations", "50"],
                          capture_output=True, text=True, env=dict(os.environ, **env),
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = [l for l in proc.stderr.splitlines() if l.startswith("train: ")]
    assert lines, proc.stderr
    # 3 training episodes and the greedy evaluation episode
    assert all(re.match(r"^train: \d/4 episodes \(\d+\.\d%\), ([\d.]+|\?) episodes/s, ", l)
               for l in lines), lines
    assert lines[-1].startswith("train: 4/4 episodes (100.0%)")
    assert len(lines) == len(set(lines)) and len(lines) <= 4, lines
