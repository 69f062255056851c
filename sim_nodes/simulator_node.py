"""The generic simulator node: runs whole episodes of one testbed at the learner's latest policy.

One executable per testbed (``lqr_sim``, ``cartpole_sim``, ``mountain_car_sim``,
``acrobot_sim``) builds a :class:`SimulatorNode` for its testbed.  Any number of
simulators of one testbed can run at once: give each a distinct ``name`` (it is
the sender in the trial ids ``<name>/<policy_id>/<k>``) and a distinct ``seed``.

Parameters
----------
name : str
    Sender name in the trial ids (default: the node name, ``sim_<testbed>``).
seed : int
    Seed of the simulator's one random generator (default 0).
episode_delay : float
    Seconds to wait after each simulated episode before publishing it, to emulate
    a real robot's long trial (default 0).
incarnation : int
    0 on the first start; when a simulator is restarted during a run with the same
    ``name`` and ``seed``, pass 1, 2, ...: the sender becomes ``<name>.r<incarnation>``
    and the generator ``default_rng([seed, incarnation])`` (see
    :class:`isps_ros.episodes.EpisodeSource`).  Restarted without it, the first
    trial ids it sends for a policy its previous life ran are refused as duplicates
    (never counted twice), and it resumes after the learner's next re-request.
outbox_size : int
    Most trials kept unacknowledged (default 100).  When that many are waiting
    for the learner's ``/isps/ack`` the simulator starts no new episode and keeps
    resending; no trial is dropped (:class:`isps_ros.episodes.Outbox`).
ack_timeout : float
    Seconds without an acknowledgement before a trial is sent again (default 5).
ledger : str
    Optional file: one line per ``sent``/``resent``/``ack`` event (default: none).

Every trial published is logged at DEBUG (``sent trial <id>``; a resend ``re-published
trial <id>``; ``--ros-args --log-level <node name>:=debug``) and the totals are printed at
exit (``sent <n> trials`` and ``outbox: <a> acknowledged, <r> refused, <u> unacknowledged,
<k> resends``): the ledger a post-mortem compares with the bag (the ``ledger`` parameter
writes one line per event, whatever the log level).  One SIGINT or SIGTERM stops the node
(:mod:`isps_ros.node_glue`).

When the learner acknowledges other senders' trials but none of this simulator's for
``SILENCE_WINDOW`` x ``ack_timeout`` seconds while some wait, one WARN says that the learner does
not receive this simulator's trials, with the trial subscriptions matched and the Fast DDS port
segments this process maps that were unlinked (:class:`isps_ros.episodes.SilenceWatch`;
docs/reliability.md, "Known limits").

Episodes run on a worker thread, so the subscription keeps receiving policy
updates while an episode runs; the decision logic (which policy, how many
episodes, trial ids, random numbers) is :class:`isps_ros.episodes.EpisodeSource`.
"""
from __future__ import annotations

import sys
import threading

import rclpy
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node

from isps_ros import launch, node_glue, wire
from isps_ros.episodes import EpisodeSource, Outbox, SilenceWatch

#: seconds (in units of ack_timeout) of verdicts for other senders only before the "not heard" warning
SILENCE_WINDOW = 20


class StartupError(Exception):
    """Bad parameters: the node cannot start (exit status 2)."""


