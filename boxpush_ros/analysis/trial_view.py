"""One trial of a trial-batched bag, as a single-trial world would have published it.

A batched world (``batch_world_sim``, msg_docs/step_protocol.md section 11) records K
worlds per step record and publishes no tool topics, so a viewer (Foxglove, rviz,
``replay``) sees no box in its bag.  Each row of a batched step record is exactly the
single-trial record of its world, so one trial's messages can be rebuilt from it:

- ``/boxpush/step``: the trial's row as a single-trial record (``step_layout``);
- ``/clock``, ``/boxpush/box_pose``, ``robot_<i>/scan``, ``/tf``: encoded from that row
  by :class:`~boxpush_ros.team.tool_topics.ToolEncoders`, as world_sim does;
- ``/boxpush/episode`` and each robot's ``q_table`` snapshots of the trial: the
  recorded bytes (they are per trial in batched bags too).

Each message's log time is the trial's own simulated time (the row's stamp), as in a
single-trial world's bag.  A row is taken once per tick of its world: the idle rows a
finished world keeps sending are skipped after its ``done`` row.  Commands and
Q-deltas are not part of the view (their batched rows have no single-trial message
with the same content: a command row holds the action, not the TwistStamped's
identity).  The scene (``/boxpush/scene``, a MarkerArray, which needs rclpy to
serialize) is added by the verbs (``cli/extract.py``) from :attr:`TrialView.obstacles`.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass
from typing import Iterator, Optional, Tuple

import numpy as np

from ..bag import BagError, BagReader
from ..core.params import ALGORITHMS, ModelParams
from ..core.algorithms import get_spec
from ..core.trials import trial_seeds
from ..core.world import generate_obstacles
from ..team import cdr
from ..team import protocol as P
from ..team.tool_topics import ToolEncoders
from .bagdata import params_from_custom, trials_per_record

__all__ = ["TrialView", "open_trial_view", "TrialViewError"]

_FIELD = {f: i for i, f in enumerate(P.STEP_FIELDS)}
FLOAT_ARRAY = "std_msgs/msg/Float64MultiArray"


class TrialViewError(ValueError):
    """The bag cannot give the view asked for (one line: what is wrong)."""


@dataclass
class TrialView:
    """What :func:`open_trial_view` found; :meth:`messages` yields the view."""
    path: str
    trial: int
    trials: list             # the trials the bag's step records hold
    algorithm: str
    params: ModelParams
    n_robots: int
    obstacles: np.ndarray    # (n, 2) the trial's obstacle centres (its layout seed)
    topic_types: dict        # every topic the view has -> its type (the scene included)
    custom: dict             # the bag's custom_data (params, algorithm, base_seed, ...)
    row_width: int = 0       # values per row of its step records (the actions: K > 1)

    def messages(self) -> Iterator[Tuple[str, int, bytes]]:
        """(topic, log time ns, serialized bytes) of the trial, in log-time order
        (the scene excepted: see the module docstring)."""
        with BagReader(self.path) as reader:
            rows = self._rows(reader)
            times = (rows[:, _FIELD["stamp_sec"]].astype(np.int64) * 1_000_000_000
                     + rows[:, _FIELD["stamp_nanosec"]].astype(np.int64))
            # an episode's summary and snapshots follow the record that ended it
            over = rows[:, _FIELD["episode_over"]] == 1.0
            ends = dict(zip(rows[over, _FIELD["episode"]].astype(int).tolist(),
                            times[over].tolist()))
            yield from heapq.merge(self._ticks(rows, times), self._per_trial(reader, ends),
                                   key=lambda m: m[1])

    def _rows(self, reader) -> np.ndarray:
        """The trial's step rows, one per tick of its world, then its done row.  Row k
        of every record is world k: the row is found by the trial field of the first
        record (a done row names the trial after the last, as a single-trial world's)."""
        width, single = self.row_width, P.step_length(self.n_robots)
        k = self.trials.index(self.trial)
        out, last_tick = [], None
        for msg in reader.messages(topics=[P.STEP_TOPIC]):
            values = cdr.float64_array_view(msg.data)
            if values is None or values.size != width * len(self.trials):
                continue
            row = values.reshape(-1, width)[k, :single]     # less the actions
            tick, done = int(row[_FIELD["tick"]]), row[_FIELD["done"]] == 1.0
            if tick != last_tick or done:
                out.append(row.copy())
                last_tick = tick
            if done:
                break
        return np.array(out).reshape(-1, single)

    def _ticks(self, rows, times) -> Iterator[Tuple[str, int, bytes]]:
        step = cdr.Float64ArrayEncoder(P.step_layout(self.n_robots), rows.shape[1])
        tools = ToolEncoders(self.n_robots, self.params.sensing_radius,
                             self.params.contacts(self.algorithm))
        for row, t in zip(rows, times.tolist()):
            yield P.STEP_TOPIC, t, step.encode(row.tolist())
            for topic, data in tools.from_step(row):
                yield topic, t, data

    def _per_trial(self, reader, ends) -> Iterator[Tuple[str, int, bytes]]:
        """The trial's episode summaries and snapshots (their first two values are
        trial and episode), at the time of the record that ended their episode."""
        topics = [P.EPISODE_TOPIC] + [P.robot_topic(i, "q_table") for i in range(self.n_robots)]
        for msg in reader.messages(topics=[t for t in topics if t in reader.topic_types]):
            head = cdr.float64_array_head(msg.data, 2)
            if head is None or int(head[0]) != self.trial:
                continue
            t = ends.get(int(head[1]))
            if t is not None:
                yield msg.topic, t, bytes(msg.data)


def open_trial_view(path: str, trial: int) -> TrialView:
    """The view of trial ``trial`` of the batched bag at ``path``.

    Raises :class:`TrialViewError` (one line) when the bag has no step records, is not
    trial-batched, lacks the parameters (``custom_data`` ``params``, written by
    ``experiment`` / ``record_metadata``) or does not hold ``trial``."""
    try:
        reader = BagReader(path)
    except BagError as e:
        raise TrialViewError(str(e)) from None
    try:
        if P.STEP_TOPIC not in reader.topic_types:
            raise TrialViewError(f"{path}: no {P.STEP_TOPIC} records")
        custom = reader.custom_data
        warnings = []
        params = params_from_custom(custom, warnings, path)
        if params is None:
            raise TrialViewError(warnings[0] if warnings else
                                 f"{path}: custom_data has no params; the view needs the "
                                 "run's parameters (record with experiment or record_metadata)")
        algorithm = custom.get("algorithm")
        if algorithm not in ALGORITHMS:
            raise TrialViewError(f"{path}: custom_data names no algorithm of {ALGORITHMS}")
        n_robots = get_spec(algorithm).n_robots
        first = next(iter(reader.messages(topics=[P.STEP_TOPIC])), None)
        values = None if first is None else cdr.float64_array_view(first.data)
        k = trials_per_record(first.data) if values is not None else 1
        width = values.size // k if values is not None else 0
        if k == 1 or values.size % k or width not in (P.step_length(n_robots),
                                                     P.batched_step_row(n_robots, k)):
            raise TrialViewError(f"{path}: its step records are not trial-batched "
                                 f"(rows of {P.step_length(n_robots)} values); open the "
                                 "bag itself")
        trials = [int(t) for t in values.reshape(-1, width)[:, _FIELD["trial"]]]
        if trial not in trials:
            raise TrialViewError(f"{path}: no trial {trial} (it holds trials "
                                 f"{trials[0]}..{trials[-1]})")
        layout_seed, _ = trial_seeds(int(custom.get("base_seed", 0)), trial)
        obstacles = np.asarray(generate_obstacles(params, layout_seed))
    finally:
        reader.close()
    types = {P.STEP_TOPIC: FLOAT_ARRAY, P.EPISODE_TOPIC: FLOAT_ARRAY,
             P.CLOCK_TOPIC: "rosgraph_msgs/msg/Clock",
             P.BOX_POSE_TOPIC: "geometry_msgs/msg/PoseStamped",
             P.TF_TOPIC: "tf2_msgs/msg/TFMessage",
             P.SCENE_TOPIC: "visualization_msgs/msg/MarkerArray"}
    for i in range(n_robots):
        types[P.robot_topic(i, "scan")] = "sensor_msgs/msg/LaserScan"
        types[P.robot_topic(i, "q_table")] = FLOAT_ARRAY
    return TrialView(path, trial, trials, algorithm, params, n_robots, obstacles, types,
                     dict(custom), width)
