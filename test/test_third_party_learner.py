"""A third-party learner written from ``msg_docs/`` alone, run against ``world_sim``.

This file deliberately does not import anything of the package's learner code
(``boxpush_ros.team``, ``boxpush_ros.nodes.learner``). The learner below uses only
standard ROS message types, numpy and the topic contract documented in
``msg_docs/`` (README.md, learner_guide.md, step.md, scan.md, cmd.md, ready.md,
q_delta.md, q_table.md, episode.md, step_protocol.md). It proves that the docs
suffice to drive the world:

* the ready handshake (ready.md): latched ``Header`` with ``frame_id`` robot_<i>,
  sent once the step subscription and the cmd publisher are matched;
* one step record per observation (step.md: the fields, then every robot's 8 sector
  ranges), processed in strict tick order (learner_guide.md §2);
* the state (learner_guide.md §3) and a simple epsilon-greedy Q-learner of its own
  (its own random stream: not the reference learner's);
* commands as exact ``TwistStamped`` action effects (cmd.md), stamped with the
  observation they answer; none on ``episode_over``/``done``;
* ``q_delta`` per learning transition and a ``q_table`` snapshot per episode
  (q_delta.md, q_table.md), for ``single``/``separate`` nobody needs them.

The world runs as a subprocess (like ``ros2 run``); the learners run in-process in
their own rclpy Context on the test's private ROS domain.
"""
import math
import subprocess
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from geometry_msgs.msg import TwistStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import (  # noqa: E402
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from std_msgs.msg import Float64MultiArray, Header, MultiArrayDimension  # noqa: E402

from boxpush_ros.nodes.launch import executable_path  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]

# --- QoS, as in msg_docs/README.md "Topics" -------------------------------------
STEP_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
)
LATCHED_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
)
EPISODE_QOS = QoSProfile(
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
    depth=10000,
)

# --- record layouts (step.md, q_delta.md, episode.md, q_table.md) ---------------
STEP_FIELDS = (
    "stamp_sec,stamp_nanosec,tick,trial,episode,step,phase,acting_robot,reward,"
    "collided,reached_goal,episode_over,done,x,y,qz,qw"
).split(",")
S = {name: k for k, name in enumerate(STEP_FIELDS)}
DELTA_LABEL = (
    "stamp_sec,stamp_nanosec,trial,episode,step,robot,state,action,next_state,"
    "reward,terminal,value,sender"
)
PROGRESS_LABEL = "identity,trial,episode,tick"   # recovery.md
EPISODE_FIELDS = (
    "trial,episode,phase,iterations,rounds,reached_goal,return,collisions,"
    "layout_seed,learning_seed"
).split(",")
ALL_ROBOTS = -1
N_STATES = 8192
N_ACTIONS = 6
ROBOTS = {"single": 1, "separate": 3, "shared": 3, "cooperative": 3}

TIMEOUT = 120.0  # wall seconds for any wait in these tests


def _is_int(v):
    return math.isfinite(v) and float(v).is_integer()


def theta_bits(x, y, qz, qw, goal_x, goal_y):
    """learner_guide.md §3 / box_pose.md, exactly."""
    a = (math.atan2(goal_y - y, goal_x - x) - 2.0 * math.atan2(qz, qw)) % (2.0 * math.pi)
    return min(max(int(math.floor(a * (32 / (2.0 * math.pi)))), 0), 31)


def sector_code(ranges):
    """scan.md: sector 0 is the most significant bit."""
    return sum(1 << (7 - k) for k in range(8) if math.isfinite(ranges[k]))


def action_effects(step_length=10.0, rotation_step_deg=10.0):
    """cmd.md's table: (linear.x, linear.y, angular.z) for actions 0..5."""
    l = float(step_length)
    da = math.radians(rotation_step_deg)
    return [(l, 0.0, 0.0), (-l, 0.0, 0.0), (0.0, l, 0.0), (0.0, -l, 0.0),
            (0.0, 0.0, da), (0.0, 0.0, -da)]


