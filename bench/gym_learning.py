"""Learning on Gymnasium testbeds: mean return after 10 x 10 and 30 x 10 trials from 5 initial policies.

    python bench/gym_learning.py --algorithm ours cmaes \\
        --testbed gym:InvertedPendulum-v5 gym:Pendulum-v1 --iterations 30 --initial-policies 5

Every (testbed, algorithm, initial policy) is one in-process run of ``isps experiment``
(:func:`isps_ros.experiment.run_grid`: the same pool policy and simulator seed for every
algorithm, 2 workers, resumable in ``--out``).  The table gives, per algorithm, the mean
over the initial policies (+- standard error) of the iteration's mean return at the initial
policy, after ``--report`` trials (default 100 and 300: the 10th and 30th iteration of
M = 10), and the wall time per run.  Any registered algorithm name works (``isps`` once it
exists); an unknown name is an error before anything runs.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np


def table(out: Path, testbeds, algorithms, policies, report) -> str:
    from isps_ros import experiment as ex

    lines = []
    for tb in testbeds:
        lines.append(f"#### {tb} (mean return +- s.e. over {len(policies)} initial policies)\n")
        lines.append("| algorithm | initial (10 trials) | " + " | ".join(f"{n} trials" for n in report)
                     + " | wall time per run |")
        lines.append("|" + "---|" * (3 + len(report)))
        for alg in algorithms:
            runs = []
            for k in policies:
                path = out / f"{ex.run_name(tb, alg, k, 0)}.csv"
                rows, _ = ex.read_run(path)
                wall = json.loads(path.with_suffix(".json").read_text())["wall_time_s"]
                runs.append((rows, wall))

            def cell(n):
                vals = [next((r["mean_return"] for r in rows if r["trials"] == n), math.nan) for rows, _ in runs]
                v = np.array(vals)
                se = v.std(ddof=1) / math.sqrt(len(v)) if len(v) > 1 else math.nan
                return f"{v.mean():.4g} +- {se:.2g}"

            first = cell(runs[0][0][0]["trials"])
            wall = np.mean([w for _, w in runs])
            lines.append(f"| {alg} | {first} | " + " | ".join(cell(n) for n in report) + f" | {wall:.1f} s |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algorithm", nargs="+", default=["ours", "cmaes"])
    ap.add_argument("--testbed", nargs="+", default=["gym:InvertedPendulum-v5", "gym:Pendulum-v1"])
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--trials-per-iteration", type=int, default=10)
    ap.add_argument("--initial-policies", type=int, default=5, help="pool policies 0..K-1")
    ap.add_argument("--report", type=int, nargs="+", default=[100, 300], help="trial counts of the table")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="runs/gym_bench")
    a = ap.parse_args(argv)
    from isps_ros import experiment as ex
    from isps_ros.learners import ALGORITHMS

    bad = [x for x in a.algorithm if x not in ALGORITHMS]
    if bad:
        print(f"gym_learning: error: unknown algorithm(s) {bad}; registered: {', '.join(ALGORITHMS)}", file=sys.stderr)
        return 2
    policies = list(range(a.initial_policies))
    cfg = ex.ExperimentConfig(testbeds=a.testbed, algorithms=a.algorithm, initial_policies=policies,
                              iterations=a.iterations, trials_per_iteration=a.trials_per_iteration,
                              workers=a.workers, out=a.out)
    t0 = time.perf_counter()
    ex.run_grid(cfg)
    text = table(Path(a.out), a.testbed, a.algorithm, policies, a.report)
    print(text)
    print(f"gym_learning: {len(ex.grid_tasks(cfg))} runs, wall time {time.perf_counter() - t0:.1f} s "
          f"({a.workers} workers; runs already complete in {a.out} are not re-run)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
