"""Issue 7: reliability under faults and bad input, over DDS with real node processes.

One test per fault (docs/reliability.md lists them with what each proves):

1. ``test_simulator_killed_mid_episode``             -- SIGKILL of simulators, re-request, restart
2. ``test_learner_kill_9_resumes``                   -- kill -9 of the learner, resume from the bag
   (+ ``test_resumed_proposal_equals_uninterrupted_at_iteration_boundary``, pure)
3. ``test_truncated_bag_recovered_by_replay_and_offline``
4. ``test_simulators_before_learner_and_restarted_get_latched_policy``
5. ``test_bad_trials_refused_one_line_each_memory_unchanged``
6. ``test_bad_parameters_and_files_fail_at_startup``

Isolation as in test_nodes.py: a distinct ROS_DOMAIN_ID per test, localhost discovery,
every process in its own process group with a bounded wait, killed in ``finally``.
Node output goes to files (no pipe can fill up and block a node).
"""
import itertools
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from array import array

import numpy as np
import pytest

from isps_ros import bag as bagmod
from isps_ros import launch, wire
from isps_ros.learners import make_config
from isps_ros.run_config import RunConfig
from isps_ros.runner import run_in_process
from isps_ros.session import LearnerSession

pytestmark = pytest.mark.ros
BAGS = launch.ROOT / "bags"
_counter = itertools.count()


@pytest.fixture
def env():
    domain = (os.getpid() * 11 + next(_counter) * 17 + 50) % 100 + 1
    return launch.ros_env(domain)


class Node:
    """A node process whose combined output goes to a file."""

    def __init__(self, exe, params, env, log, node_name=None):
        self.log = log
        self._f = open(log, "w")
        # DEBUG: the per-trial lines (accepted/sent trial <id>) are the ledgers these tests compare
        self.proc = launch.start(exe, params, env=env, node_name=node_name, debug_log=True, stdout=self._f,
                                 stderr=subprocess.STDOUT)

    def text(self) -> str:
        if not self._f.closed:
            self._f.flush()
        return self.log.read_text(errors="replace")

    def kill9(self):
        launch.kill9(self.proc)

    def wait(self, timeout) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{self.log.name} did not exit in {timeout} s:\n{self.text()[-3000:]}") from None

    def stop(self):
        launch.stop(self.proc)
        if not self._f.closed:
            self._f.close()


def wait_for(cond, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def _ids_or_empty(path):
    try:
        return [wire.decode_trial(m.data).trial_id for m in bagmod.scan_mcap(path).messages
                if m.topic == wire.TRIAL_TOPIC]
    except (bagmod.BagError, OSError):
        return []


def n_bag_trials(path) -> int:
    try:
        return sum(1 for m in bagmod.scan_mcap(path).messages if m.topic == wire.TRIAL_TOPIC)
    except (bagmod.BagError, OSError):
        return 0


def recorded_trial_ids(path) -> list[str]:
    """Trial ids of every trial message in the bag, duplicates NOT dropped."""
    return [wire.decode_trial(m.data).trial_id for m in bagmod.scan_mcap(path).messages if m.topic == wire.TRIAL_TOPIC]


def ledger(text, word) -> list[str]:
    return re.findall(rf"{word} trial (\S+?)(?::|\s|$)", text)


def same_trial(a, b):
    return a.trial_id == b.trial_id and all(
        getattr(a, n).tobytes() == getattr(b, n).tobytes() for n in ("theta", "states", "actions", "rewards", "log_probs"))


class Probe:
    """The test's own in-process rclpy node on the test's domain: it hears the latched policy (valid
    ones, in ``policies``), publishes on /isps/trial, and spins on a thread; :meth:`close` in ``finally``."""

    def __init__(self, env, name):
        import rclpy
        from rclpy.context import Context
        from std_msgs.msg import Float64MultiArray

        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=int(env["ROS_DOMAIN_ID"]))
        self.node = rclpy.create_node(name, context=self.ctx)
        self.ex = None
        self.policies = []
        self.node.create_subscription(Float64MultiArray, wire.POLICY_TOPIC, self._on_policy,
                                      wire.qos_profile(wire.POLICY_TOPIC))
        self.trial_pub = self.node.create_publisher(Float64MultiArray, wire.TRIAL_TOPIC,
                                                    wire.qos_profile(wire.TRIAL_TOPIC))

    def _on_policy(self, msg):
        try:  # a test may publish hostile policies too
            self.policies.append(wire.decode_policy(msg))
        except wire.WireError:
            pass

    def spin(self):
        """Spin the node on a daemon thread."""
        from rclpy.executors import SingleThreadedExecutor

        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        threading.Thread(target=self.ex.spin, daemon=True).start()

    def spin_until_learner(self):
        """Spin on a thread; wait for the latched policy and the learner's trial subscription."""
        self.spin()
        wait_for(lambda: self.policies, 30, "the latched policy")
        wait_for(lambda: self.trial_pub.get_subscription_count() >= 1, 30, "the learner's trial subscription")

    def close(self):
        import rclpy

        if self.ex is not None:
            self.ex.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


