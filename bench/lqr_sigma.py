"""How much of LQR's gap to U* is the policy's exploration noise sigma (docs/results.md, session 14).

For each LQR run of a grid directory (the CSVs of ``isps reproduce``), the policies of the
5 iterations ending at 200 and at 500 trials: their median sigma and gain L, their gap to U*
(closed form), and the gap a policy with the same sigma and the best gain would have -- the
part of the gap that sigma alone accounts for.  Then the sigma each target needs, and what
the lower bound sees when a policy narrows by 10% at sigma = 0.010 on its own trials.

``--detect`` measures, by brute force over memories of on-policy trials, whether `isps`'s
estimate can see the gain of a 10% narrowing at all: the spread of U_hat(narrower) -
U_hat(policy) on the same trials (per-decision estimate with its baseline, as `isps` uses),
the change of the per-decision standard error (the lower bound's penalty), and the number of
trials at which the true gain reaches 2 of those spreads.  ``--memories`` re-runs each LQR
run of the directory in process (one BLAS thread, as the grid's workers: the same runs,
checked against their CSVs) and asks the lower bound itself, on the run's own memory after
iterations 20 and 50, whether narrowing the policy of that iteration by 10% pays.

    python bench/lqr_sigma.py --out runs/base14
    python bench/lqr_sigma.py --out runs/base14 --run lqr__isps__p4__s1    # one run, iteration by iteration
    python bench/lqr_sigma.py --detect --seed 0
    python bench/lqr_sigma.py --out runs/base15 --memories
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: the grid's workers run one BLAS thread

import argparse  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import brentq  # noqa: E402

from isps_ros.estimators import ReturnEstimator  # noqa: E402
from isps_ros.experiment import read_run  # noqa: E402
from isps_ros.learners import make_config  # noqa: E402
from isps_ros.runner import run_in_process  # noqa: E402
from isps_ros.testbeds import make  # noqa: E402
from isps_ros.trial import TrialMemory  # noqa: E402
from isps_ros.testbeds.lqr import (HORIZON, lqr_best_gain, lqr_expected_return, lqr_gain, lqr_optimal_policy,
                                   lqr_sigma, lqr_theta)

L_STAR, _, U_STAR = lqr_optimal_policy()


def best_gap(sigma: float) -> float:
    """Gap to U* of the best policy with this sigma (:func:`lqr_best_gain`)."""
    return lqr_best_gain(sigma)[1] / U_STAR - 1.0


def sigma_for_gap(gap: float) -> float:
    """The largest sigma at which the best gain still reaches ``gap``."""
    return float(brentq(lambda s: best_gap(s) - gap, 0.0011, 0.2))


NARROW = 0.9  # the narrowing both measurements ask about: sigma -> 0.9 sigma at the same gain


def narrowing(estimator: ReturnEstimator, theta: np.ndarray) -> tuple[float, float, float, float]:
    """For theta (2,) and the same gain at NARROW sigma: true gain, U_hat gain, se change, lower-bound gain.

    The lower bound is isps's, U_hat - se with lcb_lambda 1 (its default) and the estimator's se_form.
    """
    L, sigma = float(lqr_gain(theta[0])), float(lqr_sigma(theta[1]))
    both = np.stack([theta, lqr_theta(L, NARROW * sigma)])
    e = estimator.evaluate(both)
    true = float(np.diff(lqr_expected_return(both))[0])
    du, dse = float(e.u_hat[1] - e.u_hat[0]), float(e.se[1] - e.se[0])
    return true, du, dse, du - dse


def detect(seed: int, sigmas=(0.017, 0.0096, 0.0077, 0.0055), n_trials=(100, 500), memories: int = 100) -> None:
    """The on-policy brute force of ``--detect`` (module docstring); prints a table."""
    testbed = make("lqr")
    config = make_config("isps").estimator_config()
    rng = np.random.default_rng(seed)
    print(f"{memories} memories of N on-policy trials per row (seed {seed}); isps's estimator ({config.estimate}, "
          f"baseline depth {config.baseline_depth}), per-decision standard error; narrowing to {NARROW} sigma "
          "at the best gain\n")
    print("| sigma | N | true gain | mean U_hat gain | sd of the U_hat gain | true gain / sd | se change "
          "(mean) | lower bound gains (memories) | N for true gain = 2 sd |")
    print("|---|---|---|---|---|---|---|---|---|")
    for sigma in sigmas:
        theta = lqr_theta(lqr_best_gain(sigma)[0], sigma)
        for n in n_trials:
            rows = []
            for _ in range(memories):
                memory = TrialMemory("lqr", 2)
                memory.extend(testbed.rollout(theta, n, rng).to_trials(theta, "lqr", "p0",
                                                                       [f"p0/{i}" for i in range(n)]))
                rows.append(narrowing(ReturnEstimator(testbed.policy, memory, config, se_form="per_decision"),
                                      theta))
            true, du, dse, dlcb = np.array(rows).T
            sd = float(np.std(du, ddof=1))
            print(f"| {sigma} | {n} | {true[0]:.5f} | {du.mean():.5f} | {sd:.5f} | {true[0] / sd:.2f} | "
                  f"{dse.mean():+.5f} | {np.mean(dlcb > 0):.0%} | {n * (2 * sd / true[0]) ** 2:,.0f} |")


def memories(out: Path, algorithm: str, at=(20, 50)) -> None:
    """The runs' own memories of ``--memories`` (module docstring); prints a table."""
    files = sorted(out.glob(f"lqr__{algorithm}__*.csv"))
    if not files:
        raise SystemExit(f"no lqr__{algorithm}__*.csv in {out}")
    testbed = make("lqr")
    found = {k: [] for k in at}
    for f in files:
        rows, meta = read_run(f)
        m = meta["trials_per_iteration"]
        config = make_config(algorithm, trials_per_iteration=m)
        reports = run_in_process("lqr", algorithm, iterations=max(at), trials_per_iteration=m, seed=meta["seed"],
                                 sim_seed=meta["sim_seed"], config=config, per_trial=False,
                                 initial_policy=meta["initial_policy"], theta0=meta["theta0"])
        memory = TrialMemory("lqr", 2)
        for k, rep in enumerate(reports, 1):
            theta = np.asarray(rep.thetas[0], float)
            if not np.allclose(theta, [rows[k - 1]["theta_0"], rows[k - 1]["theta_1"]], rtol=1e-9, atol=0):
                raise SystemExit(f"{f.name}: iteration {k} differs from its CSV (another machine or code?)")
            memory.extend(rep.trials)
            if k in found:
                est = ReturnEstimator(testbed.policy, memory, config.estimator_config(), se_form="per_decision")
                found[k].append((float(lqr_sigma(theta[1])),) + narrowing(est, theta))
    print(f"{len(files)} runs of {out}, re-run in process and matched to their CSVs; at the policy of iteration k, "
          f"on the memory after its batch, narrowing to {NARROW} sigma at the same gain\n")
    print("| iteration | median sigma | true gain (mean) | U_hat gain (mean) | se change (mean) | "
          "lower bound gains (runs) | lower-bound gain (mean) |")
    print("|---|---|---|---|---|---|---|")
    for k in at:
        sig, true, du, dse, dlcb = np.array(found[k]).T
        print(f"| {k} | {np.median(sig):.4f} | {true.mean():.5f} | {du.mean():+.5f} | {dse.mean():+.5f} | "
              f"{int(np.sum(dlcb > 0))} of {dlcb.size} | {dlcb.mean():+.5f} |")