class ThirdPartyLearner(Node):
    """Minimal epsilon-greedy Q-learner for robot ``robot_id`` (msg_docs only).

    Supports ``single`` and ``separate`` (own table, no peer exchange). It still
    publishes ``q_delta`` per learning transition and a ``q_table`` per episode, as the
    docs describe, although nobody needs them for these algorithms.
    """

    def __init__(self, robot_id, algorithm, *, context, seed=0, epsilon=0.3,
                 alpha=0.3, gamma=0.4, goal=(800.0, 700.0), step_length=10.0,
                 rotation_step_deg=10.0):
        super().__init__(f"third_party_learner_{robot_id}", context=context)
        assert algorithm in ("single", "separate"), algorithm
        self.i = robot_id
        self.algorithm = algorithm
        self.n = ROBOTS[algorithm]
        self.frame = f"robot_{robot_id}"
        # identity (recovery.md): random, 0 < identity < 2**52, new for every process
        self.identity = int(np.random.default_rng().integers(1, 2 ** 52))
        self.goal = goal
        self.effects = action_effects(step_length, rotation_step_deg)
        self.epsilon, self.alpha, self.gamma = epsilon, alpha, gamma
        self.rng = np.random.default_rng([seed, robot_id])
        self.q = np.zeros((N_STATES, N_ACTIONS))
        self.trial = None
        self.episode = None
        self.decisions = 0
        self.pending = None  # (stamp_sec, stamp_nanosec, trial, episode, step, s, a)

        # observations by stamp (learner_guide.md §2)
        self.steps = {}  # stamp_ns -> (17 fields, own 8 ranges)
        self.last_stamp = -1
        self.last_tick = None

        # bookkeeping for the test
        self.done = False
        self.ready_sent = False
        self.must_act = 0      # observations at which this robot had to act
        self.cmds_sent = 0
        self.cmd_stamps = []   # stamps of the commands, in order
        self.acted_ticks = []  # ticks of the observations acted on
        self.deltas_sent = 0
        self.tables_sent = 0
        self.processed = 0
        self.drops = {"malformed": 0, "foreign": 0, "stale": 0, "duplicate": 0}
        self.tick_gaps = 0

        base = f"/boxpush/robot_{robot_id}"
        self.step_sub = self.create_subscription(
            Float64MultiArray, "/boxpush/step", self._on_step, STEP_QOS)
        self.cmd_pub = self.create_publisher(TwistStamped, f"{base}/cmd", STEP_QOS)
        self.delta_pub = self.create_publisher(
            Float64MultiArray, f"{base}/q_delta", STEP_QOS)
        self.table_pub = self.create_publisher(
            Float64MultiArray, f"{base}/q_table", LATCHED_QOS)
        self.ready_pub = self.create_publisher(Header, f"{base}/ready", LATCHED_QOS)
        # recovery.md (progress): the identity at once; trial/episode/tick -1 (this learner does not
        # keep episode starts, so a restarted world starts it afresh)
        self.progress_pub = self.create_publisher(Float64MultiArray, f"{base}/progress",
                                                  LATCHED_QOS)
        progress = Float64MultiArray()
        progress.layout.dim = [MultiArrayDimension(label=PROGRESS_LABEL, size=4, stride=4)]
        progress.data = [float(self.identity), -1.0, -1.0, -1.0]
        self.progress_pub.publish(progress)
        self.ready_timer = self.create_timer(0.02, self._check_ready)

    # -- handshake (ready.md) ----------------------------------------------------
    def _check_ready(self):
        if self.ready_sent:
            return
        if (self.step_sub.get_publisher_count() >= 1
                and self.cmd_pub.get_subscription_count() >= 1):
            # single/separate: no q_delta conditions; this learner does not subscribe
            # to its own q_table and has no observers, so no q_table condition.
            msg = Header()
            msg.frame_id = self.frame
            msg.stamp.sec, msg.stamp.nanosec = divmod(self.identity, 1_000_000_000)
            self.ready_pub.publish(msg)
            self.ready_sent = True
            self.ready_timer.cancel()

    # -- receiver (step.md receiver rules) ---------------------------------------
    def _on_step(self, msg):
        d = tuple(msg.data)
        if len(d) != 17 + 8 * self.n:
            self.drops["malformed"] += 1
            return
        fields, ranges = d[:17], d[17 + 8 * self.i:17 + 8 * (self.i + 1)]
        if (not all(math.isfinite(v) for v in fields) or not _is_int(d[0]) or not _is_int(d[1])
                or not all(v >= 0.0 for v in ranges)):
            self.drops["malformed"] += 1
            return
        stamp = int(d[0]) * 1_000_000_000 + int(d[1])
        if stamp <= self.last_stamp:
            self.drops["stale"] += 1
            return
        if stamp in self.steps:
            self.drops["duplicate"] += 1
            return
        self.steps[stamp] = (fields, ranges)
        self._drain()

    def _drain(self):
        """Process complete observations in tick order; commands first, then the rest."""
        out_cmds, out_rest = [], []
        while not self.done:
            if not self.steps:
                break
            stamp = min(self.steps)
            d, ranges = self.steps[stamp]
            tick = int(d[S["tick"]])
            if self.last_tick is not None and tick != self.last_tick + 1:
                # a gap: wait for the late message (learner_guide.md §2)
                self.tick_gaps += 1
                break
            del self.steps[stamp]
            self.last_stamp, self.last_tick = stamp, tick
            self._process(d, ranges, out_cmds, out_rest)
        for m in out_cmds:
            self.cmd_pub.publish(m)
            self.cmds_sent += 1
            self.cmd_stamps.append((m.header.stamp.sec, m.header.stamp.nanosec))
        for pub, m in out_rest:
            pub.publish(m)

    # -- one observation (learner_guide.md §4) -----------------------------------
    def _process(self, f, ranges, out_cmds, out_rest):
        self.processed += 1
        if f[S["done"]] == 1.0:
            self.done = True
            self.steps.clear()
            return
        trial, episode = int(f[S["trial"]]), int(f[S["episode"]])
        if trial != self.trial:
            self.q[:] = 0.0
            self.decisions = 0
            self.trial = trial
            self.episode = None
        if episode != self.episode:
            self.pending = None
            self.episode = episode
        x, y, qz, qw = f[S["x"]], f[S["y"]], f[S["qz"]], f[S["qw"]]
        s_now = theta_bits(x, y, qz, qw, *self.goal) + 32 * sector_code(ranges)
        learns = f[S["phase"]] == 0.0

        if self.pending is not None:
            sec, nsec, p_trial, p_ep, p_step, s, a = self.pending
            self.pending = None
            if learns:
                r = f[S["reward"]]
                terminal = f[S["reached_goal"]] == 1.0
                target = r if terminal else r + self.gamma * float(self.q[s_now].max())
                self.q[s, a] += self.alpha * (target - self.q[s, a])
                out_rest.append((self.delta_pub, self._delta(
                    sec, nsec, p_trial, p_ep, p_step, s, a, s_now, r, terminal,
                    float(self.q[s, a]))))

        if f[S["episode_over"]] == 1.0:
            out_rest.append((self.table_pub, self._snapshot()))
            return  # no command on an episode_over tick
        acting = int(f[S["acting_robot"]])
        if acting != ALL_ROBOTS and acting != self.i:
            return
        self.must_act += 1
        self.acted_ticks.append(int(f[S["tick"]]))
        eps = self.epsilon if learns else 0.0
        row = self.q[s_now]
        if self.rng.random() < eps:
            a = int(self.rng.integers(N_ACTIONS))
        else:
            best = np.flatnonzero(row == row.max())
            a = int(best[self.rng.integers(len(best))])
        self.decisions += 1
        cmd = TwistStamped()
        cmd.header.stamp.sec = int(f[S["stamp_sec"]])
        cmd.header.stamp.nanosec = int(f[S["stamp_nanosec"]])
        cmd.header.frame_id = self.frame
        cmd.twist.linear.x, cmd.twist.linear.y, cmd.twist.angular.z = self.effects[a]
        cmd.twist.linear.z = float(self.identity)
        out_cmds.append(cmd)
        self.pending = (int(f[S["stamp_sec"]]), int(f[S["stamp_nanosec"]]), trial,
                        episode, int(f[S["step"]]), s_now, a)

    def _delta(self, sec, nsec, trial, episode, step, s, a, s2, r, terminal, value):
        m = Float64MultiArray()
        m.layout.dim = [MultiArrayDimension(label=DELTA_LABEL, size=13, stride=13)]
        m.layout.data_offset = 0
        m.data = [float(sec), float(nsec), float(trial), float(episode), float(step),
                  float(self.i), float(s), float(a), float(s2), float(r),
                  1.0 if terminal else 0.0, float(value), float(self.identity)]
        self.deltas_sent += 1
        return m

    def _snapshot(self):
        m = Float64MultiArray()
        m.layout.dim = [
            MultiArrayDimension(label="tables", size=1, stride=N_STATES * N_ACTIONS),
            MultiArrayDimension(label="states", size=N_STATES, stride=N_STATES * N_ACTIONS),
            MultiArrayDimension(label="actions", size=N_ACTIONS, stride=N_ACTIONS),
        ]
        m.layout.data_offset = 5
        head = np.array([self.trial, self.episode, self.i, self.decisions, 1.0])
        m.data = np.concatenate([head, self.q.ravel()]).tolist()
        self.tables_sent += 1
        return m


