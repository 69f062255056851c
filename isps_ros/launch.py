"""Start the learner and simulator nodes as separate processes (a tiny stand-in for ros2 launch).

Used by ``scripts/demo`` (:mod:`isps_ros.demo`), ``scripts/record_bags.py`` and the
multi-process tests.  Each node is ``python -m <module> --ros-args -p name:=value ...``
with this package importable, so it works with or without ``ros2 run``.

This module never imports rclpy.
"""
from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any, Mapping

ROOT = Path(__file__).resolve().parent.parent

#: executable name -> module run with ``python -m``
MODULES = {
    "learner": "isps_ros.learner_node",
    "lqr_sim": "sim_nodes.lqr_sim",
    "cartpole_sim": "sim_nodes.cartpole_sim",
    "mountain_car_sim": "sim_nodes.mountain_car_sim",
    "acrobot_sim": "sim_nodes.acrobot_sim",
    "gym_sim": "sim_nodes.gym_sim",
}


#: executable name -> its default node name (the logger name of ``--log-level <name>:=debug``)
NODE_NAMES = {"learner": "isps_learner", "gym_sim": "gym_sim",
              **{exe: f"sim_{exe[:-4]}" for exe in MODULES if exe.endswith("_sim") and exe != "gym_sim"}}


def param_text(value: Any) -> str:
    """A parameter value as ``--ros-args -p name:=<text>`` wants it (YAML)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(f"'{v}'" if isinstance(v, str) else param_text(v) for v in value) + "]"
    return str(value)


def node_command(exe: str, params: Mapping[str, Any] | None = None, node_name: str | None = None,
                 debug_log: bool = False) -> list[str]:
    """The command line of one node (``exe`` as in :data:`MODULES`).

    ``debug_log`` sets the node's logger to DEBUG, which adds its per-trial lines
    (``accepted trial <id>``, ``sent trial <id>``: the ledgers of the fault tests).
    """
    cmd = [sys.executable, "-m", MODULES[exe], "--ros-args"]
    if node_name:
        cmd += ["-r", f"__node:={node_name}"]
    if debug_log:
        cmd += ["--log-level", f"{node_name or NODE_NAMES[exe]}:=debug"]
    for k, v in (params or {}).items():
        cmd += ["-p", f"{k}:={param_text(v)}"]
    return cmd


def ros_env(domain_id: int | None = None, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for a node: this package on PYTHONPATH, localhost discovery, a domain id."""
    env = dict(os.environ if base is None else base)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env["PYTHONUNBUFFERED"] = "1"
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(int(domain_id))
    return env


def start(exe: str, params=None, env=None, node_name=None, debug_log: bool = False, **popen) -> subprocess.Popen:
    """Start a node process (its own process group, so :func:`stop` reaches it alone)."""
    return subprocess.Popen(node_command(exe, params, node_name, debug_log), env=env, start_new_session=True,
                            **popen)


def stop(proc: subprocess.Popen, timeout: float = 5.0) -> int | None:
    """SIGINT, then SIGTERM, then SIGKILL a node started by :func:`start`; returns its status."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        if proc.poll() is not None:
            break
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            continue
    return proc.poll()


def kill9(proc: subprocess.Popen, timeout: float = 10.0) -> int | None:
    """SIGKILL a node started by :func:`start` (its process group: no clean-up runs); returns its status."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    return proc.wait(timeout=timeout)


_SHM_MAP = re.compile(r"/dev/shm/(fastrtps_\S+?)( \(deleted\))?$")


def shm_segments(pid="self") -> dict[str, list[str]]:
    """Fast DDS shared-memory segments (``/dev/shm/fastrtps_*``) process ``pid`` has mapped (Linux).

    ``{"live": [...], "deleted": [...]}``, names sorted and unique; both empty where ``/proc`` is
    unreadable.  A *deleted* port segment (``fastrtps_port<N>``) was unlinked while this process had
    it mapped: a process that still writes into it reaches nobody (docs/reliability.md, "Known limits").
    """
    live, deleted = set(), set()
    try:
        with open(f"/proc/{pid}/maps") as f:
            for line in f:
                m = _SHM_MAP.search(line.rstrip("\n"))
                if m:
                    (deleted if m.group(2) else live).add(m.group(1))
    except OSError:
        pass
    return {"live": sorted(live), "deleted": sorted(deleted)}


__all__ = ["MODULES", "NODE_NAMES", "ROOT", "kill9", "node_command", "param_text", "ros_env", "shm_segments", "start",
           "stop"]
