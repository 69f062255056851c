"""Multi-process tests over DDS: the learner and simulator nodes as separate processes.

Each test has its own ROS_DOMAIN_ID (from the pid and a counter, 1..100) and
localhost discovery; every process is started with a timeout and killed in finally.
"""
import itertools
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from isps_ros import bag as bagmod
from isps_ros import launch, wire
from isps_ros.runner import run_in_process

pytestmark = pytest.mark.ros
BAGS = launch.ROOT / "bags"
_counter = itertools.count()


@pytest.fixture
def env():
    domain = (os.getpid() * 7 + next(_counter) * 13) % 100 + 1
    return launch.ros_env(domain)


def _run_learner(params, env, timeout=60):
    """Run a learner to completion; returns (status, combined output)."""
    proc = launch.start("learner", params, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        out, _ = proc.communicate(timeout=timeout)
    finally:
        launch.stop(proc)
    return proc.returncode, out or ""


def _published_thetas(bag_path):
    seen, out = set(), []
    for p in bagmod.read_bag(bag_path).policies:
        if p.policy_id not in seen and p.trials_wanted > 0:
            seen.add(p.policy_id)
            out.append(p.theta)
    return out


def test_lqr_run_matches_in_process_and_replay_resumes(tmp_path, env):
    bag1 = tmp_path / "run1.mcap"
    sim = launch.start("lqr_sim", {"seed": 3}, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        status, out = _run_learner({"testbed": "lqr", "iterations": 3, "trials_per_iteration": 5, "seed": 0,
                                    "bag": str(bag1), "request_timeout": 30.0}, env)
    finally:
        launch.stop(sim)
    assert status == 0, out
    assert "iter 3/3" in out and "done: 3 iterations, 15 trials" in out
    final = json.loads(bag1.with_suffix(".final.json").read_text())
    assert final["trials"] == 15

    # an independent reader counts the same trials
    from rosbags.highlevel import AnyReader
    with AnyReader([bag1]) as reader:
        n = sum(1 for conn, _, _ in reader.messages() if conn.topic == "/isps/trial")
    assert n == final["trials"]

    # determinism: the ROS run (default algorithm isps) proposes what the in-process runner proposes
    reports = run_in_process("lqr", "isps", iterations=3, trials_per_iteration=5, seed=0, sim_seed=3,
                             sim_name="sim_lqr")
    ros_thetas = _published_thetas(bag1)
    assert len(ros_thetas) == 3
    for a, b in zip(ros_thetas, [r.theta for r in reports]):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    np.testing.assert_allclose(final["theta"], reports[-1].next_theta, rtol=0, atol=1e-12)

    # replay: a second learner continues from iteration 3 with every trial of the bag
    bag2 = tmp_path / "run2.mcap"
    sim = launch.start("lqr_sim", {"seed": 4}, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        status, out = _run_learner({"testbed": "lqr", "iterations": 5, "trials_per_iteration": 5,
                                    "bag": str(bag2), "replay": [str(bag1)]}, env)
    finally:
        launch.stop(sim)
    assert status == 0, out
    assert "15 trials added to memory" in out and "iterations done so far: 3" in out
    assert "iter 4/5  trials 20" in out and "iter 5/5  trials 25" in out and "iter 1/5" not in out
    final2 = json.loads(bag2.with_suffix(".final.json").read_text())
    assert final2["trials"] == 25 and final2["iterations_restored"] == 3
    c2 = bagmod.read_bag(bag2)
    assert len(c2.trials) == 25  # self-contained: the replayed trials are copied in
    assert {t.trial_id for t in bagmod.read_bag(bag1).trials} <= {t.trial_id for t in c2.trials}


def test_gym_sim_and_learner_on_inverted_pendulum(tmp_path, env):
    """learner + gym_sim (MuJoCo InvertedPendulum-v5) over DDS = the in-process run; the bag learns offline."""
    pytest.importorskip("gymnasium")
    opts = {"gym_horizon": 100}
    bag = tmp_path / "ip.mcap"
    sim = launch.start("gym_sim", {"env_id": "InvertedPendulum-v5", "seed": 5, **opts}, env=env,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        status, out = _run_learner({"testbed": "gym:InvertedPendulum-v5", "iterations": 3, "trials_per_iteration": 5,
                                    "seed": 0, "bag": str(bag), "request_timeout": 30.0, **opts}, env, timeout=90)
    finally:
        launch.stop(sim)
    assert status == 0, out
    assert "iter 3/3" in out and "accepted trial" not in out  # per-trial lines are DEBUG
    final = json.loads(bag.with_suffix(".final.json").read_text())
    assert final["testbed"] == "gym:InvertedPendulum-v5" and final["param_names"][-1] == "sigma_a0"
    reports = run_in_process("gym:InvertedPendulum-v5", "isps", iterations=3, trials_per_iteration=5, seed=0,
                             sim_seed=5, sim_name="gym_sim", testbed_options=opts)
    for a, b in zip(_published_thetas(bag), [r.theta for r in reports]):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
    np.testing.assert_allclose(final["theta"], reports[-1].next_theta, rtol=0, atol=1e-12)
    c = bagmod.read_bag(bag)
    assert len(c.trials) == 15 and c.testbed_options["gym_horizon"] == 100
    assert all(t.horizon == 100 and t.trial_id.startswith("gym_sim/") for t in c.trials)
    from isps_ros.cli import offline

    np.testing.assert_allclose(offline([str(bag)])["theta"], final["theta"], rtol=0, atol=1e-8)
    # replaying it with other gym options is refused at start-up (the policy class would differ)
    status, out = _run_learner({"testbed": "gym:InvertedPendulum-v5", "gym_horizon": 50, "replay": [str(bag)],
                                "bag": str(tmp_path / "other.mcap")}, env, timeout=60)
    assert status == 2 and "was recorded with testbed options" in out, out


def test_empty_list_parameters_are_typed_arrays(tmp_path, env):
    """ros2 param get shows a string / double array, not 'Byte values are: []' (issue 12)."""
    code = ("import sys; from isps_ros import node_glue; node_glue.init(sys.argv);"
            "from isps_ros.learner_node import LearnerNode; from rclpy.parameter import Parameter;"
            "n = LearnerNode();"
            "print(*[f'{k}={n.get_parameter(k).type_.name}:{n.describe_parameter(k).read_only}' for k in "
            "('replay', 'initial_theta', 'gym_obs_scale')]); n.destroy_node()")
    r = subprocess.run([sys.executable, "-c", code, "--ros-args", "-p", f"bag:={tmp_path}/p.mcap"], env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["replay=STRING_ARRAY:True", "initial_theta=DOUBLE_ARRAY:True",
                                "gym_obs_scale=DOUBLE_ARRAY:True"], r.stdout
    r = subprocess.run([sys.executable, "-c", code, "--ros-args", "-p", f"bag:={tmp_path}/q.mcap",
                        "-p", "initial_theta:=[1, 2]"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr  # integers still accepted (dynamic typing, coerced to float)


def test_second_simulator_raises_throughput(tmp_path, env):
    bag = tmp_path / "two.mcap"
    delay = 0.3
    sims = [launch.start("lqr_sim", {"seed": k, "name": f"sim{k}", "episode_delay": delay}, env=env,
                         node_name=f"sim{k}", stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for k in (1, 2)]
    try:
        time.sleep(1.0)
        status, out = _run_learner({"testbed": "lqr", "iterations": 3, "trials_per_iteration": 6,
                                    "bag": str(bag)}, env, timeout=90)
    finally:
        for s in sims:
            launch.stop(s)
    assert status == 0, out
    c = bagmod.read_bag(bag)
    senders = {t.trial_id.split("/")[0] for t in c.trials}
    assert senders == {"sim1", "sim2"}
    # on the last policy (both simulators surely discovered by then), one simulator would need
    # >= 5 * 0.3 s from the first to the sixth trial; two share the work
    msgs = [m for m in bagmod.scan_mcap(bag).messages if m.topic == wire.TRIAL_TOPIC]
    last = [(m.log_time_ns, t) for m, t in zip(msgs, c.trials) if t.policy_id == "p0002"]
    assert len(last) >= 6
    detail = [(round((ns - last[0][0]) / 1e9, 2), t.trial_id) for ns, t in last]
    assert {t.trial_id.split("/")[0] for _, t in last} == {"sim1", "sim2"}, detail
    elapsed = (last[5][0] - last[0][0]) / 1e9
    assert elapsed < 0.75 * 5 * delay, detail


def _spin_in_thread(context, node):
    from rclpy.executors import SingleThreadedExecutor
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(node)
    t = threading.Thread(target=ex.spin, daemon=True)
    t.start()
    return ex, t


def test_malformed_duplicate_and_rerequest(tmp_path, env):
    """Bad and duplicate trials are refused with one clear line; a silent simulator is re-requested."""
    import rclpy
    from rclpy.context import Context
    from std_msgs.msg import Float64MultiArray

    from isps_ros.episodes import EpisodeSource

    bag = tmp_path / "bad.mcap"
    learner = launch.start("learner", {"testbed": "lqr", "iterations": 1, "trials_per_iteration": 3,
                                       "bag": str(bag), "request_timeout": 1.0},
                           env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(env["ROS_DOMAIN_ID"]))
    node = None
    try:
        node = rclpy.create_node("test_publisher", context=ctx)
        got = []
        node.create_subscription(Float64MultiArray, wire.POLICY_TOPIC, lambda m: got.append(wire.decode_policy(m)),
                                 wire.qos_profile(wire.POLICY_TOPIC))
        pub = node.create_publisher(Float64MultiArray, wire.TRIAL_TOPIC, wire.qos_profile(wire.TRIAL_TOPIC))
        ex, _ = _spin_in_thread(ctx, node)
        deadline = time.monotonic() + 30
        # wait for a re-request (same policy, same count, new request_seq) -- nobody ran trials
        while time.monotonic() < deadline and not (len(got) >= 2 and got[-1].policy_id == got[0].policy_id):
            time.sleep(0.05)
        assert len(got) >= 2 and got[-1].request_seq > got[0].request_seq, got
        while time.monotonic() < deadline and pub.get_subscription_count() < 1:
            time.sleep(0.05)
        src = EpisodeSource("lqr", "tester", 0)
        src.on_policy(got[-1])
        good = src.run_episodes(3)
        bad_layout = Float64MultiArray(data=[1.0, 2.0, 3.0])
        tampered = src.to_msg(good[1])
        tampered.data[-1] += 0.5  # last logp off
        same_id = src.to_msg(good[1])  # another trial under good[0]'s id: a duplicate, not a resend
        for d in same_id.layout.dim:
            if d.label.startswith("trial_id="):
                d.label = f"trial_id={good[0].trial_id}"
        for msg in (bad_layout, src.to_msg(good[0]), same_id, tampered,
                    src.to_msg(good[1]), src.to_msg(good[2])):
            pub.publish(msg)
            time.sleep(0.05)
        out, _ = learner.communicate(timeout=30)
        ex.shutdown()
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        launch.stop(learner)
    assert learner.returncode == 0, out
    assert "re-requested" in out
    lines = [ln for ln in out.splitlines() if "refused trial" in ln]
    assert len(lines) == 3, out
    assert "refused trial from ?: layout" in lines[0] or "refused trial from ?: metadata" in lines[0]
    assert "duplicate: trial 'tester/p0000/0' is already in memory" in lines[1]
    assert "logp_mismatch" in lines[2]
    c = bagmod.read_bag(bag)
    assert len(c.trials) == 3 and [r.kind for r in c.refused][1:] == ["duplicate", "logp_mismatch"]
    assert c.refused[0].kind in ("layout", "metadata") and c.refused[0].reason in lines[0]
    assert any(p.get("rerequest") for p in c.progress)


def test_bad_parameters_and_bags_exit_nonzero_with_a_clear_error(tmp_path, env):
    cases = [
        ({"iterations": 0}, "iterations must be >= 1"),
        ({"algorithm": "nope"}, "algorithm: 'nope' is unknown"),
        ({"ess_threshold": "high"}, "ess_threshold must be float"),
        ({"ess_threshold_mode": "relative"}, "ess_threshold_mode must be"),
        ({"replay": [str(tmp_path / "missing.mcap")]}, "does not exist"),
        ({"testbed": "lqr", "replay": [str(BAGS / "cartpole.mcap")]}, "is for testbed 'cartpole'"),
    ]
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    cases.append(({"replay": [str(junk)]}, "unreadable"))
    for params, text in cases:
        status, out = _run_learner({"bag": str(tmp_path / "x.mcap"), **params}, env, timeout=30)
        assert status == 2, (params, out)
        assert text in out, (params, out)
        assert not (tmp_path / "x.mcap").exists()


def test_colcon_build_and_ament_index_resolve_every_executable(tmp_path, env):
    colcon = shutil.which("colcon") or str(Path(sys.executable).with_name("colcon"))
    src = tmp_path / "src" / "isps_ros"
    shutil.copytree(launch.ROOT, src, ignore=shutil.ignore_patterns(".git", ".venv", "runs", "build", "install",
                                                                    "log", "__pycache__", "*.egg-info"))
    r = subprocess.run([colcon, "build", "--base-paths", str(tmp_path / "src"), "--build-base",
                        str(tmp_path / "build"), "--install-base", str(tmp_path / "install")],
                       cwd=tmp_path, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    prefix_dir = tmp_path / "install" / "isps_ros"
    site = next(prefix_dir.glob("lib/python3*/site-packages"))
    benv = dict(env)
    benv["AMENT_PREFIX_PATH"] = os.pathsep.join([str(prefix_dir)] + [p for p in benv.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p])
    benv["PYTHONPATH"] = str(site)
    code = ("from ament_index_python import get_package_prefix; import os, sys;"
            "p = get_package_prefix('isps_ros');"
            "print(p); [print(os.path.join(p, 'lib', 'isps_ros', e)) for e in sys.argv[1:]]")
    exes = ["learner", "lqr_sim", "cartpole_sim", "mountain_car_sim", "acrobot_sim", "gym_sim", "isps"]
    r = subprocess.run([sys.executable, "-c", code, *exes], env=benv, capture_output=True, text=True, timeout=60,
                       cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.split()
    assert Path(lines[0]) == prefix_dir
    for path in lines[1:]:
        assert os.access(path, os.X_OK), path
    assert (prefix_dir / "share" / "isps_ros" / "package.xml").exists()
    assert (prefix_dir / "share" / "isps_ros" / "bags" / "lqr.mcap").exists()
    # the installed learner starts, imports from the install space and refuses a bad parameter
    r = subprocess.run([lines[1], "--ros-args", "-p", "iterations:=0", "-p", f"bag:={tmp_path}/y.mcap"],
                       env=benv, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2 and "iterations must be >= 1" in r.stderr, r.stdout + r.stderr
    # and the installed simulator runs and stops cleanly on SIGINT
    p = subprocess.Popen([lines[3]], env=benv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         start_new_session=True, cwd=tmp_path)
    try:
        time.sleep(2.0)
        assert launch.stop(p) == 0
        assert "waiting for /isps/policy" in p.stdout.read()
    finally:
        launch.stop(p)