# --------------------------------------------------------------------------------------
# 1. a simulator killed mid-episode
# --------------------------------------------------------------------------------------


def test_simulator_killed_mid_episode(tmp_path, env):
    """SIGKILL two simulators mid-episode; the learner re-requests within request_timeout; a
    restarted simulator finishes the run; no trial lost or counted twice."""
    bag = tmp_path / "kill_sim.mcap"
    timeout = 1.5
    learner = Node("learner", {"testbed": "lqr", "iterations": 4, "trials_per_iteration": 6, "seed": 0,
                               "bag": str(bag), "request_timeout": timeout, "drain_timeout": 1.0},
                   env, tmp_path / "learner.log")
    sims = {}
    try:
        for k in (1, 2):
            sims[f"sim{k}"] = Node("lqr_sim", {"name": f"sim{k}", "seed": k, "episode_delay": 0.2}, env,
                                   tmp_path / f"sim{k}.log", node_name=f"sim{k}")
        wait_for(lambda: sum(t.startswith("sim1/") for t in _ids_or_empty(bag)) >= 2
                 and n_bag_trials(bag) >= 4, 40, "trials from sim1")
        sims["sim1"].kill9()  # mid-episode: it spends its time in episode_delay
        n_at_kill1 = n_bag_trials(bag)
        wait_for(lambda: n_bag_trials(bag) >= n_at_kill1 + 4, 30, "sim2 going on alone")
        sims["sim2"].kill9()
        killed_at = time.time_ns()
        # nobody runs trials now: the learner must re-request within its timeout (it may have
        # re-requested earlier too, e.g. while sim2 alone was slow: only the ones after the kill count)
        def rereqs_after_kill():
            return [(m.log_time_ns, wire.decode_progress(m.data)) for m in bagmod.scan_mcap(bag).messages
                    if m.topic == wire.PROGRESS_TOPIC and m.log_time_ns > killed_at
                    and wire.decode_progress(m.data).get("rerequest")]
        rereq = wait_for(rereqs_after_kill, 15, "a re-request after the last simulator died")
        assert learner.proc.poll() is None, "the learner finished before the faults"
        last_trial_ns = max(m.log_time_ns for m in bagmod.scan_mcap(bag).messages if m.topic == wire.TRIAL_TOPIC)
        gap = (rereq[0][0] - max(last_trial_ns, killed_at - int(0.5e9))) / 1e9
        assert gap <= timeout + 1.0, f"re-request came {gap:.2f} s after the last trial, timeout {timeout} s"
        missing_pid = rereq[0][1]["policy_id"]
        # a restarted simulator (new incarnation) finishes the run
        sims["sim1.r1"] = Node("lqr_sim", {"name": "sim1", "seed": 1, "incarnation": 1, "episode_delay": 0.05},
                               env, tmp_path / "sim1r1.log", node_name="sim1")
        status = learner.wait(60)
        for name in ("sim1.r1",):
            sims[name].stop()
        learner_out = learner.text()
    finally:
        for s in sims.values():
            s.stop()
        learner.stop()
    assert status == 0, learner_out[-3000:]
    assert "re-requested" in learner_out

    c = bagmod.read_bag(bag)
    assert c.complete
    ids = recorded_trial_ids(bag)
    assert len(ids) == len(set(ids)), "a trial id recorded twice"
    final = json.loads(bag.with_suffix(".final.json").read_text())
    accepted = ledger(learner_out, "accepted")
    assert final["trials"] == len(ids) == len(c.trials) == len(accepted) >= 4 * 6
    assert set(accepted) == set(ids)  # every trial the learner logged as received is in the bag
    assert not c.refused, [r.reason for r in c.refused]

    # the simulators' ledgers: every trial a simulator logged as sent reached the bag; at most one
    # per SIGKILL was published but not yet logged when the process died
    sent = {name: ledger(s.text(), "sent") for name, s in sims.items()}
    all_sent = [t for v in sent.values() for t in v]
    assert len(all_sent) == len(set(all_sent))
    assert set(all_sent) <= set(ids), set(all_sent) - set(ids)
    unlogged = set(ids) - set(all_sent)
    assert len(unlogged) <= 2 and all(t.split("/")[0] in ("sim1", "sim2") for t in unlogged), unlogged
    m = re.search(r"\[sim1\.r1\] sent (\d+) trials", sims["sim1.r1"].text())
    assert m and int(m.group(1)) == len(sent["sim1.r1"]) >= 1
    senders = {t.split("/")[0] for t in ids}
    assert senders == {"sim1", "sim2", "sim1.r1"}
    # the re-requested policy's missing trials came from the restarted simulator
    assert any(t.startswith(f"sim1.r1/{missing_pid}/") for t in ids), (missing_pid, ids)
    per_pol = {}
    for t in c.trials:
        per_pol[t.policy_id] = per_pol.get(t.policy_id, 0) + 1
    assert per_pol[missing_pid] >= 6


