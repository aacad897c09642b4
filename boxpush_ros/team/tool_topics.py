"""The tools-only messages of one tick as CDR bytes: ``/clock``, the box pose, each
robot's scan and ``/tf``.

No boxpush node reads them (a learner reads everything it needs from the step record);
a single-trial ``world_sim`` publishes them for viewers (Foxglove, rviz, recorders) and
writes them into its bags.  A trial-batched world publishes none (msg_docs/step_protocol.md
section 11), so a trial's view of a batched bag (``nodes/trial_view.py``) rebuilds them
from that trial's step rows, whose fields hold the same values.  Both encode them here.
"""

from __future__ import annotations

import math

import numpy as np

from ..core.state import N_SECTORS
from . import cdr, frames
from . import protocol as P

__all__ = ["ToolEncoders"]

_FIELD = {f: i for i, f in enumerate(P.STEP_FIELDS)}


class ToolEncoders:
    """Encoders of one team's per-tick tool messages.

    Args:
        n_robots: the team's robots (one scan and one ``robot_<i>`` frame each).
        sensing_radius: the scans' ``range_max`` (``ModelParams.sensing_radius``).
        contacts: (n_robots, 2) contact points in the box frame (``WorldSim.contacts``),
            the ``box -> robot_<i>`` transforms of ``/tf`` (team/frames.py).
    """

    def __init__(self, n_robots: int, sensing_radius: float, contacts):
        self.n_robots = n_robots
        self.contacts = np.asarray(contacts, dtype=np.float64).reshape(n_robots, 2).tolist()
        self.pose = cdr.PoseStampedEncoder(P.WORLD_FRAME)
        increment = 2.0 * math.pi / N_SECTORS
        self.scans = [cdr.LaserScanEncoder(P.robot_frame(i), N_SECTORS, 0.0,
                                           (N_SECTORS - 1) * increment, increment, 0.0,
                                           float(sensing_radius))
                      for i in range(n_robots)]
        self.tf = cdr.TFMessageEncoder(frames.frame_pairs(n_robots))
        self.scan_topics = [P.robot_topic(i, "scan") for i in range(n_robots)]

    def clock(self, sec: int, nsec: int) -> bytes:
        return cdr.clock_bytes(sec, nsec)

    def box_pose(self, sec: int, nsec: int, pose) -> bytes:
        """``pose``: the box's (x, y, qz, qw)."""
        return self.pose.encode(sec, nsec, *pose)

    def scan(self, robot: int, sec: int, nsec: int, ranges) -> bytes:
        """``ranges``: robot ``robot``'s 8 sector ranges (a list of floats)."""
        return self.scans[robot].encode(sec, nsec, ranges)

    def transforms(self, sec: int, nsec: int, pose) -> bytes:
        """``/tf``: world -> box at ``pose``, box -> robot_<i> at the contact points."""
        return self.tf.encode(sec, nsec, frames.frame_transforms(pose, self.contacts))

    def from_step(self, values) -> list:
        """[(topic, bytes)] of every tool message of the tick whose single-trial step
        record has ``values`` (``protocol.pack_step``: the fields, then the ranges), in
        the order world_sim publishes them: /clock, box pose, the scans, /tf."""
        v = np.asarray(values, dtype=np.float64)
        sec, nsec = int(v[_FIELD["stamp_sec"]]), int(v[_FIELD["stamp_nanosec"]])
        pose = tuple(float(v[_FIELD[f]]) for f in ("x", "y", "qz", "qw"))
        ranges = v[len(P.STEP_FIELDS):].reshape(self.n_robots, N_SECTORS)
        out = [(P.CLOCK_TOPIC, self.clock(sec, nsec)),
               (P.BOX_POSE_TOPIC, self.box_pose(sec, nsec, pose))]
        out += [(self.scan_topics[i], self.scan(i, sec, nsec, ranges[i].tolist()))
                for i in range(self.n_robots)]
        out.append((P.TF_TOPIC, self.transforms(sec, nsec, pose)))
        return out
