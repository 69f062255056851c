"""Per-iteration trace of one ``isps`` run: what each proposal decided and why (docs/results.md).

Runs the Section-7 protocol in process (M = 10; simulator seed
:func:`isps_ros.experiment.sim_seed_of`, as in the grid, so a traced run is the grid's run)
and prints one line per iteration: the return of the policy run (LQR: closed form), its
batch's standard error, and the diagnostics of the proposal that chose it -- whether it
was a GP step, the GP's expected improvement (return units), the start's standard error
of U_hat, the local lower bound's gain, whether the run had improved on its first
policy, the count of harmful GP steps, the side of the GP step's region (a fraction of its
box) and the trust region's radius; then the prediction (``predicted``: U_hat for a local step, the GP's
mean for a GP step) and the ESS at the policy run, and the no-worse guard's state (``guard_fallback``: the
proposal re-ran the first policy; ``guard_strikes``; NaN where the guard is off) and whether the run only
refined (``gp_refine``: no GP step was considered), and whether the GP step searched the whole box
(``gp_escape``; NaN where no GP step was considered).  With ``--estimates`` each line also
re-evaluates that policy on the memory before its batch: the plain trajectory estimate
(weighted IS, no baseline: ``wis``) and the mean importance weight (``mean_w``, whose
expectation is 1; below 1, part of the policy's trajectories lie where the memory has none).

    python bench/isps_trace.py --testbed lqr --policy 9 --seed 0
    python bench/isps_trace.py --testbed lqr --policy 0 --overrides '{"explore_ei": 0}'
    python bench/isps_trace.py --testbed acrobot --policy 4 --seed 0 --estimates
"""
from __future__ import annotations

import argparse
import json
import math

import numpy as np
from scipy.special import logsumexp

from isps_ros.estimators import EstimatorConfig, ReturnEstimator
from isps_ros.experiment import run_metadata
from isps_ros.learners import make_config
from isps_ros.runner import run_in_process
from isps_ros.testbeds import make
from isps_ros.trial import TrialMemory

COLUMNS = ("global_step", "gp_ei", "start_se", "lcb_gain", "improved", "gp_harm", "gp_region", "tr_radius",
           "predicted", "ess", "guard_fallback", "guard_strikes", "gp_refine", "gp_escape")


def trace(testbed: str, policy: int, seed: int, iterations: int, overrides: dict,
          estimates: bool = False) -> list[tuple]:
    """(iteration, return, return s.e., diagnostics of the proposal that chose it... [, wis, mean_w]) per iteration."""
    meta = run_metadata(testbed, "isps", policy, seed, iterations, 10, overrides, None, None)
    config = make_config("isps", trials_per_iteration=10, **overrides)
    reports = run_in_process(testbed, "isps", iterations=iterations, trials_per_iteration=10, seed=seed,
                             sim_seed=meta["sim_seed"], config=config, per_trial=False, initial_policy=policy,
                             theta0=meta["theta0"])
    rows, chose, before = [], {}, []
    pol = make(testbed).policy
    for rep in reports:
        if testbed == "lqr":
            from isps_ros.testbeds.lqr import lqr_expected_return

            value = float(np.mean([lqr_expected_return(np.asarray(t)) for t in rep.thetas]))
        else:
            value = float(rep.mean_return)
        R = np.array([t.discounted_return() for t in rep.trials])
        se = float(np.std(R, ddof=1) / math.sqrt(R.size)) if R.size > 1 else math.nan
        row = (rep.iteration, value, se) + tuple(float(chose.get(c, math.nan)) for c in COLUMNS)
        if estimates:
            row += replay_estimates(pol, testbed, before, np.asarray(rep.thetas[0], float))
        rows.append(row)
        chose = rep.next_diagnostics
        before.extend(rep.trials)
    return rows


def replay_estimates(policy, testbed: str, trials: list, theta: np.ndarray) -> tuple[float, float]:
    """(plain trajectory WIS, mean importance weight) at ``theta`` (n,) from ``trials``; NaNs with no trials."""
    if not trials:
        return math.nan, math.nan
    memory = TrialMemory(testbed, policy.n_params)
    memory.extend(trials)
    est = ReturnEstimator(policy, memory, EstimatorConfig(estimate="trajectory", baseline_depth=0))
    log_w = est.log_weights(theta)
    return float(est.evaluate(theta, baseline=False).u_hat[0]), float(np.exp(logsumexp(log_w) - np.log(log_w.size)))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--testbed", default="lqr")
    ap.add_argument("--policy", type=int, default=0, help="pool index of the initial policy")
    ap.add_argument("--seed", type=int, default=0, help="learner seed")
    ap.add_argument("--iterations", type=int, default=50)
    ap.add_argument("--overrides", default="{}", help="JSON object of isps config overrides")
    ap.add_argument("--estimates", action="store_true", help="also re-evaluate each policy run on the memory before it")
    a = ap.parse_args(argv)
    print("iteration return return_se " + " ".join(COLUMNS) + (" wis mean_w" if a.estimates else ""))
    for row in trace(a.testbed, a.policy, a.seed, a.iterations, json.loads(a.overrides), a.estimates):
        print(" ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in row))


if __name__ == "__main__":
    main()
