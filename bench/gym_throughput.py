"""Trials per second on a MuJoCo task, in process and over ROS, and the share of the simulator's step.

    python bench/gym_throughput.py --env-id InvertedPendulum-v5 --iterations 10 --trials 10

Three measurements of the same run (learner ``ours``, learner seed 0, simulator seed 1,
starting from ``--initial-theta``: by default a policy that balances InvertedPendulum-v5 for
all 1000 steps, CMA-ES's iteration-29 policy from pool policy 1 in bench/gym_learning.py, so
that the episodes are long and the MuJoCo step has its largest share; the same trials in
every case, since the simulator's random numbers do not depend on the transport):

1. ``env.step`` alone: microseconds per MuJoCo step (a timer around ``env.step``);
2. in process (:func:`isps_ros.runner.run_in_process`, one episode per call as a node does):
   trials/s, and the shares of the wall time spent in ``env.step``, in the rest of the
   simulator (policy draws, flattening, bookkeeping) and in the learner;
3. over ROS: ``gym_sim`` and the learner as two processes (localhost discovery, a private
   ROS_DOMAIN_ID unless ROS_DOMAIN_ID is set): trials/s from the first to the last trial in
   the learner's bag.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


#: K_a0_o0..K_a0_o3, b_a0, sigma_a0: balances InvertedPendulum-v5 for 1000 steps
BALANCING_THETA = [0.992, 6.813, 3.227, 3.12, 0.147, 0.244]


def in_process(env_id: str, iterations: int, trials: int, horizon: int, theta0) -> dict:
    from isps_ros.runner import run_in_process
    from isps_ros.testbeds.gym import GymTestbed

    step_time = [0.0, 0]
    original = GymTestbed.rollout

    def timed_rollout(self, theta, n, rng):  # time env.step inside the rollout
        env_step = self.env.step

        def step(a):
            t = time.perf_counter()
            out = env_step(a)
            step_time[0] += time.perf_counter() - t
            step_time[1] += 1
            return out

        self.env.step = step
        try:
            return original(self, theta, n, rng)
        finally:
            self.env.step = env_step

    sim_time = [0.0]

    def counted_rollout(self, theta, n, rng):
        t = time.perf_counter()
        try:
            return timed_rollout(self, theta, n, rng)
        finally:
            sim_time[0] += time.perf_counter() - t

    GymTestbed.rollout = counted_rollout
    try:
        t0 = time.perf_counter()
        reports = run_in_process(f"gym:{env_id}", "ours", theta0=theta0, iterations=iterations,
                                 trials_per_iteration=trials, seed=0, sim_seed=1, sim_name="gym_sim",
                                 testbed_options={"gym_horizon": horizon})
        wall = time.perf_counter() - t0
    finally:
        GymTestbed.rollout = original
    n = sum(len(r.trials) for r in reports)
    return {"trials": n, "steps": step_time[1], "wall_s": wall, "trials_per_s": n / wall,
            "env_step_us": 1e6 * step_time[0] / max(1, step_time[1]),
            "share_env_step": step_time[0] / wall, "share_sim_rest": (sim_time[0] - step_time[0]) / wall,
            "share_learner": (wall - sim_time[0]) / wall, "final_mean_return": reports[-1].mean_return}


def over_ros(env_id: str, iterations: int, trials: int, horizon: int, theta0) -> dict:
    from isps_ros import bag as bagmod
    from isps_ros import launch, wire

    domain = int(os.environ.get("ROS_DOMAIN_ID") or 100 + os.getpid() % 100)
    env = launch.ros_env(domain)
    with tempfile.TemporaryDirectory() as d:
        bag = Path(d) / "run.mcap"
        sim = launch.start("gym_sim", {"env_id": env_id, "seed": 1, "gym_horizon": horizon}, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            t0 = time.perf_counter()
            learner = launch.start("learner", {"testbed": f"gym:{env_id}", "iterations": iterations,
                                               "trials_per_iteration": trials, "seed": 0, "bag": str(bag),
                                               "gym_horizon": horizon, "drain_timeout": 0.2,
                                               "initial_theta": [float(v) for v in theta0]},
                                   env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
            status = learner.wait(timeout=600)
            wall = time.perf_counter() - t0
        finally:
            launch.stop(sim)
        if status != 0:
            raise RuntimeError(f"learner exited with {status}")
        ns = [m.log_time_ns for m in bagmod.scan_mcap(bag).messages if m.topic == wire.TRIAL_TOPIC]
        c = bagmod.read_bag(bag)
    span = (ns[-1] - ns[0]) / 1e9
    return {"trials": len(ns), "steps": int(sum(t.length for t in c.trials)), "process_wall_s": wall,
            "first_to_last_trial_s": span, "trials_per_s": (len(ns) - 1) / span}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env-id", default="InvertedPendulum-v5")
    ap.add_argument("--iterations", type=int, default=10)
    ap.add_argument("--trials", type=int, default=10, help="trials per iteration")
    ap.add_argument("--horizon", type=int, default=1000, help="gym_horizon")
    ap.add_argument("--initial-theta", type=float, nargs="+", default=BALANCING_THETA)
    a = ap.parse_args(argv)
    ip = in_process(a.env_id, a.iterations, a.trials, a.horizon, a.initial_theta)
    print(f"in process: {ip['trials']} trials, {ip['steps']} MuJoCo steps ({ip['steps'] / ip['trials']:.1f} per trial) "
          f"in {ip['wall_s']:.2f} s = {ip['trials_per_s']:.0f} trials/s; env.step {ip['env_step_us']:.1f} us/step; "
          f"wall-time shares: env.step {100 * ip['share_env_step']:.0f} %, rest of the simulator "
          f"{100 * ip['share_sim_rest']:.0f} %, learner {100 * ip['share_learner']:.0f} %; "
          f"last iteration's mean return {ip['final_mean_return']:.4g}")
    ros = over_ros(a.env_id, a.iterations, a.trials, a.horizon, a.initial_theta)
    print(f"over ROS:   {ros['trials']} trials, {ros['steps']} steps; first to last trial {ros['first_to_last_trial_s']:.2f} s "
          f"= {ros['trials_per_s']:.0f} trials/s (processes {ros['process_wall_s']:.1f} s incl. start-up); "
          f"ratio in process / ROS {ip['trials_per_s'] / ros['trials_per_s']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
