"""Imported by the team's forkserver only (see :mod:`boxpush_ros.nodes.zygote`): the
import itself loads rclpy, the node modules and the compiled kernels."""

from .zygote import preload

preload()
