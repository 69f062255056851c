"""Design sweeps of the product's learner ``isps`` (docs/results.md, "The product's learner").

Runs the Section-7 protocol (in process, M = 10, learner seed ``--seed``, default 0) for each variant -- an
algorithm name and a JSON object of config overrides -- on a few pool policies per
testbed, and prints one line per testbed: the mean over the policies of the initial
batch, of iterations 6-10 (trials 51-100), of iterations 16-20 (trials 151-200) and of the
last 5 iterations (LQR: the closed-form
return of the policies run), the mean optimism (predicted - realised), and from how many
policies the last 5 iterations ended below the initial batch.

    python bench/investigate_isps.py --policies '{"lqr":[0,1,2,3,4],"cartpole":[0,1,2,3,4],"acrobot":[0,2]}' \\
        --iterations 50 --variant isps '{}' --variant isps '{"gp_region": 0.4}' --variant ours '{}'

Two worker processes; about 1-4 minutes per variant on this machine (acrobot dominates).
"""
from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from isps_ros.experiment import run_experiment


def one(args: tuple) -> tuple:
    testbed, algorithm, policy, iterations, overrides, seed = args
    rows, _ = run_experiment(testbed, algorithm, policy, seed, iterations, 10, overrides)
    key = "true_return" if testbed == "lqr" else "mean_return"
    v = np.array([r[key] for r in rows])
    gap = [r["predicted"] - r["mean_return"] for r in rows if np.isfinite(r.get("predicted", np.nan))]
    return testbed, v[0], v[5:10].mean(), v[15:20].mean(), v[-5:].mean(), (np.mean(gap) if gap else np.nan)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", default='{"lqr":[0,1,2,3,4],"cartpole":[0,1,2,3,4],"acrobot":[0,2]}',
                    help="JSON: testbed -> pool indices")
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0, help="learner seed (simulator seed: isps_ros.experiment.sim_seed_of)")
    ap.add_argument("--variant", nargs=2, action="append", metavar=("ALGORITHM", "OVERRIDES"),
                    help="an algorithm and a JSON object of config overrides (repeat)")
    a = ap.parse_args(argv)
    policies = json.loads(a.policies)
    for algorithm, ov in a.variant or [["isps", "{}"]]:
        overrides = json.loads(ov)
        tasks = [(tb, algorithm, p, a.iterations, overrides, a.seed) for tb, ps in policies.items() for p in ps]
        t0 = time.perf_counter()
        with ProcessPoolExecutor(2) as ex:
            res = list(ex.map(one, tasks))
        print(f"== {algorithm} {json.dumps(overrides)} ({time.perf_counter() - t0:.0f} s)")
        for tb in policies:
            v = np.array([r[1:] for r in res if r[0] == tb])
            worse = int(np.sum(v[:, 3] < v[:, 0]))
            print(f"  {tb}: initial {v[:, 0].mean():.4g}  trials 51-100 {v[:, 1].mean():.4g}  "
                  f"trials 151-200 {v[:, 2].mean():.4g}  last 5 {v[:, 3].mean():.4g}  optimism {np.nanmean(v[:, 4]):.3g}  "
                  f"ended below the start {worse}/{len(v)}  per policy {np.round(v[:, 3], 3).tolist()}", flush=True)


if __name__ == "__main__":
    main()
