"""The main job (``scripts/demo``): a short cartpole run over ROS 2, its bag and learning curve.

Starts a cartpole simulator and the learner as two processes with localhost
discovery on the user's ROS_DOMAIN_ID (a private one when it is not set), shows the learner's per-iteration lines,
waits for it to finish (exit 0), stops the simulator, and writes into
``runs/demo-<timestamp>/``:

* ``run.mcap`` -- every policy, trial and progress message (ROS 2 MCAP),
* ``run.final.json`` -- the final policy (theta, names, U_hat, ESS, seed),
* ``learning_curve.png`` -- mean return per iteration (from the bag's trials) and
  the learner's U_hat of each next policy (from the bag's progress messages).

This module never imports rclpy.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from isps_ros import launch


def plot_learning_curve(bag_path, png_path, title: str = "") -> Path:
    """Mean return per iteration from a bag's progress messages (and every trial's return), with the
    return the learner predicted for each iteration's policy (its calibration)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from isps_ros import bag as bagmod

    c = bagmod.read_bag(bag_path)
    prog = [p for p in c.progress if "mean_return" in p]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    policy_iter = {p.policy_id: p.iteration for p in c.policies}
    xs = [policy_iter.get(t.policy_id, np.nan) for t in c.trials]
    ax.scatter(xs, [t.discounted_return() for t in c.trials], s=8, alpha=0.35, color="tab:gray",
               label="trial return")
    it = [p["iteration"] for p in prog]
    ax.plot(it, [p["mean_return"] for p in prog], "o-", color="tab:blue", label="mean return of the iteration")
    u = [(p["iteration"], p["predicted_return"]) for p in prog
         if isinstance(p.get("predicted_return"), float) and np.isfinite(p["predicted_return"])]
    if u:
        ax.plot(*zip(*u), "s--", color="tab:orange", alpha=0.8,
                label="predicted for the iteration's policy when it was chosen")
    ax.set_xlabel("iteration")
    ax.set_ylabel("return")
    ax.set_title(title or f"{c.testbed}: {len(c.trials)} trials")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
    plt.close(fig)
    return Path(png_path)


def demo_domain(environ, pid: int) -> tuple[int, str]:
    """The demo's ROS_DOMAIN_ID and where it came from.

    ``ISPS_DEMO_DOMAIN_ID`` (the tests), else the user's ``ROS_DOMAIN_ID`` (so that
    ``ros2 topic echo /isps/progress`` in another shell sees the run), else a private
    one from the process id (1..100), so that two demos do not talk to each other.
    """
    for key, whose in (("ISPS_DEMO_DOMAIN_ID", "ISPS_DEMO_DOMAIN_ID"), ("ROS_DOMAIN_ID", "yours")):
        text = environ.get(key, "").strip()
        if text:
            return int(text), whose
    return 1 + pid % 100, "private: ROS_DOMAIN_ID is not set"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="scripts/demo", description=__doc__.splitlines()[0])
    ap.add_argument("--testbed", default="cartpole")
    ap.add_argument("--algorithm", default="isps", help="registered learner (default isps; ours is the paper's method)")
    ap.add_argument("--iterations", type=int, default=20)
    ap.add_argument("--initial-policy", type=int, default=1,
                    help="index into the testbed's initial-policy pool (default 1: cartpole pool "
                         "policy 0 fails within ~17 steps and needs far longer than a demo)")
    ap.add_argument("--trials", type=int, default=10, help="trials per iteration")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="output directory (default runs/demo-<timestamp>)")
    ap.add_argument("--timeout", type=float, default=300.0, help="give up after this many seconds")
    a = ap.parse_args(argv)
    out = Path(a.out or Path("runs") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    bag = out / "run.mcap"
    domain, whose = demo_domain(os.environ, os.getpid())
    env = launch.ros_env(domain)
    print(f"demo: {a.testbed}, {a.iterations} iterations x {a.trials} trials, learner '{a.algorithm}' seed {a.seed}, "
          f"initial policy {a.initial_policy} of the pool; "
          f"ROS_DOMAIN_ID {domain} ({whose}); output {out}", flush=True)
    t0 = time.monotonic()
    with open(out / "sim.log", "w") as sim_log:
        sim = launch.start(f"{a.testbed}_sim", {"seed": a.seed + 1}, env=env, stdout=sim_log, stderr=sim_log)
        learner = None
        try:
            learner = launch.start("learner", {
                "testbed": a.testbed, "algorithm": a.algorithm, "iterations": a.iterations,
                "trials_per_iteration": a.trials,
                "seed": a.seed, "bag": str(bag), "final_json": str(out / "run.final.json"),
                "initial_policy": a.initial_policy}, env=env)
            status = learner.wait(timeout=a.timeout)
        except KeyboardInterrupt:
            status = 130
        except Exception:
            status = 1
            raise
        finally:
            if learner is not None and learner.poll() is None:
                launch.stop(learner)
                status = status if learner.returncode == 0 else 1
            launch.stop(sim)
    elapsed = time.monotonic() - t0
    if status != 0 or not bag.exists():
        print(f"demo: the learner exited with status {status}; see the log above and {out / 'sim.log'}", flush=True)
        return status or 1
    png = plot_learning_curve(bag, out / "learning_curve.png",
                              f"{a.testbed} / {a.algorithm}: {a.iterations} iterations x {a.trials} trials over ROS 2")
    import json

    final = json.loads((out / "run.final.json").read_text())
    theta = " ".join(f"{n}={v:.4g}" for n, v in zip(final["param_names"], final["theta"]))
    print(f"demo: done in {elapsed:.1f} s; {final['trials']} trials; final policy {theta}", flush=True)
    print(f"demo: bag            {bag}", flush=True)
    print(f"demo: final policy   {out / 'run.final.json'}", flush=True)
    print(f"demo: learning curve {png}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