# --------------------------------------------------------------------------------------
# 2. the learner killed with kill -9
# --------------------------------------------------------------------------------------


def _session(iterations, M, seed=0, algorithm="ours"):
    return LearnerSession(RunConfig(testbed="lqr", algorithm=algorithm, iterations=iterations, seed=seed),
                          make_config(algorithm, trials_per_iteration=M))


def test_learner_kill_9_resumes(tmp_path, env):
    """kill -9 the learner mid-run; restart with the bag: right iteration, memory == bag, proposal ==
    the in-process session's on the same memory; the surviving simulator carries on."""
    iterations, M = 5, 5
    bag1, bag2 = tmp_path / "run1.mcap", tmp_path / "run2.mcap"
    sim = Node("lqr_sim", {"seed": 3, "episode_delay": 0.08}, env, tmp_path / "sim.log")
    learner2 = None
    try:
        learner1 = Node("learner", {"testbed": "lqr", "iterations": iterations, "trials_per_iteration": M,
                                    "seed": 0, "bag": str(bag1), "request_timeout": 30.0}, env,
                        tmp_path / "learner1.log")
        try:
            wait_for(lambda: n_bag_trials(bag1) >= 2 * M + 2, 60, "mid iteration 3")
            learner1.kill9()
        finally:
            learner1.stop()
        killed = bagmod.read_bag(bag1)  # read after the kill: what the restarted learner must get
        assert not killed.complete and "incomplete bag" in killed.message
        done = max(p["iteration"] for p in killed.progress if "mean_return" in p)
        assert 2 <= done < iterations
        learner2 = Node("learner", {"testbed": "lqr", "iterations": iterations, "trials_per_iteration": M,
                                    "seed": 0, "bag": str(bag2), "replay": [str(bag1)], "request_timeout": 30.0},
                        env, tmp_path / "learner2.log")
        status = learner2.wait(60)  # request_timeout 30: the simulator must follow without a re-request
        out2 = learner2.text()
    finally:
        if learner2 is not None:
            learner2.stop()
        sim.stop()
    assert status == 0, out2[-3000:]
    n = len(killed.trials)
    assert f"recovered {n} trials" in out2 and f"{n} trials added to memory" in out2
    # the restarted learner resumes after the last iteration whose trials were all in
    expect_done = done + (1 if sum(t.policy_id in {p.policy_id for p in killed.policies if p.iteration == done + 1}
                                   for t in killed.trials) >= M else 0)
    assert f"iterations done so far: {expect_done}" in out2
    assert f"iter {expect_done + 1}/{iterations}" in out2 and f"iter {expect_done}/{iterations}" not in out2

    c2 = bagmod.read_bag(bag2)
    assert c2.complete and not c2.refused
    # memory after restart == every trial recorded before the kill (ids and arrays, in order)
    assert all(same_trial(a, b) for a, b in zip(killed.trials, c2.trials[:n]))
    final2 = json.loads(bag2.with_suffix(".final.json").read_text())
    assert final2["trials"] == len(c2.trials) == len(set(recorded_trial_ids(bag2)))
    assert final2["iterations_restored"] == expect_done

    # the resumed learner's first proposal == the in-process session's on the same memory
    # (the node's default learner, isps, takes its trust-region state back from the bag)
    s = _session(iterations, M, algorithm="isps")
    s.restore([killed])
    first = s.start().announcements[0]
    restored_ids = {p.policy_id for p in killed.policies}
    new = [p for p in c2.policies if p.policy_id not in restored_ids]
    assert new[0].policy_id == first.policy_id and new[0].iteration == expect_done + 1
    np.testing.assert_array_equal(new[0].theta, first.theta)
    # and the memory before the kill is a prefix of the uninterrupted run's (one simulator, same seeds)
    sess = []
    run_in_process("lqr", "isps", iterations=iterations, trials_per_iteration=M, seed=0, sim_seed=3,
                   sim_name="sim_lqr", session_out=sess)
    assert all(same_trial(a, b) for a, b in zip(killed.trials, sess[0].memory.trials))
    # the sim survived the learner: it ran the resumed learner's policies
    assert any(t.policy_id == first.policy_id for t in c2.trials)


