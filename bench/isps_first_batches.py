"""Where the no-worse guard can apply: the best first batches of the pool policies against its threshold.

``isps``'s guard (``guard``, docs/learners.md) applies only while the mean of the first policy's
trials lies above R_worst + ``guard_above`` (U_max - R_worst).  Before the guard's first re-run
that mean is the first batch's, which is deterministic given (pool policy, seed) (simulator seed
:func:`isps_ros.experiment.sim_seed_of`), so a testbed none of whose first batches reaches the
threshold cannot have a run the guard changes.  Prints, per testbed, the threshold and the three
best first batches over the pool policies and the seeds asked for (docs/results.md, session 20).

    python bench/isps_first_batches.py --testbed cartpole mountain_car --seed 0 1 2 3 4 5 6 7 8 9
"""
from __future__ import annotations

import argparse

from isps_ros.experiment import run_metadata
from isps_ros.learners import make_config
from isps_ros.runner import run_in_process
from isps_ros.testbeds import make, return_upper_bound, step_reward_lower_bound


def first_batches(testbed: str, seeds: list[int], policies: range) -> list[tuple[float, int, int]]:
    """(first batch's mean return, pool policy, seed) of every run asked for, best last."""
    config = make_config("isps", trials_per_iteration=10)
    out = []
    for seed in seeds:
        for p in policies:
            meta = run_metadata(testbed, "isps", p, seed, 1, 10, {}, None, None)
            reps = run_in_process(testbed, "isps", iterations=1, trials_per_iteration=10, seed=seed,
                                  sim_seed=meta["sim_seed"], config=config, per_trial=False, initial_policy=p,
                                  theta0=meta["theta0"])
            out.append((float(reps[0].mean_return), p, seed))
    return sorted(out)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--testbed", nargs="+", default=["cartpole", "mountain_car"])
    ap.add_argument("--seed", type=int, nargs="+", default=list(range(10)))
    a = ap.parse_args(argv)
    for tb in a.testbed:
        batches = first_batches(tb, a.seed, range(10))
        worst, upper = step_reward_lower_bound(tb) * make(tb).horizon, return_upper_bound(tb)  # gamma 1
        threshold = worst + make_config("isps").guard_above * (upper - worst)
        best = ", ".join(f"{m:.1f} (policy {p} seed {s})" for m, p, s in batches[-3:])
        print(f"{tb}: guard threshold {threshold:.1f}; best first batches {best}; "
              f"{sum(m > threshold for m, _, _ in batches)} of {len(batches)} above it")


if __name__ == "__main__":
    main()
