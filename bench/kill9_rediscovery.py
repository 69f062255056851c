"""Reproduction (not a test): after a learner ``kill -9`` and restart, does each simulator reach it?

    PYTHONPATH=. python bench/kill9_rediscovery.py --cycles 70 --out /tmp/k9
    PYTHONPATH=. python bench/kill9_rediscovery.py --cycles 6 --chain 6 --kill-mode gdb --freeze-sims --out /tmp/k9g
    PYTHONPATH=. python bench/kill9_rediscovery.py --cycles 30 --transport UDPv4 --discovery SUBNET --out /tmp/k9u

Two LQR simulators (as in ``test_delivery.py::test_learner_kill_9_at_several_points_loses_and_doubles_nothing``:
30 ms episodes, ``ack_timeout`` 0.5 s) run while a learner is started, ``kill -9``ed after a few new
trials, and restarted with ``replay:=[previous bag]``, ``--cycles`` times (a fresh pair of simulators
every ``--chain`` restarts).  For each restart and each simulator it records whether the new learner
took any trial from it (its DEBUG ``accepted trial simK/`` or ``trial simK/... resent`` lines) within
``--timeout`` seconds: a simulator it did not hear is a *deaf pair*.  For every pair it also records
the simulator's ``/dev/shm/fastrtps_port<N>`` mappings that ``/proc/<pid>/maps`` marks ``(deleted)``
and the port segments the learner maps: a simulator still writing into an unlinked copy of the
learner's port segment would be the Fast DDS shared-memory failure of eProsima/Fast-DDS#4728
(a restarted participant takes the same port, finds the old segment a zombie and replaces it).

The learner's worst moments for that, forced: ``--kill-mode gdb`` kills it (gdb breakpoint in
``MessageReceiver::processCDRMsg``) while its shared-memory receive thread for user data
(``dds.shm.<7400 + 250 d + 11 + 2 i>``, where the trials arrive) is inside a message, i.e. not
waiting on its port; ``--freeze-sims`` SIGSTOPs the simulators from the kill until the restarted
learner has mapped its port segments, so no simulator can see the dead port before it is replaced.
Careful with ``--freeze-sims``: in one run a process stopped or killed while creating a port segment left
``/dev/shm/fastrtps_port7002`` created but never initialised, and every new Fast DDS participant on the host
(any domain) that picked that port then hung in node creation until SIGKILLed and the segment removed
(check ``xxd -l 4 /dev/shm/fastrtps_port*``: an initialised segment starts ``0200 0000``).

``--transport`` sets ``FASTDDS_BUILTIN_TRANSPORTS`` in every node's environment (``unset``: leave it).
With ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (the default here, from ``launch.ros_env``)
rmw_fastrtps_cpp configures its own transports (shared memory + UDPv4) and the variable has no effect:
compare transports with ``--discovery SUBNET`` or ``SYSTEM_DEFAULT``.  One JSON line per pair goes to
``<out>/pairs.jsonl``; the summary is printed.  Results: docs/reliability.md, "Known limits".
"""
from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from isps_ros import bag as bagmod  # noqa: E402
from isps_ros import launch, wire  # noqa: E402

GDB_SCRIPT = """
import gdb
gdb.execute("set pagination off")
gdb.Breakpoint("eprosima::fastrtps::rtps::MessageReceiver::processCDRMsg")
for _ in range(500):
    gdb.execute("continue")
    name = gdb.selected_thread().name or ""
    if name.startswith("{prefix}"):
        print("STOPPED_IN " + name)
        gdb.execute("bt 10")
        break
{before_kill}
gdb.execute("kill")
"""


