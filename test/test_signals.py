"""One SIGINT stops each node within 2 s (issue 12): 20 starts of every node, no hang allowed.

Each repetition starts a node on its own ROS_DOMAIN_ID, waits for its ready line, sends
one SIGINT and counts a hang if the process is still alive 2 s later (it is then killed).
The repetitions of a node run a few at a time so the test stays short.  A 2-s bound on a
loaded 2-core machine is generous: the nodes stop within one 0.1-s spin slice
(isps_ros/node_glue.py); the measured stop times are printed.
"""
import itertools
import os
import signal
import subprocess
import time

import pytest

from isps_ros import bag as bagmod
from isps_ros import launch

pytestmark = pytest.mark.ros

REPEATS = 20
AT_ONCE = 5
STOP_WITHIN = 2.0  # seconds, the bound
_domains = itertools.count()

NODES = {
    "learner": ({"testbed": "cartpole", "iterations": 3}, "learner isps on cartpole"),
    "cartpole_sim": ({"seed": 1}, "waiting for /isps/policy"),
    "gym_sim": ({"env_id": "InvertedPendulum-v5", "gym_horizon": 50}, "waiting for /isps/policy"),
}


def _start(exe, params, tmp_path, i):
    domain = (os.getpid() * 11 + next(_domains) * 17) % 100 + 101  # 101..200, apart from test_nodes' 1..100
    env = launch.ros_env(domain)
    if exe == "learner":
        params = {**params, "bag": str(tmp_path / f"{exe}{i}.mcap")}
    log = open(tmp_path / f"{exe}{i}.log", "w+")
    return launch.start(exe, params, env=env, stdout=log, stderr=subprocess.STDOUT), log


def _wait_ready(log, text, proc, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        log.seek(0)
        if text in log.read():
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("exe", list(NODES))
def test_one_sigint_stops_the_node_within_2_s(exe, tmp_path):
    params, ready = NODES[exe]
    hangs, times, failures = [], [], []
    for batch in range(0, REPEATS, AT_ONCE):
        started = [(i, *_start(exe, params, tmp_path, i)) for i in range(batch, min(REPEATS, batch + AT_ONCE))]
        try:
            for i, proc, log in started:
                if not _wait_ready(log, ready, proc):
                    log.seek(0)
                    failures.append((i, log.read()[-2000:]))
                    continue
                t0 = time.monotonic()
                os.killpg(proc.pid, signal.SIGINT)
                try:
                    status = proc.wait(timeout=STOP_WITHIN)
                    times.append(time.monotonic() - t0)
                    if status != 0:
                        log.seek(0)
                        failures.append((i, f"exit status {status}: " + log.read()[-2000:]))
                except subprocess.TimeoutExpired:
                    hangs.append(i)
        finally:
            for _, proc, log in started:
                launch.stop(proc, timeout=2.0)
                log.close()
    print(f"{exe}: {len(times)} stops, slowest {max(times, default=0):.2f} s, "
          f"mean {sum(times) / max(1, len(times)):.2f} s")
    assert not failures, failures[:2]
    assert not hangs, f"{exe}: {len(hangs)} of {REPEATS} ignored one SIGINT for {STOP_WITHIN} s: {hangs}"
    assert len(times) == REPEATS
    if exe == "learner":  # every bag was closed properly
        for i in range(REPEATS):
            assert bagmod.read_bag(tmp_path / f"{exe}{i}.mcap").complete, i


def test_sigterm_stops_the_learner_and_closes_the_bag(tmp_path):
    params, ready = NODES["learner"]
    proc, log = _start("learner", params, tmp_path, 99)
    try:
        assert _wait_ready(log, ready, proc)
        os.killpg(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=STOP_WITHIN) == 0
    finally:
        launch.stop(proc)
        log.close()
    assert bagmod.read_bag(tmp_path / "learner99.mcap").complete
