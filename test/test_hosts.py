"""Issue 13.3: simulators on other hosts, through DDS, with a link that goes down mid-run.

Three network namespaces stand for three machines: the learner's, joined by a bridge
to two simulator "hosts" over veth links on a private subnet (10.213.<k>.0/24, made
and deleted by the test; traffic goes only to addresses inside these namespaces).
Discovery is configured as across machines: ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET``
(multicast) everywhere, and ``ROS_STATIC_PEERS`` (the learner's address) on the second
simulator.  Fast DDS's shared-memory transport is switched off
(``FASTDDS_BUILTIN_TRANSPORTS=UDPv4``): on one kernel it would carry the data past the
veth links, which the test must be able to cut.

Needs root (CI runs as root); skipped, with the reason, without the privilege.
"""
import json
import os
import re
import shutil
import subprocess
import time

import pytest

from isps_ros import bag as bagmod
from isps_ros import launch
from isps_ros.episodes import read_ledger
from isps_ros.netns import Hosts, dds_env
from test_reliability import Node, recorded_trial_ids, wait_for

pytestmark = pytest.mark.ros


def _hosts_or_skip(n):
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 to build network namespaces (CI runs as root)")
    try:
        return Hosts(n)
    except RuntimeError as exc:
        pytest.skip(f"cannot build network namespaces here: {exc}")


class NsNode(Node):
    """A node process inside a network namespace."""

    def __init__(self, ns, exe, params, env, log, node_name=None):
        self.log = log
        self._f = open(log, "w")
        # DEBUG: the per-trial 'sent trial' lines with their times are read below
        cmd = ["ip", "netns", "exec", ns, *launch.node_command(exe, params, node_name, debug_log=True)]
        self.proc = subprocess.Popen(cmd, env=env, start_new_session=True, stdout=self._f, stderr=subprocess.STDOUT)


def _times(text, pattern):
    """ROS log timestamps (s) of the lines matching ``pattern``."""
    return [float(m.group(1)) for m in re.finditer(rf"\[\w+\] \[([0-9.]+)\] \[[^\]]+\]: {pattern}", text)]


def test_simulators_on_other_hosts_survive_a_link_outage(tmp_path):
    hosts = _hosts_or_skip(2)
    domain = 150 + os.getpid() % 50
    base = dds_env(launch.ros_env(domain))
    sim_env = [base, dds_env(base, static_peers=hosts.learner_ip)]
    bag = tmp_path / "hosts.mcap"
    M, iterations = 6, 7  # long enough that the run goes on well after the link is back
    nodes = []
    try:
        learner = NsNode(hosts.learner_ns, "learner",
                         {"testbed": "lqr", "iterations": iterations, "trials_per_iteration": M, "seed": 0,
                          "bag": str(bag), "request_timeout": 10.0, "drain_timeout": 2.0}, base,
                         tmp_path / "learner.log")
        nodes.append(learner)
        sims = []
        for i, ns in enumerate(hosts.sim_ns):
            sims.append(NsNode(ns, "lqr_sim", {"name": f"sim{i}", "seed": i, "episode_delay": 0.25,
                                               "ack_timeout": 1.0, "ledger": str(tmp_path / f"sim{i}.ledger")},
                               sim_env[i], tmp_path / f"sim{i}.log", node_name=f"sim{i}"))
        nodes += sims

        def from_sim(i):
            try:
                return sum(t.startswith(f"sim{i}/") for t in recorded_trial_ids(bag))
            except (bagmod.BagError, OSError):
                return 0
        wait_for(lambda: from_sim(0) >= 2 and from_sim(1) >= 2, 60, "trials from both simulator hosts")
        hosts.link(1, up=False)
        down_at = time.time()
        time.sleep(0.5)  # what was already in the learner's socket buffer is taken by now
        n1_down, n0_down = from_sim(1), from_sim(0)
        time.sleep(3.5)
        during = from_sim(0) - n0_down, from_sim(1) - n1_down
        hosts.link(1, up=True)
        up_at = time.time()
        status = learner.wait(120)
        for s in sims:
            s.stop()
        out = learner.text()
        sim_out = [s.text() for s in sims]
    finally:
        for n in nodes:
            n.stop()
        hosts.close()
    assert status == 0, out[-3000:]
    assert during[0] >= 1 and during[1] == 0, during  # the outage was real, the other host went on
    assert re.search(r"iter \d+/\d+", out) and _times(out, r"iter \d+/")[-1] > up_at + 1.0, \
        "the run ended too soon after the outage to show the cut-off host's trials arriving"

    c = bagmod.read_bag(bag)
    ids = recorded_trial_ids(bag)
    assert c.complete and not c.refused and len(ids) == len(set(ids)), "a trial recorded twice"
    assert json.loads(bag.with_suffix(".final.json").read_text())["trials"] == len(ids) >= iterations * M
    sent = []
    for i in range(2):
        led = read_ledger(tmp_path / f"sim{i}.ledger")
        assert not led["unacknowledged"], (i, led["unacknowledged"])
        sent += led["sent"]
    assert sorted(sent) == sorted(ids), set(sent) ^ set(ids)  # nothing lost, nothing doubled
    # the cut-off simulator came back: trials it sent after the link returned are in the bag
    after = [t for t in _times(sim_out[1], r"sent trial (\S+)") if t > up_at]
    assert after, sim_out[1][-2000:]
    print(f"outage {up_at - down_at:.1f} s; during it sim0 +{during[0]}, sim1 +{during[1]} trials recorded; "
          f"{sum(len(read_ledger(tmp_path / f'sim{i}.ledger')['resent']) for i in range(2))} resends")
