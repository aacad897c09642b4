"""Integrity against other participants (issue 9 s3, msg_docs/recovery.md "Junk traffic"):
a burst of 1,000 junk messages per second on every team topic for 10 s, from another
process in the team's domain, during a cooperative team run of separate processes.
No real message is lost and no result changes: the episodes and final Q-tables equal
the headless engine's."""

import glob
import re
import sys

import pytest

from boxpush_ros.core.params import ModelParams
from boxpush_ros.nodes.launch import run_team_processes
from test_ros_team import assert_matches_engine

# long enough that the burst ends while the team still runs
RUN = ModelParams().with_overrides(dict(episodes=30, max_iterations=250))


class BurstEnd:
    """Episodes the monitor had when the junk process exited (it is the extra command)."""

    def __init__(self):
        self.episodes = None

    def __call__(self, team, monitor):
        if self.episodes is None and team.procs[3].poll() is not None:
            self.episodes = len(monitor.episodes)


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("keyed", [False, True], ids=["no_key", "team_key"])
def test_junk_burst_on_every_topic_changes_nothing(keyed, tmp_path):
    """Without a team key the checks behind it (identity, layout, stamps) drop the junk
    as foreign and malformed; with one (experiment's and the launchers' default) what
    the junk made carries no valid MAC and is dropped before those checks, as forged
    (or malformed: bytes that are no message of the type), and its copies of genuine
    step records (a valid MAC) as stale by their step ids.  Either way the episodes and
    final tables equal train's."""
    end = BurstEnd()
    junk = [sys.executable, "-m", "boxpush_ros.testing.junk", "--robots", "3", "--rate", "1000",
            "--seconds", "10"]
    run = run_team_processes(RUN, "cooperative", trials=1, timeout=600, log_dir=str(tmp_path),
                             extra_commands=[junk], fault=end, team_key=keyed)
    assert_matches_engine(run, RUN, "cooperative", 1)
    (log,) = [p for p in glob.glob(str(tmp_path / "*_3.log")) if "junk:" in open(p).read()]
    line = [ln for ln in open(log).read().splitlines() if ln.startswith("junk:")][0]
    print(line)
    print(run.dropped)
    n = int(re.match(r"junk: from tick \d+, (\d+) to", line).group(1))
    assert n == 10000 and "world was done" not in line, line
    assert end.episodes is not None and end.episodes < 30 + 1, "the burst outlasted the run"
    dropped = run.dropped
    members = ["world_sim"] + [f"learner_{i}" for i in range(3)]
    if not keyed:
        assert dropped["world_sim"].get("foreign", 0) > 1000
        assert all(dropped[f"learner_{i}"].get("foreign", 0) > 1000 for i in range(3)), dropped
        assert all(dropped[f"learner_{i}"].get("malformed", 0) > 1000 for i in range(3)), dropped
        assert not any(dropped[m].get("forged", 0) for m in members), dropped
    else:
        assert all(dropped[m].get("forged", 0) > 1000 for m in members), dropped
        assert all(dropped[m].get("malformed", 0) > 100 for m in members), dropped
        assert not any(dropped[m].get("foreign", 0) for m in members), dropped
        # the copies of genuine step records: past the key, dropped by their step ids
        assert all(dropped[f"learner_{i}"].get("stale", 0) > 100 for i in range(3)), dropped
