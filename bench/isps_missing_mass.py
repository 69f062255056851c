r"""Where an ``isps`` run's final policy is optimistic: which trials its importance weights keep (docs/results.md).

Re-runs grid runs in process (the grid's simulator seed, one BLAS thread: the grid's run
byte for byte) and, at each run's final policy theta_f (what :meth:`recommend` hands over)
on the run's whole memory, prints

* the policy's fresh mean return (LQR: closed form; else ``--fresh`` trials, generator ``[20261221, policy, seed]``
  as in ``bench/isps_handover.py``) against the estimate that chose it: U_hat (``isps``'s
  per-decision estimate with its baseline) and its standard error;
* the *low* trials (return below the memory's mean) against the others: their share of
  the trials, their share of the self-normalised weight at theta_f, and, within each past
  policy that ran both kinds, the mean log weight of its low trials minus that of its other
  trials (median over those policies, nats);
* the mean raw importance weight at theta_f (expectation 1 under the mixture; below 1, part
  of theta_f's trajectories lie where the memory has none);
* held out: the memory's trials split in two (alternate trials of each policy); the final
  policy searched on each half, and its U_hat on the *other* half: if the optimism came
  from selecting theta_f on the trials' own noise, the held-out estimate would not share it.

    OPENBLAS_NUM_THREADS=1 python bench/isps_missing_mass.py --testbed acrobot --run 2 5 --run 8 7
    OPENBLAS_NUM_THREADS=1 python bench/isps_missing_mass.py --testbed cartpole --run 6 1 \
        --overrides '{"gp_escape": false}'
"""
from __future__ import annotations

import argparse
import json

import numpy as np
from scipy.special import logsumexp

from isps_ros.experiment import run_metadata
from isps_ros.learners import make_config
from isps_ros.runner import run_in_process
from isps_ros.testbeds import make
from isps_ros.trial import TrialMemory
from isps_handover import final_returns


def fresh_mean(testbed: str, theta: np.ndarray, n: int, run: tuple[int, int]) -> float:
    """The policy's mean return on ``n`` fresh trials (LQR: its closed form)."""
    if testbed == "lqr":
        from isps_ros.testbeds.lqr import lqr_expected_return

        return float(lqr_expected_return(theta))
    return float(final_returns(testbed, theta, n, run).mean())


def rerun(testbed: str, policy: int, seed: int, iterations: int = 50, overrides: dict | None = None):
    """The grid's ``isps`` run (``iterations`` x 10 trials; ``overrides`` of its config): its memory, final
    policy (n,) and learner."""
    overrides = overrides or {}
    meta = run_metadata(testbed, "isps", policy, seed, iterations, 10, overrides, None, None)
    sessions: list = []
    config = make_config("isps", trials_per_iteration=10, **overrides)
    reports = run_in_process(testbed, "isps", iterations=iterations, trials_per_iteration=10, seed=seed,
                             sim_seed=meta["sim_seed"], config=config, per_trial=False, initial_policy=policy,
                             theta0=meta["theta0"], session_out=sessions)
    return sessions[0].memory, np.asarray(reports[-1].next_theta, float), sessions[0].learner


def half(memory: TrialMemory, k: int) -> TrialMemory:
    """Every other trial of each policy (k = 0: its 1st, 3rd, ...; k = 1: its 2nd, 4th, ...)."""
    out = TrialMemory(memory.testbed, memory.policy_thetas.shape[1])
    seen: dict[str, int] = {}
    for t in memory.trials:
        c = seen.get(t.policy_id, 0)
        seen[t.policy_id] = c + 1
        if c % 2 == k:
            out.add(t)
    return out


def weight_split(learner, memory: TrialMemory, theta: np.ndarray) -> dict:
    """The low trials' shares and log-weight gap at ``theta`` (n,), and the mean raw weight (module docstring)."""
    est = learner.search.estimator(memory)
    log_w = est.log_weights(theta)
    R = memory.returns(learner.config.gamma)
    idx = memory.arrays().policy_index
    low = R < np.mean(R)
    share = float(np.exp(logsumexp(log_w[low]) - logsumexp(log_w))) if low.any() else 0.0
    gaps = [log_w[(idx == j) & low].mean() - log_w[(idx == j) & ~low].mean()
            for j in np.unique(idx) if low[idx == j].any() and (~low[idx == j]).any()]
    e = est.evaluate(theta)
    return {"u_hat": float(e.u_hat[0]), "se": float(e.se[0]), "ess": float(e.ess[0]),
            "low_trials": float(low.mean()), "low_weight": share,
            "gap": float(np.median(gaps)) if gaps else float("nan"), "policies": len(gaps),
            "mean_w": float(np.exp(logsumexp(log_w) - np.log(log_w.size)))}


def held_out(learner, memory: TrialMemory) -> list[tuple[np.ndarray, float]]:
    """For k = 0, 1: the final policy searched on half k, and its U_hat on the other half."""
    out = []
    for k in (0, 1):
        fit, other = half(memory, k), half(memory, 1 - k)
        learner._prepare_search(fit)
        theta = learner.search.search(fit).theta
        learner._prepare_search(other)
        out.append((theta, float(learner.search.estimator(other).evaluate(theta).u_hat[0])))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--testbed", default="acrobot")
    ap.add_argument("--run", nargs=2, type=int, action="append", metavar=("POLICY", "SEED"), required=True)
    ap.add_argument("--fresh", type=int, default=300)
    ap.add_argument("--overrides", default="{}", help="JSON object of isps config overrides")
    args = ap.parse_args(argv)
    overrides = json.loads(args.overrides)
    print("| run | fresh mean | U_hat (se, ESS) | low trials: share of trials / of weight | log w gap, low - other "
          "(median over policies) | mean raw w | held out: fresh mean / U_hat on the other half |")
    print("|---|---|---|---|---|---|---|")
    for policy, seed in args.run:
        memory, theta, learner = rerun(args.testbed, policy, seed, overrides=overrides)
        s = weight_split(learner, memory, theta)
        truth = fresh_mean(args.testbed, theta, args.fresh, (policy, seed))
        ho = "; ".join(f"{fresh_mean(args.testbed, t, args.fresh, (policy, seed)):.4g} / {u:.4g}"
                       for t, u in held_out(learner, memory))
        print(f"| p{policy} s{seed} | {truth:.4g} | {s['u_hat']:.4g} ({s['se']:.3g}, {s['ess']:.1f}) | "
              f"{s['low_trials']:.2f} / {s['low_weight']:.3g} | {s['gap']:.4g} ({s['policies']}) | "
              f"{s['mean_w']:.3g} | {ho} |", flush=True)


if __name__ == "__main__":
    main()