class EpisodeWatcher(Node):
    """Collects /boxpush/episode summaries (latched, episode.md)."""

    def __init__(self, context):
        super().__init__("third_party_episode_watcher", context=context)
        self.summaries = []
        self.bad = 0
        self.create_subscription(
            Float64MultiArray, "/boxpush/episode", self._on, EPISODE_QOS)

    def _on(self, msg):
        d = list(msg.data)
        if len(d) != 10 or not all(math.isfinite(v) for v in d):
            self.bad += 1
            return
        self.summaries.append(dict(zip(EPISODE_FIELDS, d)))


def _run(ros_env, tmp_path, algorithm, episodes=3, max_iterations=100):
    env = dict(ros_env)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    domain = int(env["ROS_DOMAIN_ID"])
    n = ROBOTS[algorithm]
    err_path = tmp_path / f"world_{algorithm}.stderr"
    out_path = tmp_path / f"world_{algorithm}.stdout"
    cmd = [executable_path("world_sim"), "--ros-args",
           "-p", f"algorithm:={algorithm}",
           "-p", f"episodes:={episodes}",
           "-p", f"max_iterations:={max_iterations}",
           "-p", "trials:=1",
           "-p", "observers:=1",          # our EpisodeWatcher
           "-p", "exit_when_done:=true"]
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    executor = SingleThreadedExecutor(context=ctx)
    learners = [ThirdPartyLearner(i, algorithm, context=ctx, seed=7) for i in range(n)]
    watcher = EpisodeWatcher(ctx)
    nodes = learners + [watcher]
    for node in nodes:
        executor.add_node(node)
    with open(err_path, "wb") as err, open(out_path, "wb") as out:
        world = subprocess.Popen(cmd, env=env, stdout=out, stderr=err)
    t0 = time.monotonic()
    rc = None
    try:
        deadline = t0 + TIMEOUT
        # spin until every learner saw done and the world exited (it waits for the
        # acknowledgement of episode/step after done, so keep spinning meanwhile)
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
            if all(lr.done for lr in learners):
                rc = world.poll()
                if rc is not None:
                    break
            elif world.poll() is not None:
                rc = world.returncode
                break
        # drain the latched episode summaries for a moment if some are missing
        expected = episodes + 1
        extra = time.monotonic() + 5.0
        while len(watcher.summaries) < expected and time.monotonic() < extra:
            executor.spin_once(timeout_sec=0.02)
    finally:
        if world.poll() is None:
            world.kill()
            world.wait(timeout=10)
        elapsed = time.monotonic() - t0
        for node in nodes:
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
        rclpy.shutdown(context=ctx)
    stderr = err_path.read_text(errors="replace")
    return dict(rc=rc, world_rc=world.returncode, stderr=stderr, learners=learners,
                summaries=watcher.summaries, bad=watcher.bad, elapsed=elapsed)


