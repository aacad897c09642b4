"""``extract``: one trial of a trial-batched bag as a single-trial bag, for viewers.

    python -m boxpush_ros extract runs/<run>/ros/bags/cooperative --trial 7 --out runs/coop7
    ros2 run boxpush_ros extract BAG --trial 7 --out DIR

A batched world (the default of ``experiment --trials N`` and of ``scripts/reproduce``)
records K worlds per step record and publishes no tool topics, so Foxglove shows no
box in its bag.  ``extract`` writes trial N as a single-trial world would have recorded
it (analysis/trial_view.py): its step records, /clock, box pose, scans, /tf, the scene,
its episode summaries and Q-table snapshots.  Foxglove opens the result with the
shipped layout, ``analyze`` reads it, and ``replay`` plays it (``replay BAG --trial N``
plays the view of a batched bag directly, without writing one).
"""

from __future__ import annotations

import json
import sys
from types import SimpleNamespace

from .common import CliError, Parser, run_cli

PROG = "extract"


def build_parser() -> Parser:
    p = Parser(prog=PROG, description="Write one trial of a trial-batched bag as a "
                                      "single-trial bag (for Foxglove, analyze, replay).")
    p.add_argument("bag", help="a trial-batched bag directory (metadata.yaml + .mcap)")
    p.add_argument("--trial", type=int, required=True, metavar="N", help="the trial to extract")
    p.add_argument("--out", required=True, metavar="DIR", help="the new bag directory")
    p.add_argument("--quiet", action="store_true")
    return p


def open_view(path: str, trial: int):
    """The :class:`~boxpush_ros.analysis.trial_view.TrialView`, or CliError (one line)."""
    from ..analysis.trial_view import TrialViewError, open_trial_view
    try:
        return open_trial_view(path, trial)
    except TrialViewError as e:
        raise CliError(str(e)) from None


def scene_bytes(view) -> bytes:
    """The trial's ``/boxpush/scene`` (nodes/scene.py, as world_sim publishes it)."""
    from builtin_interfaces.msg import Time
    from rclpy.serialization import serialize_message

    from ..core.algorithms import get_spec
    from ..nodes.scene import scene_markers
    world = SimpleNamespace(params=view.params, spec=get_spec(view.algorithm),
                            obstacles=view.obstacles)
    return serialize_message(scene_markers(world, Time()))


def view_messages(view):
    """(topic, log time, bytes): the scene first (at the trial's first tick), then the
    view's messages."""
    from ..team import protocol as P
    first = True
    for topic, t, data in view.messages():
        if first:
            yield P.SCENE_TOPIC, t, scene_bytes(view)
            first = False
        yield topic, t, data


def extract(argv=None) -> int:
    args = build_parser().parse_args(argv)
    view = open_view(args.bag, args.trial)
    from ..bag import BagError, BagWriter
    from ..nodes import qos
    from ..team import protocol as P
    profiles = {name: getattr(qos, q) for name, (_t, q) in P.team_topics(view.n_robots).items()}
    profiles[P.TF_TOPIC] = qos.STEP_QOS
    # the source's metadata (params, algorithm, base_seed), one trial, and where from
    custom = dict(view.custom, trials="1",
                  view_of=json.dumps({"bag": args.bag, "trial": args.trial}))
    try:
        bag = BagWriter(args.out, custom_data=custom)
    except (BagError, OSError) as e:
        raise CliError(f"--out: {e}") from None
    count = 0
    with bag:
        for topic, type_name in view.topic_types.items():
            bag.add_topic(topic, type_name, profiles.get(topic))
        for topic, t, data in view_messages(view):
            bag.write(topic, data, t)
            count += 1
    if not args.quiet:
        print(f"{PROG}: trial {args.trial} of {args.bag} ({view.algorithm}): {count} messages "
              f"-> {args.out}", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    return run_cli(extract, argv, PROG)


if __name__ == "__main__":
    sys.exit(main())
