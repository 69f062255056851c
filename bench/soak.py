"""Soak benchmark (not a test): 3 simulators, >= 2,000 trials through DDS, every trial accounted for.

    PYTHONPATH=. python bench/soak.py --iterations 100 --trials-per-iteration 20 --sims 3 \
        --algorithm ours --out /tmp/soak

Starts one learner and ``--sims`` LQR simulator processes (localhost discovery, their own
ROS_DOMAIN_ID), samples the learner's resident memory (``VmRSS`` in /proc/<pid>/status)
every ``--sample`` seconds, and at the end compares

* trials **sent**: the sum of the ``sent <n> trials`` each simulator prints at exit (and
  its per-trial ``sent trial <id>`` ledger);
* trials **received**: the learner's ``accepted trial <id>`` log lines;
* trials **recorded**: trial messages in the bag (``bag.scan_mcap``, duplicates counted);
* trials **learned from**: ``trials`` in the final JSON (the memory behind the final policy).

It prints one JSON object (also written to ``<out>/soak.json``) with those counts, the
throughput (trials/s from the first to the last accepted trial), the RSS samples and
the RSS growth per trial (least-squares slope of RSS against trials accepted).
Results and the reading of them: docs/reliability.md.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from isps_ros import bag as bagmod  # noqa: E402
from isps_ros import launch, wire  # noqa: E402


def vm_rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def count_lines(path: Path, needle: str) -> int:
    try:
        return path.read_text(errors="replace").count(needle)
    except OSError:
        return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=100)
    ap.add_argument("--trials-per-iteration", type=int, default=20)
    ap.add_argument("--sims", type=int, default=3)
    ap.add_argument("--algorithm", default="ours")
    ap.add_argument("--episode-delay", type=float, default=0.0)
    ap.add_argument("--sample", type=float, default=2.0, help="seconds between RSS samples")
    ap.add_argument("--domain", type=int, default=87)
    ap.add_argument("--timeout", type=float, default=1200.0)
    ap.add_argument("--out", default="/tmp/isps_soak")
    args = ap.parse_args(argv)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bag = out / "soak.mcap"
    for p in (bag, bag.with_suffix(".final.json"), out / "metadata.yaml"):
        if p.exists():
            p.unlink()
    env = launch.ros_env(args.domain)
    logs = {}
    sims = {}
    for k in range(1, args.sims + 1):
        name = f"sim{k}"
        logs[name] = open(out / f"{name}.log", "w")
        sims[name] = launch.start("lqr_sim", {"name": name, "seed": k, "episode_delay": args.episode_delay},
                                  env=env, node_name=name, debug_log=True, stdout=logs[name], stderr=subprocess.STDOUT)
    time.sleep(1.0)
    llog_path = out / "learner.log"
    llog = open(llog_path, "w")
    t0 = time.monotonic()
    learner = launch.start("learner", {"testbed": "lqr", "algorithm": args.algorithm, "iterations": args.iterations,
                                       "trials_per_iteration": args.trials_per_iteration, "seed": 0,
                                       "bag": str(bag), "request_timeout": 10.0, "drain_timeout": 1.0},
                           env=env, debug_log=True, stdout=llog, stderr=subprocess.STDOUT)
    samples = []  # (seconds, VmRSS KiB, trials accepted so far)
    try:
        while learner.poll() is None and time.monotonic() - t0 < args.timeout:
            rss = vm_rss_kib(learner.pid)
            if rss is not None:
                llog.flush()
                samples.append((round(time.monotonic() - t0, 2), rss, count_lines(llog_path, "accepted trial ")))
            time.sleep(args.sample)
        status = learner.wait(timeout=30)
    finally:
        launch.stop(learner)
        for p in sims.values():
            launch.stop(p)
        for f in [llog, *logs.values()]:
            f.close()
    wall = time.monotonic() - t0

    sent_total, sent_ids = {}, []
    for name in sims:
        text = (out / f"{name}.log").read_text(errors="replace")
        m = re.search(rf"\[{re.escape(name)}\] sent (\d+) trials", text)
        sent_total[name] = int(m.group(1)) if m else None
        sent_ids += re.findall(r"sent trial (\S+)", text)
    ltext = llog_path.read_text(errors="replace")
    received = re.findall(r"accepted trial (\S+?):", ltext)
    refused = ltext.count("refused trial")
    rereq = ltext.count("re-requested")
    scan = bagmod.scan_mcap(bag)
    trial_msgs = [m for m in scan.messages if m.topic == wire.TRIAL_TOPIC]
    recorded = [wire.decode_trial(m.data).trial_id for m in trial_msgs]
    final = json.loads(bag.with_suffix(".final.json").read_text())
    ts = [m.log_time_ns for m in trial_msgs]
    span = (max(ts) - min(ts)) / 1e9 if len(ts) > 1 else float("nan")
    iters = re.findall(r"iter (\d+)/\d+ +trials (\d+)", ltext)
    s = np.array([(r, n) for _, r, n in samples if n > 0], dtype=float)
    slope = float(np.polyfit(s[:, 1], s[:, 0], 1)[0]) * 1024 if len(s) >= 3 else None
    result = {
        "command": " ".join(["python", "bench/soak.py"] + (argv if argv is not None else sys.argv[1:])),
        "learner_status": status,
        "algorithm": args.algorithm,
        "sims": args.sims,
        "iterations": args.iterations,
        "trials_per_iteration": args.trials_per_iteration,
        "sent": sum(v or 0 for v in sent_total.values()),
        "sent_per_sim": sent_total,
        "sent_ledger": len(sent_ids),
        "received": len(received),
        "recorded": len(recorded),
        "recorded_unique": len(set(recorded)),
        "learned_from": final["trials"],
        "late_trials": final.get("late_trials"),
        "refused": refused,
        "rerequests": rereq,
        "ids_equal": set(sent_ids) == set(received) == set(recorded),
        "bag_complete": scan.complete,
        "bag_bytes": bag.stat().st_size,
        "bag_bytes_per_trial": round(bag.stat().st_size / max(1, len(recorded))),
        "wall_s": round(wall, 1),
        "trial_span_s": round(span, 2),
        "throughput_trials_per_s": round(len(recorded) / span, 1) if span == span else None,
        "rss_kib_first": samples[0][1] if samples else None,
        "rss_kib_last": samples[-1][1] if samples else None,
        "rss_bytes_per_trial": round(slope) if slope is not None else None,
        "rss_samples": samples,
        "iteration_trials_last": iters[-1] if iters else None,
    }
    (out / "soak.json").write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "rss_samples"}, indent=1))
    ok = (status == 0 and result["ids_equal"] and result["sent"] == result["received"] == result["recorded"]
          == result["recorded_unique"] == result["learned_from"])
    print("ALL EQUAL" if ok else "MISMATCH")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
