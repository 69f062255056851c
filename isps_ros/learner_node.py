"""The learner node ``isps_learner``: trial memory + learner, topic-driven trials, MCAP recording.

Run it with ``ros2 run isps_ros learner --ros-args -p testbed:=cartpole -p iterations:=8``
or, without a ROS distro, ``python -m isps_ros.learner_node --ros-args -p ...``.  The
testbed may be any Gymnasium environment, ``-p testbed:=gym:InvertedPendulum-v5`` (with
``gym_sim`` as its simulator and the same ``gym_*`` parameters on both nodes).

The node only declares parameters, converts messages (:mod:`isps_ros.wire`), calls
the pure run logic (:class:`isps_ros.session.LearnerSession`) and publishes; the
topic contract is ``docs/protocol.md``.

Parameters: every field of :class:`isps_ros.run_config.RunConfig` (testbed,
algorithm, iterations, seed, bag, replay, initial_policy, initial_theta,
request_timeout, final_json, drain_timeout, max_trial_bytes, repair_replay, commit_interval, gym_*)
and every field of the chosen algorithm's configuration dataclass (for ``isps``: trials_per_iteration, ess_threshold, lcb_lambda, tr_radius, ...),
each with its description.  Values are type-checked in the set-parameters
callback and the whole configuration is validated by ``RunConfig`` /
``make_config`` at start-up; a bad value exits with status 2 and one error line.
At runtime only ``request_timeout`` may change.

Every trial gets a verdict on ``/isps/ack`` (``accepted`` once it is fsynced in the bag,
``already_recorded`` for a resend, ``refused:<kind>``); with ``commit_interval`` > 0 the bag is
fsynced once per interval and the verdicts and the latest policy wait for that fsync (group
commit).  With ``repair_replay`` cut-off replay bags are repaired in place first.

After the last iteration the node publishes the final policy (simulators stop),
keeps accepting trials still in flight until ``drain_timeout`` seconds pass
without one (proposing the final policy again from the full memory if any came),
then writes the final JSON and exits.

Exit status: 0 after the last iteration (final policy written to ``final_json``, by
default the bag path with ``.mcap`` replaced by ``.final.json``: ``runs/cp.mcap`` ->
``runs/cp.final.json``), 2 for bad parameters or replay bags, 1 on an internal
error, 0 on Ctrl-C / SIGTERM (the bag is closed properly in every case; one signal
stops the node within about 0.1 s after the callback running at that moment,
:mod:`isps_ros.node_glue`).

Logging: one INFO line per iteration; the per-trial lines (``accepted trial ...``) are
DEBUG (``--ros-args --log-level isps_learner:=debug`` shows them).
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.task import Future

from isps_ros import bag as bagmod
from isps_ros import node_glue, wire
from isps_ros.learners import ALGORITHMS, make_config, spec_for
from isps_ros.run_config import Option, RunConfig, coerce, options_of, run_options
from isps_ros.session import LearnerSession, Outcome

NODE_NAME = "isps_learner"
#: parameters that may change while the node runs
RUNTIME_PARAMETERS = ("request_timeout",)


class StartupError(Exception):
    """Bad parameters or replay bags: the node cannot start (exit status 2)."""


class LearnerNode(Node):
    """Holds the trial memory and the learner; publishes policies; records everything.

    Raises
    ------
    StartupError
        From the constructor, for invalid parameters or replay bags.
    """

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.done: Future = Future()
        self.bag: bagmod.BagWriter | None = None
        self._options: dict[str, Option] = {}
        self._started = False
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._declare_all()
        self.session = self._build_session()
        contents = self._load_replay()
        self._open_bag()
        self._copy_replay(contents)

        self._pub_policy = self.create_publisher(wire.message_class(wire.TOPIC_TYPES[wire.POLICY_TOPIC]),
                                                 wire.POLICY_TOPIC, wire.qos_profile(wire.POLICY_TOPIC))
        self._pub_progress = self.create_publisher(wire.message_class(wire.TOPIC_TYPES[wire.PROGRESS_TOPIC]),
                                                   wire.PROGRESS_TOPIC, wire.qos_profile(wire.PROGRESS_TOPIC))
        self._pub_refused = self.create_publisher(wire.message_class(wire.TOPIC_TYPES[wire.REFUSED_TOPIC]),
                                                  wire.REFUSED_TOPIC, wire.qos_profile(wire.REFUSED_TOPIC))
        self._pub_ack = self.create_publisher(wire.message_class(wire.TOPIC_TYPES[wire.ACK_TOPIC]),
                                              wire.ACK_TOPIC, wire.qos_profile(wire.ACK_TOPIC))
        self._sub_trial = self.create_subscription(
            wire.message_class(wire.TOPIC_TYPES[wire.TRIAL_TOPIC]), wire.TRIAL_TOPIC, self._on_trial,
            wire.qos_profile(wire.TRIAL_TOPIC), raw=True)
        #: group commit (commit_interval > 0): policies and acks wait for the next fsync of the bag
        self._group = self.run.commit_interval > 0
        self._pending_policy = None
        self._pending_acks: list[tuple[str, str, str]] = []
        if self._group:
            self._commit_timer = self.create_timer(self.run.commit_interval, self._commit)
        self._last_activity = time.monotonic()
        self._draining = False
        self._timer = self.create_timer(
            min(1.0, self.run.request_timeout / 4, max(0.05, self.run.drain_timeout / 4)), self._check_timeout)
        self._started = True
        run, cfg = self.run, self.session.config
        self.get_logger().info(
            f"learner {run.algorithm} on {run.testbed}: {run.iterations} iterations x "
            f"{cfg.trials_per_iteration} trials, seed {run.seed}, bag {self.bag_path}")
        self._handle(self.session.start())

    # ------------------------------------------------------------------ parameters
    def _declare(self, opt: Option, default) -> None:
        self._options[opt.name] = opt
        node_glue.declare_option(self, opt.name, default, opt.doc, opt.name not in RUNTIME_PARAMETERS, opt.item)

    def _value(self, name: str):
        return coerce(self._options[name], self.get_parameter(name).value)

    def _declare_all(self) -> None:
        from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

        try:
            for opt in run_options():
                self._declare(opt, opt.default)
            algorithm = self._value("algorithm")
            if algorithm not in ALGORITHMS:
                raise StartupError(f"parameter algorithm: {algorithm!r} is unknown; choose one of "
                                   f"{', '.join(ALGORITHMS)}")
            defaults = make_config(algorithm)
            self._config_names = []
            for opt in options_of(spec_for(algorithm).config):
                if opt.name in self._options:
                    raise StartupError(f"config field {opt.name!r} of {algorithm} clashes with a run parameter")
                self._declare(opt, getattr(defaults, opt.name))
                self._config_names.append(opt.name)
        except (InvalidParameterValueException, InvalidParameterTypeException) as exc:
            raise StartupError(str(exc)) from None

    def _on_set_parameters(self, params) -> SetParametersResult:
        for p in params:
            opt = self._options.get(p.name)
            if opt is None:
                continue  # e.g. use_sim_time
            if self._started and p.name not in RUNTIME_PARAMETERS:
                return SetParametersResult(successful=False,
                                           reason=f"{p.name} is fixed for the run; restart the learner to change it")
            try:
                value = coerce(opt, p.value)
                if p.name in ("request_timeout",):
                    RunConfig(request_timeout=value)
            except ValueError as exc:
                return SetParametersResult(successful=False, reason=f"parameter {p.name}: {exc}")
            if self._started and p.name == "request_timeout":
                self.run.request_timeout = value
        return SetParametersResult(successful=True)

    def _build_session(self) -> LearnerSession:
        try:
            values = {o.name: self._value(o.name) for o in run_options()}
            self.run = RunConfig(**values)
            config = make_config(self.run.algorithm, **{n: self._value(n) for n in self._config_names})
        except ValueError as exc:
            raise StartupError(str(exc)) from None
        return LearnerSession(self.run, config)

    # ------------------------------------------------------------------ bags
    def _open_bag(self) -> None:
        self.bag_path = self.run.resolved_bag(time.strftime("%Y%m%d-%H%M%S"))
        self.final_path = self.run.resolved_final_json(self.bag_path)
        try:
            self.bag_path.parent.mkdir(parents=True, exist_ok=True)
            self.bag = bagmod.BagWriter(self.bag_path, self.run.testbed, testbed_options=self.run.testbed_options(),
                                        sync=self.run.commit_interval <= 0)
        except FileExistsError:
            raise StartupError(f"bag {str(self.bag_path)!r} already exists; a recording is never overwritten") from None
        except OSError as exc:
            raise StartupError(f"cannot create bag {str(self.bag_path)!r}: {exc}") from None

    def _load_replay(self) -> list:
        contents = []
        for path in self.run.replay:
            try:
                c = bagmod.read_bag(path)
            except bagmod.MissingBagError:
                raise StartupError(f"replay bag {path!r} does not exist") from None
            except (bagmod.BagError, OSError) as exc:
                raise StartupError(f"replay bag {path!r} is unreadable: {exc}") from None
            if c.testbed != self.run.testbed:
                raise StartupError(f"replay bag {path!r} is for testbed {c.testbed!r}, this learner runs "
                                   f"{self.run.testbed!r}")
            if c.testbed_options and c.testbed_options != self.run.testbed_options():
                raise StartupError(f"replay bag {path!r} was recorded with testbed options {c.testbed_options}, "
                                   f"this learner has {self.run.testbed_options()}; give it the same gym_* "
                                   "parameters")
            if c.corrupt:
                raise StartupError(f"replay bag {path!r} is corrupt: {c.message}; refusing to resume from a "
                                   "memory with a hole in it (recover the readable part with isps offline, or "
                                   "replay the bag you copied it from)")
            bad = [e for e in c.errors if e.startswith(wire.TRIAL_TOPIC)]
            if bad:
                raise StartupError(f"replay bag {path!r} has {len(bad)} undecodable trial messages "
                                   f"(first: {bad[0]}); refusing to resume without them")
            if not c.complete:
                self.get_logger().warning(f"replay {c.message}")
                if self.run.repair_replay:
                    try:
                        r = bagmod.repair_bag(path)
                        c = bagmod.read_bag(path)
                    except (bagmod.BagError, OSError) as exc:
                        raise StartupError(f"replay bag {path!r} could not be repaired: {exc}") from None
                    self.get_logger().info(f"replay bag repaired: {r.message}")
            contents.append(c)
        if not contents:
            return contents
        try:
            lines = self.session.restore(contents)
        except ValueError as exc:
            raise StartupError(f"replay: {exc}") from None
        for line in lines:
            self.get_logger().info(line)
        return contents

    def _copy_replay(self, contents) -> None:
        if not contents:
            return
        # the new bag is self-contained: it starts with what was replayed
        for p in self.session.restored_policies:
            self.bag.write_policy(p)
        tb = self.session.testbed
        for t in self.session.memory.trials:
            self.bag.write_trial(t, t.trial_id.split("/", 1)[0], tb.state_names, tb.action_names,
                                 tb.policy.param_names)
        for r in self.session.restored_progress:
            values = {k: v for k, v in r.items() if k not in ("message", "level")}
            self.bag.write_progress(wire.encode_progress(values, self.run.testbed, r.get("message", ""),
                                                         int(r.get("level", 0))))

    # ------------------------------------------------------------------ topics
    def _stamp(self):
        t = self.get_clock().now().seconds_nanoseconds()
        return int(t[0]), int(t[1])

    def _publish_policy(self, p: wire.PolicyAnnouncement) -> None:
        msg = wire.policy_to_msg(p)
        # recorded first: a resumed learner continues request_seq after everything any
        # simulator may have seen (a simulator ignores a request_seq it has already had)
        self.bag.write_policy(msg)
        if self._group:
            self._pending_policy = msg  # each announcement carries the whole state: the last one suffices
        else:
            self._pub_policy.publish(msg)

    def _commit(self) -> None:
        """Group commit: one fsync for everything written since the last, then publish what it made durable."""
        if self._pending_policy is None and not self._pending_acks:
            return
        self.bag.commit()
        if self._pending_policy is not None:
            self._pub_policy.publish(self._pending_policy)
            self._pending_policy = None
        if self._pending_acks:
            self._pub_ack.publish(wire.encode_ack(self._pending_acks, self.run.testbed, self._stamp()))
            self._pending_acks = []

    def _publish_progress(self, values, message: str, level: int = 0) -> None:
        msg = wire.encode_progress(values, self.run.testbed, message, level, self._stamp())
        self._pub_progress.publish(msg)
        self.bag.write_progress(msg)

    def _on_trial(self, raw: bytes) -> None:
        if self.done.done():
            return
        try:
            trial = wire.decode_trial(raw, self.session.validator)
            new = self.session.check(trial)
        except wire.WireError as err:
            self._refuse(raw, err)
            return
        if not new:  # sent again by a simulator that missed our acknowledgement: already durable
            self.get_logger().debug(f"trial {trial.trial_id} resent: already recorded; acknowledged again")
            self._ack(trial.trial_id, wire.ACK_RECORDED, raw)
            return
        # durable first: a trial is in the bag before it is in memory, so memory <= bag always
        self.bag.write_trial(raw)
        out = self.session.add(trial)  # cannot refuse: session.check passed
        self._ack(trial.trial_id, wire.ACK_ACCEPTED, raw)
        n_pol = self.session.received(trial.policy_id)
        cur = self.session.current
        late = " (late: after the final policy)" if self._draining else ""
        self.get_logger().debug(f"accepted trial {trial.trial_id}: {n_pol} of policy {trial.policy_id}, "
                               f"{self.session.memory.n_trials} in memory{late}")
        if self._draining:
            self._last_activity = time.monotonic()
        elif (cur is not None and trial.policy_id == cur.policy_id) or out.announcements:
            self._last_activity = time.monotonic()
        self._handle(out)

    def _refuse(self, raw: bytes, err: wire.WireError) -> None:
        """One warning line, the raw message on /isps/refused and in the bag; memory unchanged."""
        sender = wire.sender_of(raw) if len(raw) <= self.session.validator.limits.max_message_bytes else ""
        self.get_logger().warning(f"refused trial from {sender or '?'}: {err}")
        refused = wire.refused_from_error(raw, err, sender=sender)
        msg = wire.refused_to_msg(refused, self.session.validator.limits)
        self._pub_refused.publish(msg)
        self.bag.write(wire.REFUSED_TOPIC, msg)
        tid = wire.trial_id_of(raw) if sender else ""
        if tid:  # a final answer: the sender stops resending it
            self._ack(tid, wire.ACK_REFUSED_PREFIX + err.kind, raw)

    def _ack(self, trial_id: str, verdict: str, raw: bytes) -> None:
        """Tell the simulators the verdict on a trial (after it is durable, for accepted ones)."""
        entry = (trial_id, verdict, wire.message_digest(raw))
        if self._group:
            self._pending_acks.append(entry)
        else:
            self._pub_ack.publish(wire.encode_ack([entry], self.run.testbed, self._stamp()))

    def _handle(self, out: Outcome) -> None:
        for p in out.announcements:
            self._publish_policy(p)
        if out.report is not None:
            line = self.session.progress_line(out.report, self.run.iterations)
            self.get_logger().info(line)
            self._publish_progress(self.session.progress_values(out.report), line)
        if out.announcements:
            self._last_activity = time.monotonic()
        if out.done and not self._draining:
            self._draining = True
            if self.run.drain_timeout <= 0:
                self._end_drain()
            else:
                self.get_logger().info(f"last iteration done; taking trials still in flight until none comes "
                                       f"for {self.run.drain_timeout:g} s")

    def _end_drain(self) -> None:
        late = self.session.late_trials
        out = self.session.refinish()
        if out.announcements:
            self.get_logger().info(f"{late} trials arrived after the final policy; final policy proposed again "
                                   f"from all {self.session.memory.n_trials} trials")
        for p in out.announcements:
            self._publish_policy(p)
        self._finish()

    def _finish(self) -> None:
        if self._group:
            self._commit()
        result = self.session.final_result()
        result["bag"] = str(self.bag_path)
        self.final_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.final_path.with_name(self.final_path.name + ".tmp")
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        tmp.replace(self.final_path)
        theta = ", ".join(f"{n}={v:.6g}" for n, v in zip(result["param_names"], result["theta"]))
        u, e = result["u_hat"], result["ess"]
        self.get_logger().info(
            f"done: {self.run.iterations} iterations, {result['trials']} trials; final policy "
            f"{result['policy_id']} [{theta}]" + (f" u_hat {u:.4g}" if u is not None else "")
            + (f" ess {e:.3g}" if e is not None else ""))
        self.get_logger().info(f"bag: {self.bag_path}  final policy: {self.final_path}")
        self.done.set_result(result)

    def _check_timeout(self) -> None:
        if self.done.done():
            return
        waited = time.monotonic() - self._last_activity
        if self._draining:
            if waited >= self.run.drain_timeout:
                self._end_drain()
            return
        if waited < self.run.request_timeout:
            return
        p = self.session.rerequest()
        if p is None:
            return
        self._publish_policy(p)
        # the DDS view of who could answer: 0 means no simulator is discovered (yet), e.g. at start-up
        # while discovery is still running; a dead simulator stays matched until its lease expires
        matched = self._sub_trial.get_publisher_count()
        line = (f"no trial for policy {p.policy_id} in {waited:.1f} s; re-requested "
                f"({p.trials_received}/{p.trials_wanted} received, request_seq {p.request_seq}; "
                f"{matched} trial publishers matched)")
        self.get_logger().warning(line)
        self._publish_progress({"iteration": self.session.iteration, "iterations": self.run.iterations,
                                "trials": self.session.memory.n_trials, "policy_id": p.policy_id,
                                "rerequest": True, "matched_publishers": matched}, line, level=1)
        self._last_activity = time.monotonic()

    def destroy_node(self):
        if self.bag is not None:
            self.bag.close()
        return super().destroy_node()


def main(args=None) -> int:
    """Entry point of ``ros2 run isps_ros learner``; returns the exit status."""
    node_glue.init(args)
    node = None
    status = 0
    try:
        node = LearnerNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        node_glue.spin_until(executor, node.done.done)
        status = 0
    except StartupError as exc:
        print(f"[{NODE_NAME}] error: {exc}", file=sys.stderr)
        status = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        status = 0
    except Exception as exc:  # noqa: BLE001 - one clear line, then the traceback
        import traceback

        traceback.print_exc()
        print(f"[{NODE_NAME}] internal error: {exc}", file=sys.stderr)
        status = 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return status


if __name__ == "__main__":
    sys.exit(main())