def read(path: Path) -> np.ndarray:
    """The run's policies as (iterations, 2) theta rows."""
    return np.array([[r["theta_0"], r["theta_1"]] for r in read_run(path)[0]])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/reproduce", help="a grid directory")
    ap.add_argument("--algorithm", default="isps")
    ap.add_argument("--run", help="print this run (file name without .csv) iteration by iteration")
    ap.add_argument("--detect", action="store_true", help="the on-policy brute force (module docstring)")
    ap.add_argument("--seed", type=int, default=0, help="generator seed of --detect")
    ap.add_argument("--memories", action="store_true", help="ask the lower bound on the runs' own memories")
    a = ap.parse_args(argv)
    if a.detect:
        return detect(a.seed)
    if a.memories:
        return memories(Path(a.out), a.algorithm)
    if a.run:
        th = read(Path(a.out) / f"{a.run}.csv")
        print("iteration sigma L U gap")
        for i, t in enumerate(th, 1):
            u = float(lqr_expected_return(t))
            print(f"{i} {float(lqr_sigma(t[1])):.4f} {float(lqr_gain(t[0])):.4f} {u:.4f} {u / U_STAR - 1:.2%}")
        return
    files = sorted(Path(a.out).glob(f"lqr__{a.algorithm}__*.csv"))
    if not files:
        raise SystemExit(f"no lqr__{a.algorithm}__*.csv in {a.out}")
    print(f"{len(files)} runs in {a.out}; U* = {U_STAR:.4f} at L* = {L_STAR:.3f}, sigma* = 0.001\n")
    print("| trials | median sigma | median L | gap to U* | of which sigma alone (best gain at the run's sigma) |")
    print("|---|---|---|---|---|")
    for trials in (200, 500):
        end = trials // 10
        sig, gain, gap, part = [], [], [], []
        for f in files:
            th = read(f)[end - 5 : end]
            s = lqr_sigma(th[:, 1])
            sig.append(np.median(s))
            gain.append(np.median(lqr_gain(th[:, 0])))
            gap.append(np.mean(lqr_expected_return(th)) / U_STAR - 1.0)
            part.append(np.mean([best_gap(float(x)) for x in s]))
        print(f"| {trials} | {np.median(sig):.4f} | {np.median(gain):.3f} | {np.mean(gap):.1%} | {np.mean(part):.1%} |")
    print("\nsigma the targets need (best gain): "
          + ", ".join(f"gap {g:.0%}: sigma <= {sigma_for_gap(g):.4f}" for g in (0.02, 0.01)))
    s0, s1 = 0.010, 0.009
    r = s0 / s1
    second_moment = (r**2 / np.sqrt(2 * r**2 - 1)) ** HORIZON  # E_q[w^2] of N(0, s1)/N(0, s0) per step, H steps
    gain = float(lqr_expected_return(lqr_theta(L_STAR, s1)) - lqr_expected_return(lqr_theta(L_STAR, s0)))
    print(f"narrowing sigma {s0} -> {s1} at L*: U gains {gain:.5f}; on the policy's own trials the trajectory "
          f"weights' second moment grows {second_moment:.2f}x (H = {HORIZON}), so the trajectory ESS falls to "
          f"{1 / second_moment:.2f} of itself and the trajectory standard error rises {np.sqrt(second_moment) - 1:.0%} "
          "(isps's per-decision one far less: --detect)")


if __name__ == "__main__":
    main()