class Proc:
    """A node process, its output in a file."""

    def __init__(self, exe, params, env, log, node_name=None):
        self.log = Path(log)
        self._f = open(self.log, "w")
        self.proc = launch.start(exe, params, env=env, node_name=node_name, debug_log=True, stdout=self._f,
                                 stderr=subprocess.STDOUT)

    def text(self) -> str:
        self._f.flush()
        return self.log.read_text(errors="replace")

    def kill9(self):
        launch.kill9(self.proc)
        self._f.close()

    def kill9_in_receive(self, thread_prefix: str, log, stop_first=()) -> bool:
        """SIGKILL while a Fast DDS receive thread whose name starts with ``thread_prefix`` is inside a message
        (gdb breakpoint in ``MessageReceiver::processCDRMsg``): the moment that thread's listener is not waiting
        on its shared-memory port; the processes ``stop_first`` are SIGSTOPped just before.  False if gdb did
        not stop there (then a plain SIGKILL)."""
        script = Path(log).with_suffix(".gdb.py")
        before = "".join(f'gdb.execute("shell kill -STOP {pid}")\n' for pid in stop_first)
        script.write_text(GDB_SCRIPT.format(prefix=thread_prefix, before_kill=before))
        cmd = ["gdb", "-p", str(self.proc.pid), "-batch", "-nx", "-x", str(script)]
        try:
            out = subprocess.run(cmd, capture_output=True, text=True, timeout=90).stdout
        except subprocess.TimeoutExpired:
            out = ""
        Path(log).write_text(out)
        self.kill9()
        return "STOPPED_IN " in out

    def stop(self):
        launch.stop(self.proc)
        if not self._f.closed:
            self._f.close()


def port_maps(pid: int) -> dict[str, list[str]]:
    """The ``fastrtps_port<N>`` segments ``pid`` has mapped: ``{"live": [...], "deleted": [...]}``."""
    return {k: [n for n in v if n.startswith("fastrtps_port")] for k, v in launch.shm_segments(pid).items()}


def n_trials(path) -> int:
    try:
        return sum(1 for m in bagmod.scan_mcap(path).messages if m.topic == wire.TRIAL_TOPIC)
    except (bagmod.BagError, OSError):
        return 0


