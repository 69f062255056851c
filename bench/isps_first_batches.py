"""Where the no-worse guard can apply: the best first batches of the pool policies against its threshold.

``isps``'s guard (``guard``, docs/learners.md) applies only while the mean of the first policy's
trials lies above R_worst + ``guard_above`` (U_max - R_worst), and its confirmation
(``guard_confirm``) re-runs the first policy only where the first batch's mean plus ``tr_z``
standard errors reaches that threshold.  Both are decided by the first batch, which is deterministic
given (pool policy, seed) (simulator seed :func:`isps_ros.experiment.sim_seed_of`), so a testbed none
of whose first batches reaches the threshold, even by its upper bound, cannot have a run the guard
changes.  Prints, per testbed, the threshold, the three best first batches and the three best upper
bounds over the pool policies and the seeds asked for (docs/results.md, sessions 20 and 21).

    python bench/isps_first_batches.py --testbed cartpole mountain_car --seed 0 1 2 3 4 5 6 7 8 9
"""
from __future__ import annotations

import argparse

import numpy as np

from isps_ros.experiment import run_metadata
from isps_ros.learners import make_config
from isps_ros.runner import run_in_process
from isps_ros.testbeds import make, return_upper_bound, step_reward_lower_bound


def first_batches(testbed: str, seeds: list[int], policies: range) -> list[tuple[float, float, int, int]]:
    """(first batch's mean return, its standard error, pool policy, seed) of every run asked for, best last."""
    config = make_config("isps", trials_per_iteration=10)
    out = []
    for seed in seeds:
        for p in policies:
            meta = run_metadata(testbed, "isps", p, seed, 1, 10, {}, None, None)
            reps = run_in_process(testbed, "isps", iterations=1, trials_per_iteration=10, seed=seed,
                                  sim_seed=meta["sim_seed"], config=config, per_trial=False, initial_policy=p,
                                  theta0=meta["theta0"])
            R = np.array([t.discounted_return() for t in reps[0].trials])
            out.append((float(R.mean()), float(R.std(ddof=1) / np.sqrt(R.size)), p, seed))
    return sorted(out)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--testbed", nargs="+", default=["cartpole", "mountain_car"])
    ap.add_argument("--seed", type=int, nargs="+", default=list(range(10)))
    a = ap.parse_args(argv)
    for tb in a.testbed:
        batches = first_batches(tb, a.seed, range(10))
        worst, upper = step_reward_lower_bound(tb) * make(tb).horizon, return_upper_bound(tb)  # gamma 1
        cfg = make_config("isps")
        threshold = worst + cfg.guard_above * (upper - worst)
        best = ", ".join(f"{m:.1f} (policy {p} seed {s})" for m, _, p, s in batches[-3:])
        bounds = sorted((m + cfg.tr_z * se, p, s) for m, se, p, s in batches)
        best_bounds = ", ".join(f"{b:.1f} (policy {p} seed {s})" for b, p, s in bounds[-3:])
        print(f"{tb}: guard threshold {threshold:.1f}; best first batches {best}; "
              f"{sum(m > threshold for m, *_ in batches)} of {len(batches)} above it; best mean + {cfg.tr_z:g} s.e. "
              f"{best_bounds}; {sum(b > threshold for b, *_ in bounds)} of {len(bounds)} above it (guard_confirm)")


if __name__ == "__main__":
    main()
