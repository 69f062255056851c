"""Network namespaces as stand-in machines: a learner "host" bridged to simulator "hosts".

Used by ``test/test_hosts.py`` and ``bench/scale.py --hosts`` to run nodes as if on
separate machines (one network namespace each, veth links into a bridge in the learner's
namespace, a private subnet 10.213.<k>.0/24, multicast routed for DDS discovery).  Needs
root and iproute2.  All traffic stays inside the namespaces it creates; :meth:`Hosts.close`
deletes them (and with them the links).

This module never imports rclpy.
"""
from __future__ import annotations

import itertools
import os
import subprocess

_counter = itertools.count()


def ip(*args) -> None:
    """Run ``ip ARGS``; RuntimeError with its message on failure."""
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if r.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {r.stderr.strip()}")


class Hosts:
    """``n_sims`` simulator namespaces bridged to a learner namespace on 10.213.<k>.0/24.

    Parameters
    ----------
    n_sims : int
        Simulator hosts: namespace ``sim_ns[i]`` has address 10.213.<k>.<i + 2> on its ``eth0``,
        whose peer ``v<i>`` is in the learner's bridge ``br0`` (10.213.<k>.1 = ``learner_ip``).

    Raises
    ------
    RuntimeError
        An ``ip`` command failed (no privilege, no iproute2); what was made is deleted.
    """

    def __init__(self, n_sims: int):
        tag = f"isps{os.getpid() % 100000}x{next(_counter)}"
        self.k = 1 + (os.getpid() + 7 * next(_counter)) % 250
        self.learner_ns = f"{tag}L"
        self.sim_ns = [f"{tag}S{i}" for i in range(n_sims)]
        self.learner_ip = f"10.213.{self.k}.1"
        self.created = []
        try:
            for ns in [self.learner_ns, *self.sim_ns]:
                ip("netns", "add", ns)
                self.created.append(ns)
                ip("-n", ns, "link", "set", "lo", "up")
            L = self.learner_ns
            ip("-n", L, "link", "add", "br0", "type", "bridge")
            ip("-n", L, "addr", "add", f"{self.learner_ip}/24", "dev", "br0")
            ip("-n", L, "link", "set", "br0", "up")
            ip("-n", L, "route", "add", "224.0.0.0/4", "dev", "br0")  # DDS discovery multicast
            for i, ns in enumerate(self.sim_ns):
                ip("-n", L, "link", "add", f"v{i}", "type", "veth", "peer", "name", "eth0", "netns", ns)
                ip("-n", L, "link", "set", f"v{i}", "master", "br0")
                ip("-n", L, "link", "set", f"v{i}", "up")
                ip("-n", ns, "addr", "add", f"10.213.{self.k}.{i + 2}/24", "dev", "eth0")
                ip("-n", ns, "link", "set", "eth0", "up")
                ip("-n", ns, "route", "add", "224.0.0.0/4", "dev", "eth0")
        except Exception:
            self.close()
            raise

    def link(self, i: int, up: bool) -> None:
        """Cut or restore simulator host i's link (the learner's end of its veth)."""
        ip("-n", self.learner_ns, "link", "set", f"v{i}", "up" if up else "down")

    def close(self) -> None:
        for ns in reversed(self.created):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=20)
        self.created = []

    def command(self, ns: str, cmd: list[str]) -> list[str]:
        """``cmd`` run inside namespace ``ns``."""
        return ["ip", "netns", "exec", ns, *cmd]


def dds_env(env: dict, static_peers: str | None = None) -> dict:
    """Environment for a node on one of these hosts: SUBNET discovery, UDP only (no shared memory,
    which would carry data past the links on one kernel), optionally ``ROS_STATIC_PEERS``."""
    out = {**env, "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET", "FASTDDS_BUILTIN_TRANSPORTS": "UDPv4"}
    if static_peers:
        out["ROS_STATIC_PEERS"] = static_peers
    return out


__all__ = ["Hosts", "ip", "dds_env"]