def heard(text: str, k: int) -> bool:
    return re.search(rf"(accepted trial sim{k}/|trial sim{k}/\S+ resent)", text) is not None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=20, help="learner restarts in all")
    ap.add_argument("--chain", type=int, default=10, help="restarts per pair of simulators")
    ap.add_argument("--kill-after", type=int, nargs="+", default=[4, 9, 8],
                    help="new trials each learner records before its kill -9 (cycled)")
    ap.add_argument("--timeout", type=float, default=20.0, help="seconds a restarted learner has to hear each sim")
    ap.add_argument("--transport", default="unset", help="FASTDDS_BUILTIN_TRANSPORTS for the nodes ('unset': leave it)")
    ap.add_argument("--episode-delay", type=float, default=0.03,
                    help="simulators' episode_delay (smaller: more traffic into the learner when it is killed)")
    ap.add_argument("--discovery", default=None,
                    help="ROS_AUTOMATIC_DISCOVERY_RANGE for the nodes (default: launch.ros_env's, LOCALHOST)")
    ap.add_argument("--kill-mode", choices=["plain", "gdb"], default="plain",
                    help="gdb: kill the learner while its shared-memory receive thread for user data is inside a "
                         "message (needs gdb and ptrace)")
    ap.add_argument("--freeze-sims", action="store_true",
                    help="SIGSTOP the simulators from just before the kill until the restarted learner has opened its "
                         "shared-memory ports (a simulator that gets no CPU while the learner restarts)")
    ap.add_argument("--domain", type=int, default=215)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    env = launch.ros_env(a.domain)
    env.pop("FASTDDS_BUILTIN_TRANSPORTS", None)
    if a.discovery:
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = a.discovery
    if a.transport != "unset":
        env["FASTDDS_BUILTIN_TRANSPORTS"] = a.transport
    common = {"testbed": "lqr", "iterations": 100000, "trials_per_iteration": 6, "seed": 0,
              "request_timeout": 5.0, "drain_timeout": 2.0}
    pairs = open(a.out / "pairs.jsonl", "w")
    deaf = total = 0
    cycle = 0
    chain = 0
    while cycle < a.cycles:
        d = a.out / f"chain{chain}"
        d.mkdir(exist_ok=True)
        sims = [Proc("lqr_sim", {"name": f"sim{k}", "seed": k, "episode_delay": a.episode_delay, "ack_timeout": 0.5},
                     env, d / f"sim{k}.log", node_name=f"sim{k}") for k in (1, 2)]
        prev = None
        learner = None
        frozen = False
        try:
            for i in range(a.chain + 1):  # learner 0 is the first life, 1..chain are restarts
                if i and cycle >= a.cycles:
                    break
                b = d / f"run{i}.mcap"
                params = {**common, "bag": str(b)}
                if prev is not None:
                    params["replay"] = [str(prev)]
                learner = Proc("learner", params, env, d / f"learner{i}.log")
                if frozen:
                    t = time.monotonic()
                    while len(port_maps(learner.proc.pid)["live"]) < 2 and time.monotonic() - t < 30:
                        time.sleep(0.02)
                    time.sleep(0.2)
                    for s in sims:
                        os.kill(s.proc.pid, signal.SIGCONT)
                    frozen = False
                n0 = n_trials(prev) if prev is not None else 0
                want = n0 + a.kill_after[i % len(a.kill_after)]
                t0 = time.monotonic()
                got = {1: False, 2: False}
                while time.monotonic() - t0 < a.timeout + (0 if i else 30):
                    if learner.proc.poll() is not None:
                        raise SystemExit(f"learner {d}/learner{i} exited: {learner.text()[-2000:]}")
                    text = learner.text()
                    got = {k: heard(text, k) for k in (1, 2)}
                    if all(got.values()) and n_trials(b) >= want:
                        break
                    time.sleep(0.1)
                if i:  # a restart: record each pair
                    lmaps = port_maps(learner.proc.pid)
                    for k, s in zip((1, 2), sims):
                        smaps = port_maps(s.proc.pid)
                        rec = {"chain": chain, "restart": i, "cycle": cycle, "sim": f"sim{k}", "heard": got[k],
                               "seconds": round(time.monotonic() - t0, 2),
                               "sim_deleted_ports": smaps["deleted"], "sim_live_ports": smaps["live"],
                               "learner_ports": lmaps["live"]}
                        pairs.write(json.dumps(rec) + "\n")
                        pairs.flush()
                        total += 1
                        deaf += not got[k]
                        if not got[k]:
                            print(f"DEAF: chain {chain} restart {i}: sim{k}; sim{k} maps deleted "
                                  f"{smaps['deleted']}, learner maps {lmaps['live']}", flush=True)
                    cycle += 1
                frozen = a.freeze_sims
                if a.freeze_sims and a.kill_mode == "plain":
                    for s in sims:
                        os.kill(s.proc.pid, signal.SIGSTOP)
                if a.kill_mode != "plain":
                    prefix = f"dds.shm.{(7400 + 250 * a.domain) // 100}"  # its port 7400 + 250 d + 11 + 2 i
                    hit = learner.kill9_in_receive(prefix, d / f"gdb{i}.txt",
                                                   [s.proc.pid for s in sims] if a.freeze_sims else ())
                    print(f"chain {chain} learner {i}: killed {'in a ' + prefix + '* message' if hit else 'plainly'}",
                          flush=True)
                else:
                    learner.kill9()
                learner = None
                prev = b
        finally:
            for s in sims:
                os.kill(s.proc.pid, signal.SIGCONT)
            if learner is not None:
                learner.stop()
            for s in sims:
                s.stop()
        chain += 1
        print(f"after chain {chain}: {deaf} deaf of {total} (restart, simulator) pairs", flush=True)
    pairs.close()
    print(f"transport {a.transport}, discovery {env['ROS_AUTOMATIC_DISCOVERY_RANGE']}, episode_delay "
          f"{a.episode_delay:g} s: {deaf} deaf (restart, simulator) pairs of {total} "
          f"({a.cycles} restarts, timeout {a.timeout:g} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
