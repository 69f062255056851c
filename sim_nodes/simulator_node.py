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

Every trial published is logged at DEBUG (``sent trial <id>``; ``--ros-args
--log-level <node name>:=debug``) and the total is printed at exit (``sent <n>
trials``): the ledger a post-mortem compares with the bag.  One SIGINT or SIGTERM
stops the node (:mod:`isps_ros.node_glue`).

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

from isps_ros import node_glue, wire
from isps_ros.episodes import EpisodeSource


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
        #: trials published so far
        self.published = 0
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._pub = self.create_publisher(wire.message_class(wire.TOPIC_TYPES[wire.TRIAL_TOPIC]),
                                          wire.TRIAL_TOPIC, wire.qos_profile(wire.TRIAL_TOPIC))
        self._sub = self.create_subscription(
            wire.message_class(wire.TOPIC_TYPES[wire.POLICY_TOPIC]), wire.POLICY_TOPIC, self._on_policy,
            wire.qos_profile(wire.POLICY_TOPIC))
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
            self.get_logger().info(f"policy {p.policy_id}: the learner's final policy (no trials wanted); idle")
        elif kind == "new":
            self.get_logger().info(f"policy {p.policy_id} (iteration {p.iteration}): "
                                   f"{p.trials_received}/{p.trials_wanted} trials received, running {wanted}")
        elif kind == "rerequest":
            self.get_logger().warning(f"policy {p.policy_id} re-requested ({p.trials_received}/"
                                      f"{p.trials_wanted} received): running {wanted} more")
        self._wake.set()

    def _work(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()
            with self._lock:
                wanted = self.source.episodes_wanted()
                trials = self.source.run_episodes(1) if wanted else []
            if not trials:
                self._wake.wait(1.0)
                continue
            if self.episode_delay > 0 and self._stop.wait(self.episode_delay):
                return
            msg = self.source.to_msg(trials[0])
            # hold a finished trial while no learner is matched (e.g. it is restarting)
            waited = 0.0
            while self._pub.get_subscription_count() < 1 and not self._stop.is_set():
                if waited == 0.0:
                    self.get_logger().warning(f"no learner subscribed to {wire.TRIAL_TOPIC}; holding trial "
                                              f"{trials[0].trial_id}")
                waited += 0.1
                self._stop.wait(0.1)
            if self._stop.is_set():
                return
            try:
                self._pub.publish(msg)
            except Exception:  # noqa: BLE001 - the context is shutting down
                return
            self.published += 1
            self.get_logger().debug(f"sent trial {trials[0].trial_id}")

    def destroy_node(self):
        self._stop.set()
        self._wake.set()
        if self._worker.is_alive():
            self._worker.join(timeout=5.0)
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
