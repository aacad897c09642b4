"""test/conftest.py's report hook: a failed test that kept node logs under its tmp_path
shows their last lines in its report, and ``BOXPUSH_KEEP_LOGS=DIR`` keeps them whole
(a loop of runs would otherwise lose a failure's logs with pytest's old tmp dirs)."""

from pathlib import Path

import pytest

pytest_plugins = ["pytester"]

INNER = '''
def test_fails(tmp_path):
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "world_sim_3.log").write_text("early\\n" * 40 + "the cause\\n")
    assert False


def test_passes(tmp_path):
    (tmp_path / "learner_0.log").write_text("nothing to see\\n")
'''


@pytest.mark.slow      # (an inner pytest run in a subprocess)
def test_a_failed_test_shows_and_keeps_its_node_logs(pytester, tmp_path, monkeypatch):
    from conftest import LOG_TAIL_LINES
    pytester.makeconftest((Path(__file__).parent / "conftest.py").read_text())
    pytester.makepyfile(test_inner=INNER)
    keep = tmp_path / "kept"
    monkeypatch.setenv("BOXPUSH_KEEP_LOGS", str(keep))
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    result.assert_outcomes(failed=1, passed=1)
    out = result.stdout.str()
    assert f"--- logs/world_sim_3.log (last {LOG_TAIL_LINES} lines)" in out
    assert "the cause" in out and "nothing to see" not in out     # the failed test's only
    assert out.count("\nearly") == LOG_TAIL_LINES - 1               # its tail, not all
    kept = [p.relative_to(keep) for p in keep.rglob("*.log")]
    assert len(kept) == 1 and kept[0].parts[1:] == ("logs", "world_sim_3.log"), kept
    assert "test_fails" in kept[0].parts[0]
    assert (keep / kept[0]).read_text().count("early") == 40        # whole
