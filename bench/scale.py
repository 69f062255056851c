"""Scale benchmark (not a test): trials/s the learner accepts with 1, 4 and 8 simulator processes.

    PYTHONPATH=. python bench/scale.py --sims 1 4 8 --commit-interval 0 0.02 --trials 300 \
        --profile --out /tmp/scale
    PYTHONPATH=. python bench/scale.py --net local hosts --log-level warn --out /tmp/scale_net

For each (number of simulators, commit_interval) it starts the learner (LQR, ``ours``, one
iteration of ``--trials`` trials at the initial policy, then the final proposal) and that many
LQR simulator processes without episode delay (localhost discovery, their own ROS_DOMAIN_ID).
A trial counts as accepted when it is validated (``wire.decode_trial``: structure, columns,
theta, log-probability recomputation), written to the bag, fsynced (per message, or by the
group commit) and in the memory; the rate is accepted trials over the span of their bag log
times (first to last).  Every run also checks that each trial id is in the bag once and that
every simulator's trials were all acknowledged (their ledgers: ``unacknowledged`` counts trials
still in a simulator's outbox when it was stopped, i.e. sent but never recorded in this run).
Simulators resend after ``ack_timeout`` 1 s and the learner drains for 3 s, so resends of trials
DDS dropped under overload (the learner's KEEP_LAST 1000 reader history overflowing) are taken.

``--net hosts`` puts every simulator in its own network namespace (a stand-in machine, UDP over
veth links, SUBNET discovery; needs root).  ``--profile`` runs the learner once more per configuration under cProfile and splits the time of
its trial callback into validation, bag writing (of which fsync), the search (proposals) and
publishing, and reports the executor's idle time.  Results: docs/benchmarks.md.
"""
from __future__ import annotations

import argparse
import json
import os
import pstats
import re
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from isps_ros import bag as bagmod  # noqa: E402
from isps_ros import launch, wire  # noqa: E402
from isps_ros.episodes import read_ledger  # noqa: E402


def run_once(out: Path, n_sims: int, commit_interval: float, trials: int, domain: int, profile: bool,
             log_level: str = "info", hosts: bool = False) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    env = launch.ros_env(domain)
    net = None
    if hosts:  # every simulator on its own "machine" (network namespace), UDP through veth links
        from isps_ros.netns import Hosts, dds_env

        net = Hosts(n_sims)
        env = dds_env(env)

    def where(k, cmd):
        return cmd if net is None else net.command(net.learner_ns if k is None else net.sim_ns[k], cmd)
    bag = out / "run.mcap"
    for p in out.glob("*"):
        p.unlink()
    params = {"testbed": "lqr", "algorithm": "ours", "iterations": 1, "trials_per_iteration": trials,
              "seed": 0, "bag": str(bag), "request_timeout": 30.0, "drain_timeout": 3.0,
              "commit_interval": commit_interval}
    sims = []
    for k in range(n_sims):
        log = open(out / f"sim{k}.log", "w")
        cmd = launch.node_command("lqr_sim", {"name": f"sim{k}", "seed": k, "ledger": str(out / f"sim{k}.ledger"),
                                              "ack_timeout": 1.0, "outbox_size": 1000}, f"sim{k}")
        sims.append((subprocess.Popen(where(k, cmd), env=env, start_new_session=True, stdout=log,
                                      stderr=subprocess.STDOUT), log))
    time.sleep(1.0)
    cmd = launch.node_command("learner", params) + ["--log-level", log_level]
    prof = out / "learner.prof"
    if profile:
        cmd = [sys.executable, "-m", "cProfile", "-o", str(prof)] + cmd[1:]
    llog = open(out / "learner.log", "w")
    learner = subprocess.Popen(where(None, cmd), env=env, start_new_session=True, stdout=llog,
                               stderr=subprocess.STDOUT)
    try:
        status = learner.wait(timeout=300)
    finally:
        launch.stop(learner)
        for p, log in sims:
            launch.stop(p)
            log.close()
        llog.close()
        if net is not None:
            net.close()
    if status != 0:
        raise RuntimeError(f"learner exited {status}: {(out / 'learner.log').read_text()[-2000:]}")
    scan = bagmod.scan_mcap(bag)
    times = [m.log_time_ns for m in scan.messages if m.topic == wire.TRIAL_TOPIC]
    ids = [wire.decode_trial(m.data).trial_id for m in scan.messages if m.topic == wire.TRIAL_TOPIC]
    sent, unacked = [], []
    for k in range(n_sims):
        led = read_ledger(out / f"sim{k}.ledger")
        sent += led["sent"]
        unacked += led["unacknowledged"]
    span = (max(times) - min(times)) / 1e9
    res = {"sims": n_sims, "hosts": hosts, "commit_interval": commit_interval, "log_level": log_level, "accepted": len(ids), "span_s": round(span, 3),
           "trials_per_s": round((len(ids) - 1) / span, 1) if span > 0 else None,
           "ids_unique": len(ids) == len(set(ids)), "sent": len(sent), "unacknowledged": len(unacked),
           "all_sent_recorded": set(sent) <= set(ids), "profiled": profile}
    if profile:
        res["profile"] = split_profile(prof)
    return res


#: (label, file suffix, function name) of the parts of the learner's trial path
PARTS = [
    ("on_trial", "learner_node.py", "_on_trial"),
    ("validate", "wire.py", "decode_trial"),
    ("bag_write", "bag.py", "write"),
    ("fsync", "~", "<built-in method posix.fsync>"),
    ("session_add", "session.py", "add"),
    ("policy_encode", "wire.py", "policy_to_msg"),
    ("ack", "learner_node.py", "_ack"),
    ("log_lines", "rcutils_logger.py", "info"),
    ("search", "session.py", "_propose"),
    ("final_search", "session.py", "_finish"),
    ("publish", "publisher.py", "publish"),
    ("idle_wait", "executors.py", "_wait_for_ready_callbacks"),
]


def split_profile(path: Path) -> dict:
    st = pstats.Stats(str(path))
    out = {}
    for label, suffix, name in PARTS:
        tot = 0.0
        for (fn, _, func), (_, _, _, ct, _) in st.stats.items():
            if func == name and (fn.endswith(suffix) or suffix == "~"):
                tot += ct
        out[label] = round(tot, 3)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sims", type=int, nargs="+", default=[1, 4, 8])
    ap.add_argument("--commit-interval", type=float, nargs="+", default=[0.0, 0.02])
    ap.add_argument("--trials", type=int, default=300, help="trials wanted (one iteration at the initial policy)")
    ap.add_argument("--profile", action="store_true", help="also one cProfile run per configuration")
    ap.add_argument("--domain", type=int, default=77)
    ap.add_argument("--net", nargs="+", default=["local"], choices=["local", "hosts"],
                    help="local: every process on localhost; hosts: each simulator in its own network "
                    "namespace (needs root; isps_ros.netns)")
    ap.add_argument("--log-level", nargs="+", default=["info"], choices=["debug", "info", "warn"],
                    help="learner log levels to run (info logs one line per accepted trial)")
    ap.add_argument("--out", default="/tmp/isps_scale")
    args = ap.parse_args(argv)
    results = []
    for net in args.net:
        for level in args.log_level:
            for ci in args.commit_interval:
                for n in args.sims:
                    for prof in ([False, True] if args.profile else [False]):
                        r = run_once(Path(args.out) / f"{net}_s{n}_c{ci}_{level}_{'p' if prof else 'r'}", n, ci,
                                     args.trials, args.domain, prof, level, net == "hosts")
                        print(json.dumps(r), flush=True)
                        results.append(r)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "scale.json").write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
