"""Benchmark (not a test): a trial-batched team's recording, its cost and its bag size.

    .venv/bin/python bench/bench_batch_record.py [--trials 3,10] [--algorithm separate]
        [--episodes 10] [--max-iterations 500] [--repeat 2]
    .venv/bin/python bench/bench_batch_record.py --sizes BAG [BAG ...]

For each K of ``--trials``, each repetition runs the batched team (separate processes,
forked nodes) without recording, recording every snapshot (``record_tables=all``) and
recording only each trial's final one (``last``), back to back, and prints box moves/s
between the first and the last episode end, the cost (1 - rate / the repetition's
unrecorded rate), the bag's size and its bytes per box move.  ``--sizes`` prints, for
bags already written (e.g. ``experiment --record``'s ``OUT/bags/*``), each topic's
message count, raw bytes and the zstd-compressed bytes of its messages alone (in the
writer's 768 KiB chunks), so one sees what the bag's size is made of.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from boxpush_ros.bag import BagReader  # noqa: E402
from boxpush_ros.bag.writer import DEFAULT_CHUNK_SIZE  # noqa: E402
from boxpush_ros.core.params import ModelParams  # noqa: E402


def bag_bytes(path: str) -> int:
    return sum(os.path.getsize(os.path.join(path, f)) for f in os.listdir(path))


def topic_sizes(path: str) -> dict:
    """topic -> (messages, raw bytes, zstd bytes of its messages in 768 KiB chunks)."""
    import zstandard
    raw, counts, chunks, out = {}, {}, {}, {}
    with BagReader(path) as reader:
        for topic, _type, data, _t in reader.messages():
            counts[topic] = counts.get(topic, 0) + 1
            raw[topic] = raw.get(topic, 0) + len(data)
            buf = chunks.setdefault(topic, bytearray())
            buf += data
            if len(buf) >= DEFAULT_CHUNK_SIZE:
                out[topic] = out.get(topic, 0) + len(zstandard.compress(bytes(buf)))
                buf.clear()
    for topic, buf in chunks.items():
        if buf:
            out[topic] = out.get(topic, 0) + len(zstandard.compress(bytes(buf)))
    return {t: (counts[t], raw[t], out.get(t, 0)) for t in counts}


def print_sizes(paths) -> None:
    for path in paths:
        sizes = topic_sizes(path)
        print(f"{path}: {bag_bytes(path) / 1e6:.1f} MB on disk")
        groups = {}
        for topic, (n, raw, packed) in sizes.items():
            leaf = topic.rsplit("/", 1)[-1]
            g = groups.setdefault(leaf, [0, 0, 0])
            g[0] += n
            g[1] += raw
            g[2] += packed
        for leaf, (n, raw, packed) in sorted(groups.items(), key=lambda kv: -kv[1][2]):
            print(f"  {leaf:10s} {n:9d} messages  raw {raw / 1e6:9.1f} MB  zstd "
                  f"{packed / 1e6:8.1f} MB")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", default="3,10", help="K values, comma-separated")
    ap.add_argument("--algorithm", default="separate")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--max-iterations", type=int, default=500)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--sizes", nargs="+", metavar="BAG", help="only print these bags' sizes")
    a = ap.parse_args()
    if a.sizes:
        print_sizes(a.sizes)
        return
    from boxpush_ros.cli.experiment import bag_metadata
    from boxpush_ros.nodes.launch import run_team_processes
    ks = [int(k) for k in a.trials.split(",")]
    if a.repeat < 1 or min(ks) < 2:
        ap.error("--repeat must be >= 1 and every K >= 2")
    params = ModelParams().with_overrides({"episodes": str(a.episodes),
                                           "max_iterations": str(a.max_iterations)})
    print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; {a.algorithm}, "
          f"{a.episodes} episodes (+ evaluation) x <= {a.max_iterations} iterations, batched "
          "team across processes")
    for k in ks:
        costs = {"all": [], "last": []}
        for rep in range(a.repeat):
            plain = run_team_processes(params, a.algorithm, trials=k, timeout=3600, batch=True)
            moves = sum(int(e["iterations"]) for e in plain.episodes)
            line = [f"K = {k} [{rep + 1}/{a.repeat}]: no recording {plain.steady_rate:,.0f} "
                    f"moves/s ({moves} moves)"]
            for tables in costs:
                with tempfile.TemporaryDirectory() as d:
                    bag = os.path.join(d, "bag")
                    run = run_team_processes(params, a.algorithm, trials=k, timeout=3600,
                                             batch=True, world_extra={
                                                 "record": bag, "record_tables": tables,
                                                 "record_metadata": bag_metadata(
                                                     params, a.algorithm, k, 0)})
                    size = bag_bytes(bag)
                assert sorted(map(str, run.episodes)) == sorted(map(str, plain.episodes))
                costs[tables].append(1 - run.steady_rate / plain.steady_rate)
                line.append(f"record_tables={tables} {run.steady_rate:,.0f} moves/s (cost "
                            f"{costs[tables][-1]:.0%}), bag {size / 1e6:.1f} MB = "
                            f"{size / moves:.0f} B/move")
            print("; ".join(line) + f" (load {os.getloadavg()[0]:.1f})", flush=True)
        for tables, c in costs.items():
            print(f"K = {k}, record_tables={tables}: median cost {statistics.median(c):.0%} "
                  f"(min {min(c):.0%}, max {max(c):.0%}); target <= 10%")


if __name__ == "__main__":
    main()
