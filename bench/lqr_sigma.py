"""How much of LQR's gap to U* is the policy's exploration noise sigma (docs/results.md, session 14).

For each LQR run of a grid directory (the CSVs of ``isps reproduce``), the policies of the
5 iterations ending at 200 and at 500 trials: their median sigma and gain L, their gap to U*
(closed form), and the gap a policy with the same sigma and the best gain would have -- the
part of the gap that sigma alone accounts for.  Then the sigma each target needs, and what
the lower bound sees when a policy narrows by 10% at sigma = 0.010 on its own trials.

    python bench/lqr_sigma.py --out runs/base14
    python bench/lqr_sigma.py --out runs/base14 --run lqr__isps__p4__s1    # one run, iteration by iteration
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.optimize import brentq

from isps_ros.experiment import read_run
from isps_ros.testbeds.lqr import (HORIZON, lqr_best_gain, lqr_expected_return, lqr_gain, lqr_optimal_policy,
                                   lqr_sigma, lqr_theta)

L_STAR, _, U_STAR = lqr_optimal_policy()


def best_gap(sigma: float) -> float:
    """Gap to U* of the best policy with this sigma (:func:`lqr_best_gain`)."""
    return lqr_best_gain(sigma)[1] / U_STAR - 1.0


def sigma_for_gap(gap: float) -> float:
    """The largest sigma at which the best gain still reaches ``gap``."""
    return float(brentq(lambda s: best_gap(s) - gap, 0.0011, 0.2))


def read(path: Path) -> np.ndarray:
    """The run's policies as (iterations, 2) theta rows."""
    return np.array([[r["theta_0"], r["theta_1"]] for r in read_run(path)[0]])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/reproduce", help="a grid directory")
    ap.add_argument("--algorithm", default="isps")
    ap.add_argument("--run", help="print this run (file name without .csv) iteration by iteration")
    a = ap.parse_args(argv)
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
    print(f"narrowing sigma {s0} -> {s1} at L*: U gains {gain:.5f}; on the policy's own trials the weights' second "
          f"moment grows {second_moment:.2f}x (H = {HORIZON}), so the ESS falls to {1 / second_moment:.2f} of itself "
          f"and the standard error rises {np.sqrt(second_moment) - 1:.0%}")


if __name__ == "__main__":
    main()