class SimulatorNode(Node):
    """Simulator of one testbed: subscribes to the policy, publishes trials.

    Parameters
    ----------
    testbed : str
        Registry name of the testbed.
    node_name : str or None
        Default ``sim_<testbed>``.  A subclass may override :meth:`_testbed` to declare
        the parameters that name the testbed (``gym_sim``: ``env_id`` and ``gym_*``).
    """

    def __init__(self, testbed: str, node_name: str | None = None, **kwargs):
        super().__init__(node_name or f"sim_{testbed}", **kwargs)
        self._started = False
        self.add_on_set_parameters_callback(self._on_set_parameters)
        try:
            self.declare_parameter("name", self.get_name(), ParameterDescriptor(
                description="sender name in the trial ids <name>/<policy_id>/<k>; unique per simulator",
                read_only=True))
            self.declare_parameter("seed", 0, ParameterDescriptor(
                description="seed of the simulator's random generator", read_only=True))
            self.declare_parameter("episode_delay", 0.0, ParameterDescriptor(
                description="seconds to wait after each episode before publishing it (emulates a real trial)",
                dynamic_typing=True))
            self.declare_parameter("incarnation", 0, ParameterDescriptor(
                description="0 on first start; 1, 2, ... when restarted during a run (sender <name>.r<k>)",
                read_only=True))
            self.declare_parameter("outbox_size", 100, ParameterDescriptor(
                description="most unacknowledged trials kept; when full no new episode starts", read_only=True))
            self.declare_parameter("ack_timeout", 5.0, ParameterDescriptor(
                description="seconds without an acknowledgement before a trial is sent again",
                read_only=True, dynamic_typing=True))
            self.declare_parameter("ledger", "", ParameterDescriptor(
                description="file for one line per sent/resent/ack event ('' = none)", read_only=True))
            self.testbed_name, options = self._testbed(testbed)
        except StartupError:
            raise
        except Exception as exc:  # InvalidParameterValueException / InvalidParameterTypeException
            raise StartupError(str(exc)) from None
        name = self.get_parameter("name").value
        self.episode_delay = float(self.get_parameter("episode_delay").value)
        try:
            self.source = EpisodeSource(self.testbed_name, name, self.get_parameter("seed").value,
                                        self.get_parameter("incarnation").value, testbed_options=options)
        except ValueError as exc:
            raise StartupError(str(exc)) from None
        name = self.source.name
        self.outbox = Outbox(self.get_parameter("outbox_size").value,
                             float(self.get_parameter("ack_timeout").value),
                             self.get_parameter("ledger").value or None)
        self._silence = SilenceWatch(SILENCE_WINDOW * self.outbox.ack_timeout)
        #: trials published so far (first sends)
        self.published = 0
        self._matched = False
        self._full_warned = False
        self._outbox_closed = False
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._pub = self.create_publisher(wire.message_class(wire.TOPIC_TYPES[wire.TRIAL_TOPIC]),
                                          wire.TRIAL_TOPIC, wire.qos_profile(wire.TRIAL_TOPIC))
        self._sub = self.create_subscription(
            wire.message_class(wire.TOPIC_TYPES[wire.POLICY_TOPIC]), wire.POLICY_TOPIC, self._on_policy,
            wire.qos_profile(wire.POLICY_TOPIC))
        self._sub_ack = self.create_subscription(
            wire.message_class(wire.TOPIC_TYPES[wire.ACK_TOPIC]), wire.ACK_TOPIC, self._on_ack,
            wire.qos_profile(wire.ACK_TOPIC))
        self._worker = threading.Thread(target=self._work, name=f"{name}-episodes", daemon=True)
        self._started = True
        self._worker.start()
        self.get_logger().info(f"simulator {name} ({self.testbed_name}), seed {self.source.seed}, "
                               f"episode_delay {self.episode_delay} s: waiting for {wire.POLICY_TOPIC}")

    def _testbed(self, testbed: str) -> tuple[str, dict]:
        """The testbed name and its ``make`` options (a subclass declares parameters for them)."""
        return testbed, {}

    def _on_set_parameters(self, params) -> SetParametersResult:
        for p in params:
            if p.name == "name":
                try:
                    wire.make_trial_id(p.value, "p0", 0) if isinstance(p.value, str) else None
                except ValueError:
                    return SetParametersResult(successful=False, reason=(
                        f"parameter name: {p.value!r} must match [A-Za-z0-9_.:-]{{1,128}} (no '/')"))
                if not isinstance(p.value, str):
                    return SetParametersResult(successful=False, reason="parameter name must be a string")
            elif p.name == "seed":
                if isinstance(p.value, bool) or not isinstance(p.value, int) or p.value < 0:
                    return SetParametersResult(successful=False,
                                               reason=f"parameter seed must be an integer >= 0, got {p.value!r}")
            elif p.name == "incarnation":
                if isinstance(p.value, bool) or not isinstance(p.value, int) or p.value < 0:
                    return SetParametersResult(successful=False,
                                               reason=f"parameter incarnation must be an integer >= 0, got {p.value!r}")
            elif p.name == "outbox_size":
                if isinstance(p.value, bool) or not isinstance(p.value, int) or p.value < 1:
                    return SetParametersResult(successful=False,
                                               reason=f"parameter outbox_size must be an integer >= 1, got {p.value!r}")
            elif p.name == "ack_timeout":
                v = p.value
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < 1e6:
                    return SetParametersResult(successful=False,
                                               reason=f"parameter ack_timeout must be seconds > 0, got {v!r}")
            elif p.name == "episode_delay":
                v = p.value
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < 1e6:
                    return SetParametersResult(successful=False,
                                               reason=f"parameter episode_delay must be seconds >= 0, got {v!r}")
                if self._started:
                    self.episode_delay = float(v)
        return SetParametersResult(successful=True)

    def _on_policy(self, msg) -> None:
        try:
            p = wire.decode_policy(msg, self.testbed_name, self.source.n_params)
        except wire.WireError as err:
            self.get_logger().warning(f"ignored policy message: {err}")
            return
        with self._lock:
            kind = self.source.on_policy(p)
            wanted = self.source.episodes_wanted()
        if kind == "new" and p.trials_wanted == 0:
            with self._lock:  # the learner drains now: whatever it has not acknowledged, send again at once
                self.outbox.resend_all()
            self.get_logger().info(f"policy {p.policy_id}: the learner's final policy (no trials wanted); idle")
        elif kind == "new":
            self.get_logger().info(f"policy {p.policy_id} (iteration {p.iteration}): "
                                   f"{p.trials_received}/{p.trials_wanted} trials received, running {wanted}")
        elif kind == "rerequest":
            self.get_logger().warning(f"policy {p.policy_id} re-requested ({p.trials_received}/"
                                      f"{p.trials_wanted} received): running {wanted} more")
        self._wake.set()

    def _on_ack(self, msg) -> None:
        try:
            verdicts = wire.decode_ack(msg)
        except wire.WireError as err:
            self.get_logger().warning(f"ignored ack message: {err}")
            return
        mine = []
        silent_for = None
        own = self.source.name + "/"
        with self._lock:
            for tid, verdict, digest in verdicts:
                if self.outbox.ack(tid, verdict, digest):
                    mine.append((tid, verdict))
                if tid.startswith(own):
                    self._silence.own()
                else:
                    silent_for = self._silence.foreign(len(self.outbox)) or silent_for
            pending = len(self.outbox)
        if silent_for is not None:
            unlinked = [n for n in launch.shm_segments()["deleted"] if n.startswith("fastrtps_port")]
            self.get_logger().warning(
                f"{pending} trials unacknowledged although the learner has acknowledged only other senders' "
                f"trials for {silent_for:.0f} s: it does not receive this simulator's trials "
                f"({self._pub.get_subscription_count()} trial subscriptions matched; Fast DDS port segments "
                f"mapped here but unlinked: {unlinked or 'none'}). They stay in the outbox and are resent; "
                "see docs/reliability.md, 'Known limits'")
        for tid, verdict in mine:
            if not wire.ack_verdict_ok(verdict):
                self.get_logger().warning(f"the learner refused trial {tid} ({verdict}); not sending it again")
        if mine:
            self._wake.set()

    def _send_due(self) -> bool:
        """Publish every outbox trial that is due; False if the context is shutting down."""
        with self._lock:
            due = self.outbox.due()
        for tid, msg, first in due:
            try:
                self._pub.publish(msg)
            except Exception:  # noqa: BLE001 - the context is shutting down
                return False
            if first:
                self.published += 1
                self.get_logger().debug(f"sent trial {tid}")
            else:
                self.get_logger().debug(f"re-published trial {tid} (no acknowledgement in "
                                       f"{self.outbox.ack_timeout:g} s)")
        return True

    def _work(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()
            # hold finished trials while no learner is matched (e.g. it is restarting); when one
            # appears again, send every unacknowledged trial at once
            matched = self._pub.get_subscription_count() >= 1
            if matched != self._matched:
                if matched and self.published:
                    with self._lock:
                        self.outbox.resend_all()
                elif not matched and len(self.outbox):
                    self.get_logger().warning(f"no learner subscribed to {wire.TRIAL_TOPIC}; holding "
                                              f"{len(self.outbox)} unacknowledged trials")
                self._matched = matched
            if not matched:
                self._stop.wait(0.1)
                continue
            if not self._send_due():
                return
            with self._lock:
                full = self.outbox.full
                wanted = 0 if full else self.source.episodes_wanted()
                trials = self.source.run_episodes(1) if wanted else []
                wait = self.outbox.next_due_in()
            if full and not self._full_warned:
                self.get_logger().warning(f"outbox full ({self.outbox.capacity} unacknowledged trials): no new "
                                          "episode until the learner acknowledges")
            self._full_warned = full
            if not trials:
                self._wake.wait(1.0 if wait is None else min(1.0, max(0.01, wait)))
                continue
            if self.episode_delay > 0 and self._stop.wait(self.episode_delay):
                return
            msg = self.source.to_msg(trials[0])
            with self._lock:
                self.outbox.add(trials[0].trial_id, msg, wire.message_digest(msg))

    def destroy_node(self):
        self._stop.set()
        self._wake.set()
        if self._worker.is_alive():
            self._worker.join(timeout=5.0)
        if not self._outbox_closed:
            self._outbox_closed = True
            ob = self.outbox
            print(f"[{self.source.name}] outbox: {ob.acked} acknowledged, {ob.refused} refused, "
                  f"{len(ob)} unacknowledged, {ob.resends} resends", flush=True)
            ob.close()  # the ledger names every unacknowledged trial
        return super().destroy_node()


def main(testbed: str, args=None, node_class=None) -> int:
    """Run a simulator node of ``testbed`` until Ctrl-C / SIGTERM; returns the exit status.

    ``node_class`` (default :class:`SimulatorNode`) is called with ``testbed``.
    """
    node_glue.init(args)
    node = None
    status = 0
    try:
        node = (node_class or SimulatorNode)(testbed)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        node_glue.spin_until(executor)
    except StartupError as exc:
        print(f"[{getattr(node_class, 'NODE_NAME', f'sim_{testbed}')}] error: {exc}", file=sys.stderr)
        status = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
            print(f"[{node.source.name}] sent {node.published} trials", flush=True)
        rclpy.try_shutdown()
    return status
