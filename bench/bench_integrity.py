"""Benchmark (not a test): what the team key costs per message (team/integrity.py).

    .venv/bin/python bench/bench_integrity.py [--repeat 5] [--trials 30] [--teams N]

CPU microseconds (process time, so the machine's load moves them little) of signing
and checking each lockstep message as the nodes do it, without a key (the plain
encoder) and with one, for a cooperative team: K = 1 (step record, command,
delta, progress) and K = ``--trials`` (batched step record, batched command, batched
delta) and a snapshot; then the added CPU per tick of a K = 1 cooperative team (the
world signs a step record and checks a command; each learner checks a step record and,
a third of the ticks, signs a command and a delta and checks two deltas).  Medians over
``--repeat`` rounds.

``--teams N``: then N pairs of K = 1 cooperative teams (separate processes started
through bench/cpu_wrap.py, 10 episodes of at most 500 moves), one with a team key and
one without, alternating which goes first: the median keyed / unkeyed ratio of the
moves/s once running and of the CPU microseconds per box move (every process, every
thread; the figure the machine's load moves least).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from boxpush_ros.core.state import N_STATES  # noqa: E402
from boxpush_ros.core.world import N_ACTIONS  # noqa: E402
from boxpush_ros.team import cdr  # noqa: E402
from boxpush_ros.team import integrity as I  # noqa: E402
from boxpush_ros.team import protocol as P  # noqa: E402

KEY = b"0123456789abcdef0123456789abcdef"


def cpu_us(fn, n: int) -> float:
    t0 = time.process_time()
    for _ in range(n):
        fn()
    return 1e6 * (time.process_time() - t0) / n


def array_costs(topic, dims, count, data_offset=0, n=20000):
    """(encode without key, encode with key, check with key) CPU us per message."""
    values = np.linspace(0.0, 1.0, count)
    plain = cdr.Float64ArrayEncoder(dims, count, data_offset)
    signed = I.array_codec(KEY, topic, dims, count, data_offset)
    data = signed.encode(values)
    check = I.array_check(KEY, topic, dims, count, data_offset)
    assert check(data) is None
    return (cpu_us(lambda: plain.encode(values), n), cpu_us(lambda: signed.encode(values), n),
            cpu_us(lambda: check(data), n))


def frame_costs(n=20000):
    """(sign, check) CPU us of a command's frame MAC."""
    topic = P.robot_topic(0, "cmd")

    def sign():
        return I.signed_frame(KEY, topic, "robot_0", I.twist_payload(1, 2, 10.0, 0.0, 0.0, 3.0))
    frame = sign()
    return cpu_us(sign, n), cpu_us(lambda: I.open_frame(
        KEY, topic, frame, I.twist_payload(1, 2, 10.0, 0.0, 0.0, 3.0)), n)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--teams", type=int, default=0, help="pairs of K = 1 team runs")
    a = ap.parse_args()
    k, n_rob = a.trials, 3
    cases = {
        "step K=1": (P.STEP_TOPIC, P.step_layout(n_rob), P.step_length(n_rob)),
        "delta K=1": (P.robot_topic(1, "q_delta"), P.DELTA_LAYOUT, len(P.DELTA_FIELDS)),
        f"step K={k}": (P.STEP_TOPIC, P.batched_layout(P.step_layout(n_rob), k),
                        k * P.step_length(n_rob)),
        f"cmd_batch K={k}": (P.robot_topic(0, "cmd_batch"),
                             P.batched_layout(P.BATCH_COMMAND_LAYOUT, k),
                             k * len(P.BATCH_COMMAND_FIELDS)),
        f"delta K={k}": (P.robot_topic(1, "q_delta"), P.batched_layout(P.DELTA_LAYOUT, k),
                         k * len(P.DELTA_FIELDS)),
    }
    rounds = {name: [] for name in cases}
    snap, frames = [], []
    print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
    for _ in range(a.repeat):
        for name, case in cases.items():
            rounds[name].append(array_costs(*case))
        snap.append(array_costs(P.robot_topic(0, "q_table"), P.snapshot_layout(1),
                                len(P.SNAPSHOT_HEADER) + N_STATES * N_ACTIONS,
                                len(P.SNAPSHOT_HEADER), n=200))
        frames.append(frame_costs())
    med = {name: [statistics.median(r[i] for r in rs) for i in range(3)]
           for name, rs in {**rounds, "snapshot": snap}.items()}
    for name, (plain, signed, check) in med.items():
        print(f"  {name}: encode {plain:.2f} us, signed {signed:.2f} us (+{signed - plain:.2f}),"
              f" check {check:.2f} us")
    sign_f, check_f = (statistics.median(f[i] for f in frames) for i in range(2))
    print(f"  cmd K=1 frame: sign {sign_f:.2f} us, check {check_f:.2f} us")
    step, delta = med["step K=1"], med["delta K=1"]
    world = (step[1] - step[0]) + check_f
    learner = step[2] + ((delta[1] - delta[0]) + sign_f + 2 * delta[2]) / 3
    print(f"K = 1 cooperative, added CPU per tick: world {world:.1f} us, each learner "
          f"{learner:.1f} us, team {world + 3 * learner:.1f} us (load "
          f"{os.getloadavg()[0]:.1f} at the end)")
    if a.teams:
        team_pairs(a.teams)


def team_pairs(n: int):
    """K = 1 cooperative teams with and without a key, alternated (bench_batch.team_run)."""
    sys.path.insert(0, os.path.join(ROOT, "bench"))
    from bench_batch import team_run
    from boxpush_ros.core.params import ModelParams
    params = ModelParams().with_overrides({"episodes": "10", "max_iterations": "500"})
    rate, cpu = [], []
    for rep in range(n):
        got, procs = {}, {}
        for keyed in ((True, False) if rep % 2 == 0 else (False, True)):
            procs[keyed] = []
            got[keyed] = team_run(params, "cooperative", 1, False, True, team_key=keyed,
                                  per_process=procs[keyed])
        rate.append(got[True][0] / got[False][0])
        cpu.append(got[True][3] / got[False][3])
        print(f"[{rep + 1}/{n}] K = 1 cooperative: key {got[True][0]:.0f} moves/s "
              f"{got[True][3]:.0f} CPU-us/move, no key {got[False][0]:.0f} moves/s "
              f"{got[False][3]:.0f} CPU-us/move (load {os.getloadavg()[0]:.1f}); per process "
              f"(the world lowest) key {[round(c) for c in procs[True]]}, no key "
              f"{[round(c) for c in procs[False]]}", flush=True)
    print(f"K = 1 keyed / unkeyed: rate median {statistics.median(rate):.3f} "
          f"({', '.join(f'{r:.3f}' for r in rate)}), CPU per move median "
          f"{statistics.median(cpu):.3f} ({', '.join(f'{c:.3f}' for c in cpu)})")


if __name__ == "__main__":
    main()
