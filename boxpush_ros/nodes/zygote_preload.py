"""Imported by the team's forkserver only (see :mod:`boxpush_ros.nodes.zygote`): the
import itself loads rclpy, the node modules and the compiled kernels."""

import atexit

from .zygote import exit_at_once, preload

preload()
atexit.register(exit_at_once)      # registered last: the first thing the server's exit runs