def test_resumed_proposal_equals_uninterrupted_at_iteration_boundary():
    """Pure: a memory cut at the end of iteration k (with or without its progress report, as a
    kill -9 leaves it) resumes at iteration k+1 with the uninterrupted run's proposal."""
    iterations, M = 4, 5
    sess, reports = [], None
    reports = run_in_process("lqr", "ours", iterations=iterations, trials_per_iteration=M, seed=0, sim_seed=3,
                             sim_name="sim_lqr", session_out=sess)
    full = sess[0]
    for k in (1, 2, 3):
        for with_report in (True, False):
            trials = full.memory.trials[: k * M]
            pids = {t.policy_id for t in trials}
            policies = [wire.PolicyAnnouncement(pid, full.known[pid], list(full.param_names), "lqr", i + 1, M, 0, i + 1)
                        for i, pid in enumerate(sorted(pids))]
            progress = [{"iteration": i + 1, "mean_return": 0.0} for i in range(k if with_report else k - 1)]
            contents = bagmod.BagContents(None, list(trials), policies, progress, [], "lqr", False, len(trials), 0, [], "cut")
            s = _session(iterations, M)
            s.restore([contents])
            assert s.iteration == k, (k, with_report)
            a = s.start().announcements[0]
            assert a.iteration == k + 1
            # equal up to rounding: the uninterrupted learner's mixture cache was built incrementally,
            # the resumed one's in one go (docs/reliability.md)
            np.testing.assert_allclose(a.theta, reports[k - 1].next_theta, rtol=1e-9, atol=1e-12)


# --------------------------------------------------------------------------------------
# 3. a bag cut off mid-write
# --------------------------------------------------------------------------------------


