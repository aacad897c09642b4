"""The frames of a team run, world -> box -> robot_<i>, without rclpy.

``world`` is the arena frame.  ``box`` sits at the box pose (its centre, x along the
box length).  ``robot_<i>`` sits at robot i's contact point on the box, with the box's
orientation: the scan's sector angles and the command's components are measured along
the box's axes from there (msg_docs/README.md, Conventions).  world_sim writes these
transforms into its bags as ``/tf`` (``tf2_msgs/msg/TFMessage``, team/cdr.py) and the
foxglove_bridge serves them live as ``foxglove.FrameTransforms``, both from this list.
"""

from __future__ import annotations

from . import protocol as P

IDENTITY = (0.0, 0.0, 0.0, 1.0)


def frame_pairs(n_robots: int) -> list:
    """(parent, child) of every transform, in the order :func:`frame_transforms` gives."""
    return [(P.WORLD_FRAME, P.BOX_FRAME)] + [(P.BOX_FRAME, P.robot_frame(i))
                                             for i in range(n_robots)]


def frame_transforms(pose, contacts) -> list:
    """[(translation (x, y, z), rotation (qx, qy, qz, qw)), ...] for :func:`frame_pairs`:
    world -> box at the box pose ``(x, y, qz, qw)``, box -> robot_i at contact point i
    ``(cx, cy)`` (box frame) with no rotation.  Values are passed through as given
    (floats; convert numpy arrays with ``.tolist()`` once)."""
    x, y, qz, qw = pose
    return [((x, y, 0.0), (0.0, 0.0, qz, qw))] + [
        ((cx, cy, 0.0), IDENTITY) for cx, cy in contacts]
