"""The scene as a ``visualization_msgs/MarkerArray``: arena, obstacles, goal, start box."""

from __future__ import annotations

from geometry_msgs.msg import Point
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from ..team import protocol as P

SCENE_NS = "boxpush"


def _marker(mid, kind, stamp, rgba):
    m = Marker()
    m.header.frame_id, m.header.stamp = P.WORLD_FRAME, stamp
    m.ns, m.id, m.type, m.action = SCENE_NS, mid, kind, Marker.ADD
    m.pose.orientation.w = 1.0
    m.color = ColorRGBA(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
    return m


def scene_markers(world, stamp) -> MarkerArray:
    """Markers of a ``WorldSim``: id 0 arena outline, 1 goal, 2 start box, 3 the box (frame
    ``box``), 4+i robot i (frame ``robot_<i>``), 10+k obstacle k."""
    p = world.params
    arena = _marker(0, Marker.LINE_STRIP, stamp, (0.6, 0.6, 0.6, 1.0))
    arena.scale.x = 2.0
    arena.points = [Point(x=float(x), y=float(y)) for x, y in
                    ((0, 0), (p.arena_width, 0), (p.arena_width, p.arena_height),
                     (0, p.arena_height), (0, 0))]
    goal = _marker(1, Marker.CYLINDER, stamp, (0.0, 0.0, 0.0, 0.6))
    goal.pose.position.x, goal.pose.position.y = float(p.goal_x), float(p.goal_y)
    goal.scale.x = goal.scale.y = 2.0 * p.goal_radius
    goal.scale.z = 1.0
    box = _marker(2, Marker.CUBE, stamp, (0.8, 0.6, 0.2, 0.5))
    box.pose.position.x, box.pose.position.y = float(p.start_x), float(p.start_y)
    box.scale.x, box.scale.y, box.scale.z = float(p.box_length), float(p.box_width), 1.0
    markers = [arena, goal, box]
    # placed by the transforms (team/frames.py): the box and each robot's contact point,
    # frame-locked so that they move with /tf (bags, foxglove_bridge)
    moving = _marker(3, Marker.CUBE, stamp, (0.2, 0.4, 0.9, 0.7))
    moving.header.frame_id, moving.frame_locked = P.BOX_FRAME, True
    moving.scale.x, moving.scale.y, moving.scale.z = float(p.box_length), float(p.box_width), 2.0
    markers.append(moving)
    for i in range(world.spec.n_robots):
        robot = _marker(4 + i, Marker.SPHERE, stamp, (0.1, 0.7, 0.2, 1.0))
        robot.header.frame_id, robot.frame_locked = P.robot_frame(i), True
        robot.scale.x = robot.scale.y = robot.scale.z = 12.0
        markers.append(robot)
    for k, (ox, oy) in enumerate(world.obstacles):
        obs = _marker(10 + k, Marker.CYLINDER, stamp, (0.9, 0.1, 0.1, 1.0))
        obs.pose.position.x, obs.pose.position.y = float(ox), float(oy)
        obs.scale.x = obs.scale.y = 2.0 * p.obstacle_radius
        obs.scale.z = 5.0
        markers.append(obs)
    return MarkerArray(markers=markers)