def _check(res, algorithm, episodes=3, max_iterations=100):
    stderr = res["stderr"]
    tail = stderr[-3000:]
    assert res["rc"] is not None, f"world did not finish within {TIMEOUT} s:\n{tail}"
    assert res["world_rc"] == 0, f"world exit code {res['world_rc']}:\n{tail}"
    learners = res["learners"]
    for lr in learners:
        assert lr.ready_sent, f"robot {lr.i} never became ready"
        assert lr.done, f"robot {lr.i} never saw done"
    # 3 training episodes + the greedy evaluation (greedy_eval defaults to true)
    summ = sorted(res["summaries"], key=lambda s: (s["trial"], s["episode"]))
    assert res["bad"] == 0
    assert len(summ) == episodes + 1, summ
    assert [int(s["episode"]) for s in summ] == list(range(episodes + 1))
    assert [int(s["phase"]) for s in summ] == [0] * episodes + [1]
    for s in summ:
        assert 1 <= s["iterations"] <= max_iterations, s
        assert s["rounds"] == s["iterations"], s  # not cooperative
    total_moves = sum(int(s["iterations"]) for s in summ)
    for lr in learners:
        # one command per observation where the robot had to act, each a distinct stamp
        assert lr.cmds_sent == lr.must_act, (lr.i, lr.cmds_sent, lr.must_act)
        assert len(set(lr.cmd_stamps)) == lr.cmds_sent
        # every move of a joint step needs every robot's command: none was wasted
        assert lr.cmds_sent == total_moves, (lr.i, lr.cmds_sent, total_moves)
        # one delta per learning transition (training only), one table per episode
        train_moves = sum(int(s["iterations"]) for s in summ if s["phase"] == 0)
        assert lr.deltas_sent == train_moves
        assert lr.tables_sent == episodes + 1
        assert lr.drops == {"malformed": 0, "foreign": 0, "stale": 0, "duplicate": 0}
        # every tick processed: moves + one episode_over per episode + done
        assert lr.processed == total_moves + (episodes + 1) + 1
    # the world warns "dropped robot i's command" for each command it rejects, and its
    # final line counts every dropped message ("dropped: none" when there were none)
    assert "dropped robot" not in stderr, f"world dropped commands:\n{tail}"
    assert "dropped: none" in stderr, f"world's final line counts drops:\n{tail}"


def test_third_party_single(ros_env, tmp_path):
    res = _run(ros_env, tmp_path, "single")
    print(f"single: {res['elapsed']:.2f} s, summaries {res['summaries']}")
    _check(res, "single")


def test_third_party_separate_team(ros_env, tmp_path):
    res = _run(ros_env, tmp_path, "separate")
    print(f"separate: {res['elapsed']:.2f} s")
    _check(res, "separate")