def _cut_copy(tmp_path, keep):
    """A copy of bags/lqr.mcap cut in the middle of the trial after the first ``keep`` trials."""
    from mcap.reader import make_reader

    src = BAGS / "lqr.mcap"
    with open(src, "rb") as f:
        summary = make_reader(f).get_summary()
    trial_ch = next(c.id for c in summary.channels.values() if c.topic == wire.TRIAL_TOPIC)
    chunks = sorted((ci.chunk_start_offset, ci.chunk_length) for ci in summary.chunk_indexes
                    if trial_ch in ci.message_index_offsets)
    start, length = chunks[keep]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[: start + length // 2])
    return cut


def test_truncated_bag_recovered_by_replay_and_offline(tmp_path, env):
    keep = 7
    cut = _cut_copy(tmp_path, keep)
    original = bagmod.read_bag(BAGS / "lqr.mcap").trials
    c = bagmod.read_bag(cut)
    assert not c.complete and not c.corrupt and c.n_recovered == keep
    # through isps offline
    cmd = [sys.executable, "-m", "isps_ros.cli", "offline", "--bag", str(cut)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert f"recovered {keep} trials up to the last complete one" in r.stdout
    r = subprocess.run(cmd + ["--json"], env=env, capture_output=True, text=True, timeout=60)
    assert json.loads(r.stdout)["trials"] == keep
    # through the learner's replay path (iterations already done: it finishes at once)
    out_bag = tmp_path / "resumed.mcap"
    learner = Node("learner", {"testbed": "lqr", "iterations": 1, "bag": str(out_bag), "replay": [str(cut)],
                               "drain_timeout": 0.2}, env, tmp_path / "learner.log")
    try:
        status = learner.wait(60)
        out = learner.text()
    finally:
        learner.stop()
    assert status == 0, out
    lines = [ln for ln in out.splitlines() if f"recovered {keep} trials" in ln]
    assert lines and "incomplete bag" in lines[0], out
    assert f"{keep} trials added to memory" in out
    resumed = bagmod.read_bag(out_bag)
    assert resumed.complete and len(resumed.trials) == keep
    assert all(same_trial(a, b) for a, b in zip(original[:keep], resumed.trials))
    assert json.loads(out_bag.with_suffix(".final.json").read_text())["trials"] == keep


# --------------------------------------------------------------------------------------
# 4. simulators before the learner, and restarted during the run
# --------------------------------------------------------------------------------------


def test_simulators_before_learner_and_restarted_get_latched_policy(tmp_path, env):
    """A simulator up before the learner runs p0000; one restarted mid-run gets the current policy
    from the latched topic at once (request_timeout 30 s: no re-request can explain it)."""
    bag = tmp_path / "latched.mcap"
    sim = Node("lqr_sim", {"seed": 1, "episode_delay": 0.15}, env, tmp_path / "sim.log")
    sim2 = learner = None
    try:
        wait_for(lambda: "waiting for /isps/policy" in sim.text(), 30, "the simulator to start")
        learner = Node("learner", {"testbed": "lqr", "iterations": 3, "trials_per_iteration": 4, "bag": str(bag),
                                   "request_timeout": 30.0, "drain_timeout": 0.5}, env, tmp_path / "learner.log")
        wait_for(lambda: n_bag_trials(bag) >= 5, 40, "5 trials")
        sim.stop()  # SIGINT: a clean restart of the simulator
        current = [p for p in bagmod.read_bag(bag).policies if p.trials_wanted > 0][-1]
        restarted_at = time.monotonic()
        sim2 = Node("lqr_sim", {"seed": 1, "incarnation": 1, "episode_delay": 0.15}, env, tmp_path / "sim2.log")
        status = learner.wait(25)
        elapsed = time.monotonic() - restarted_at
        text1, text2 = sim.text(), sim2.text()
    finally:
        for n in (sim2, learner, sim):
            if n is not None:
                n.stop()
    assert status == 0
    assert elapsed < 30.0
    assert re.search(r"policy p0000 \(iteration 1\)", text1), text1
    first_seen = re.findall(r"policy (p\d{4}) \(iteration", text2)
    assert first_seen and first_seen[0] >= current.policy_id, (first_seen, current.policy_id)
    c = bagmod.read_bag(bag)
    assert not any(p.get("rerequest") for p in c.progress)
    assert {t.trial_id.split("/")[0] for t in c.trials} == {"sim_lqr", "sim_lqr.r1"}
    ids = recorded_trial_ids(bag)
    assert len(ids) == len(set(ids)) == json.loads(bag.with_suffix(".final.json").read_text())["trials"]


# --------------------------------------------------------------------------------------
# 5. bad input on the trial topic
# --------------------------------------------------------------------------------------


def _set_label(msg, key, value):
    for d in msg.layout.dim:
        if d.label.startswith(key + "="):
            d.label = f"{key}={value}"
            return msg
    raise KeyError(key)


def test_bad_trials_refused_one_line_each_memory_unchanged(tmp_path, env):
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import Float64MultiArray, UInt8MultiArray

    from isps_ros.episodes import EpisodeSource

    bag = tmp_path / "bad.mcap"
    max_bytes = 200_000
    acks = []
    learner = Node("learner", {"testbed": "lqr", "iterations": 1, "trials_per_iteration": 3, "bag": str(bag),
                               "request_timeout": 30.0, "drain_timeout": 0.5, "max_trial_bytes": max_bytes},
                   env, tmp_path / "learner.log")
    probe = None
    live_refused = []
    try:
        probe = Probe(env, "bad_publisher")
        node, pub, got = probe.node, probe.trial_pub, probe.policies
        node.create_subscription(UInt8MultiArray, wire.REFUSED_TOPIC,
                                 lambda m: live_refused.append(wire.decode_refused(m)), wire.qos_profile(wire.REFUSED_TOPIC))
        node.create_subscription(DiagnosticArray, wire.ACK_TOPIC, lambda m: acks.extend(wire.decode_ack(m)),
                                 wire.qos_profile(wire.ACK_TOPIC))
        probe.spin_until_learner()
        wait_for(lambda: node.count_publishers(wire.REFUSED_TOPIC) >= 1, 30, "the refused publisher")
        src = EpisodeSource("lqr", "tester", 0)
        src.on_policy(got[0])
        good = src.run_episodes(3)
        n = len(got[0].theta)

        def fresh(i=0):
            return src.to_msg(good[i])

        short = fresh()
        short.data = array("d", list(short.data)[:-1])
        nan = fresh()
        nan.data[n + 2] = float("nan")
        inf = fresh()
        inf.data[0] = float("inf")
        fake = EpisodeSource("lqr", "tester", 0)
        fake.on_policy(wire.PolicyAnnouncement("p9999", got[0].theta, got[0].param_names, "lqr", 1, 3, 0, 1))
        unknown = fake.to_msg(fake.run_episodes(1)[0])
        wrong_tb = _set_label(fresh(), "testbed", "cartpole")
        bad_logp = fresh(1)
        bad_logp.data[-1] += 0.5
        huge = Float64MultiArray(data=array("d", bytes(8 * 40_000)))  # 320 kB > max_trial_bytes
        absurd_dims = fresh()
        absurd_dims.layout.dim[0].size = 10**9
        cases = [  # (message, expected kind)
            (Float64MultiArray(data=array("d", [1.0, 2.0, 3.0])), "layout"),
            (short, "layout"),
            (nan, "non_finite"),
            (inf, "non_finite"),
            (unknown, "unknown_policy"),
            (wrong_tb, "testbed"),
            (bad_logp, "logp_mismatch"),
            (huge, "too_large"),
            (absurd_dims, "too_large"),
            (fresh(0), None),
            (fresh(0), None),  # a resend (same id, same bytes): acknowledged again, not refused
            (_set_label(fresh(1), "trial_id", good[0].trial_id), "duplicate"),  # same id, other content
            (fresh(1), None),
            (fresh(2), None),
        ]
        for msg, _ in cases:
            pub.publish(msg)
            time.sleep(0.03)
        status = learner.wait(30)
        out = learner.text()
        wait_for(lambda: len(live_refused) >= 10, 5, "the live /isps/refused messages")
    finally:
        if probe is not None:
            probe.close()
        learner.stop()
    assert status == 0, out  # the node stayed up and finished on the good trials
    expected = [k for _, k in cases if k]
    lines = [ln for ln in out.splitlines() if "refused trial" in ln]
    assert len(lines) == len(expected), "\n".join(lines)
    for ln, kind in zip(lines, expected):
        assert f": {kind}: " in ln, (kind, ln)
    assert "testbed 'cartpole', this learner runs 'lqr'" in lines[5]
    assert "'p9999' was never published" in lines[4]
    assert f"limit {max_bytes} bytes" in lines[7]
    # memory unchanged by every refusal: exactly the three good trials
    c = bagmod.read_bag(bag)
    final = json.loads(bag.with_suffix(".final.json").read_text())
    assert final["trials"] == len(c.trials) == 3
    assert [t.trial_id for t in c.trials] == [t.trial_id for t in good]
    # every refusal recorded on /isps/refused with its reason, raw bytes kept (the head of a huge one)
    assert [r.kind for r in c.refused] == expected
    for r, ln in zip(c.refused, lines):
        assert r.reason in ln and r.topic == wire.TRIAL_TOPIC
    big = c.refused[7]
    assert big.raw_bytes > max_bytes and len(big.raw) == wire.DEFAULT_LIMITS.max_refused_too_large
    assert c.refused[6].message().data[-1] == bad_logp.data[-1]  # the exact bytes that arrived
    assert [r.kind for r in live_refused] == expected
    # the acknowledgements: accepted once durable, the resend acknowledged again (not refused), every
    # refusal with a readable trial id answered with its kind, each tied to the bytes received
    verdicts = [(t, v) for t, v, _ in acks]
    ids = [t.trial_id for t in good]
    assert verdicts.count((ids[0], wire.ACK_ACCEPTED)) == 1 and (ids[0], wire.ACK_RECORDED) in verdicts
    assert {(i, wire.ACK_ACCEPTED) for i in ids} <= set(verdicts)
    assert (ids[0], "refused:duplicate") in verdicts and (ids[0], "refused:non_finite") in verdicts
    digests = {(t, v): d for t, v, d in acks}
    assert digests[(ids[0], wire.ACK_RECORDED)] == digests[(ids[0], wire.ACK_ACCEPTED)] \
        == wire.message_digest(wire.serialize(fresh(0)))
    assert digests[(ids[0], "refused:duplicate")] != digests[(ids[0], wire.ACK_ACCEPTED)]
    assert "resent: already recorded; acknowledged again" in out


# --------------------------------------------------------------------------------------
# 6. bad parameters and bad files
# --------------------------------------------------------------------------------------


def test_bad_parameters_and_files_fail_at_startup(tmp_path, env):
    corrupt = tmp_path / "corrupt.mcap"
    data = bytearray((BAGS / "lqr.mcap").read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside a chunk in the middle: CRC mismatch, records after it
    corrupt.write_bytes(bytes(data))
    assert bagmod.read_bag(corrupt).corrupt
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    cases = [
        ("learner", {"testbed": "pendulum"}, "testbed 'pendulum' is unknown"),
        ("learner", {"algorithm": "nope"}, "algorithm: 'nope' is unknown"),
        ("learner", {"trials_per_iteration": 0}, "trials_per_iteration must be an integer >= 1"),
        ("learner", {"trials_per_iteration": -3}, "trials_per_iteration must be an integer >= 1"),
        ("learner", {"iterations": 0}, "iterations must be >= 1"),
        ("learner", {"max_trial_bytes": 10}, "max_trial_bytes must be"),
        ("learner", {"replay": [str(tmp_path / "missing.mcap")]}, "does not exist"),
        ("learner", {"replay": [str(junk)]}, "unreadable"),
        ("learner", {"replay": [str(corrupt)]}, "is corrupt"),
        ("learner", {"testbed": "lqr", "replay": [str(BAGS / "cartpole.mcap")]}, "is for testbed 'cartpole'"),
        ("lqr_sim", {"seed": -1}, "seed must be an integer >= 0"),
        ("lqr_sim", {"incarnation": -2}, "incarnation must be an integer >= 0"),
    ]
    procs = []
    try:
        for i, (exe, params, text) in enumerate(cases):  # all at once: each takes ~1 s to import rclpy
            out_bag = tmp_path / f"x{i}.mcap"
            p = {"bag": str(out_bag), **params} if exe == "learner" else params
            procs.append((Node(exe, p, env, tmp_path / f"case{i}.log"), out_bag, text, params))
        for node, out_bag, text, params in procs:
            status = node.wait(60)
            out = node.text()
            assert status == 2, (params, out)
            assert text in out, (params, out)
            errs = [ln for ln in out.splitlines() if "error:" in ln]
            assert len(errs) == 1, (params, out)  # one clear line, no traceback
            assert "Traceback" not in out
            assert not out_bag.exists()
    finally:
        for node, *_ in procs:
            node.stop()
