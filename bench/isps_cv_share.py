"""What the state-value control variate does to the estimate along a run (docs/algorithm.md, session 24).

Runs the Section-7 protocol in process for ``isps`` without the option (the run the default
would make; simulator seed as in the grid) and, on its memory after iterations 10, 20, ...,
prints the control variate's regression coefficient beta and the share of the variance of the
estimate at the policy run last that it removes (``ReturnEstimator.state_baseline_beta`` and
``state_baseline_share``), and the ratio of the per-decision standard error there with the
option to that without it.

    python bench/isps_cv_share.py --testbed cartpole --policy 5 --seed 0
    python bench/isps_cv_share.py --testbed lqr cartpole mountain_car acrobot --policy 2 5
"""
from __future__ import annotations

import argparse
import dataclasses

from isps_ros.estimators import ReturnEstimator
from isps_ros.experiment import run_metadata
from isps_ros.learners import make_config
from isps_ros.runner import run_in_process
from isps_ros.testbeds import make
from isps_ros.trial import TrialMemory


def cv_share(testbed: str, policy: int, seed: int, iterations: list[int]) -> list[tuple[int, float, float, float]]:
    """(iteration, beta, share, se with the option / se without) at the policy run last, per iteration."""
    overrides = {"state_baseline": False}
    meta = run_metadata(testbed, "isps", policy, seed, max(iterations), 10, overrides, None, None)
    config = make_config("isps", trials_per_iteration=10, **overrides)
    reports = run_in_process(testbed, "isps", iterations=max(iterations), trials_per_iteration=10, seed=seed,
                             sim_seed=meta["sim_seed"], config=config, per_trial=False, initial_policy=policy,
                             theta0=meta["theta0"])
    tb = make(testbed)
    rows = []
    for it in iterations:
        memory = TrialMemory(testbed, tb.policy.n_params)
        for rep in reports[:it]:
            memory.extend(rep.trials)
        theta = memory.policy_thetas[-1]
        est = {sb: ReturnEstimator(tb.policy, memory, dataclasses.replace(config.estimator_config(), state_baseline=sb),
                                   se_form="per_decision") for sb in (False, True)}
        se = {sb: float(e.evaluate(theta, baseline=False).se[0]) for sb, e in est.items()}
        rows.append((it, est[True].state_baseline_beta, est[True].state_baseline_share, se[True] / se[False]))
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--testbed", nargs="+", default=["lqr"])
    ap.add_argument("--policy", type=int, nargs="+", default=[0], help="pool indices of the initial policies")
    ap.add_argument("--seed", type=int, nargs="+", default=[0], help="learner seeds")
    ap.add_argument("--iterations", type=int, nargs="+", default=[10, 20, 30, 40, 50])
    a = ap.parse_args(argv)
    print("testbed policy seed | iteration: beta share se_ratio ...")
    for tb in a.testbed:
        for p in a.policy:
            for s in a.seed:
                cells = [f"it{it}: {b:.2f} {sh:.2f} {r:.2f}" for it, b, sh, r in cv_share(tb, p, s, a.iterations)]
                print(f"{tb} {p} {s} | " + " | ".join(cells), flush=True)


if __name__ == "__main__":
    main()
