"""The main job (README command 1) end to end: two ROS 2 processes, bag, final JSON, PNG."""
import json
import os
import subprocess
import sys

import pytest

from isps_ros import bag as bagmod
from isps_ros import launch

pytestmark = pytest.mark.ros


def test_demo_runs_learner_and_simulator_and_writes_its_outputs(tmp_path):
    env = dict(launch.ros_env(97 - os.getpid() % 7))
    env["ISPS_DEMO_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "isps_ros.demo", "--iterations", "3", "--trials", "4", "--out", str(out)],
        env=env, capture_output=True, text=True, timeout=180, cwd=launch.ROOT,
    )
    text = proc.stdout + proc.stderr
    assert proc.returncode == 0, text
    assert "iter 3/3" in text and "demo: done" in text
    final = json.loads((out / "run.final.json").read_text())
    contents = bagmod.read_bag(out / "run.mcap")
    assert final["trials"] == len(contents.trials) == 12 and contents.complete
    # every trial acknowledged: a simulator whose outbox never empties stops at outbox_size trials
    assert "outbox: 12 acknowledged, 0 refused, 0 unacknowledged" in (out / "sim.log").read_text()
    png = (out / "learning_curve.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 10_000
