"""Registry of the package's executables (``ros2 run boxpush_ros <name>``).

Pure module: stdlib only, no imports at all, so that ``setup.py`` can load it
without importing the ``boxpush_ros`` package (which may import numpy).

Every entry maps an executable name to ``"module.path:function"``; the function
has the signature ``main(argv=None) -> int | None`` (argv excludes the program
name; the return value is the process exit code, None meaning 0).
"""

EXECUTABLES = {
    "train": "boxpush_ros.cli.train:main",
    "world_sim": "boxpush_ros.nodes.world_sim:main",
    "learner": "boxpush_ros.nodes.learner:main",
    # trial-batched teams: K trials per lockstep tick (msg_docs/step_protocol.md s11)
    "batch_world_sim": "boxpush_ros.nodes.batch:world_main",
    "batch_learner": "boxpush_ros.nodes.batch:learner_main",
    # several of the nodes above in one process (composition: a team's nodes together)
    "container": "boxpush_ros.nodes.container:main",
    "experiment": "boxpush_ros.cli.experiment:main",
    "analyze": "boxpush_ros.cli.analyze:main",
    "report": "boxpush_ros.cli.report:main",
    "recorder": "boxpush_ros.nodes.recorder:main",
    "replay": "boxpush_ros.cli.replay:main",
    "extract": "boxpush_ros.cli.extract:main",
    "explore": "boxpush_ros.cli.explore:main",
    "foxglove_bridge": "boxpush_ros.nodes.foxglove_bridge:main",
}
