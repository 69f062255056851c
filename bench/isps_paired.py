"""Paired comparison of two sets of ``isps`` runs: the design sweep's numbers (docs/results.md).

Reads the ``<testbed>__isps__p<K>__s<seed>.csv`` runs of one or more ``--base`` and
``--variant`` directories (``isps reproduce --algorithm isps ... --out DIR``), pairs them by
file name (same testbed, pool policy and learner seed) and prints, per testbed and budget,
the base's and the variant's mean return over the paired runs, the mean paired difference
(variant - base) with its standard error, and how many runs the variant wins.  The return at
a budget is the mean over the 5 iterations ending there (LQR: the closed form of the
policies run), as in ``bench/isps_targets.py``.  It also prints the mean number of GP steps
per run (a proposal whose prediction is not its own U_hat) and, for LQR, the closed-form
return of the local and the GP steps among the policies run at iterations 16-20.

    python bench/isps_paired.py --base runs/old_isps5 runs/fresh_s5 --variant runs/v_sepd runs/fresh_sepd
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from isps_ros import experiment as ex
from isps_ros.testbeds.lqr import lqr_expected_return

BUDGETS = {"lqr": (200, 500), "cartpole": (100, 250, 500), "mountain_car": (100, 250, 500),
           "acrobot": (100, 250, 500)}


def runs(dirs: list[str], testbed: str) -> dict[str, list[dict]]:
    """File name -> rows of every ``isps`` run of ``testbed`` in ``dirs`` (later directories win)."""
    out = {}
    for d in dirs:
        for p in sorted(Path(d).glob(f"{testbed}__isps__p*__s*.csv")):
            out[p.name] = ex.read_run(p)[0]
    return out


def returns(testbed: str, rows: list[dict]) -> np.ndarray:
    """Per-iteration return: the closed form of the policy run (LQR) or the batch's mean return."""
    if testbed == "lqr":
        return np.array([float(lqr_expected_return(np.array([float(r["theta_0"]), float(r["theta_1"])])))
                         for r in rows])
    return np.array([float(r["mean_return"]) for r in rows])


def gp_steps(rows: list[dict]) -> np.ndarray:
    """Per iteration (from the second): was its policy a GP step (prediction != its own U_hat)?"""
    return np.array([not math.isclose(float(r["predicted"]), float(r["u_hat"]), rel_tol=0, abs_tol=1e-9)
                     for r in rows[1:]])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", nargs="+", required=True)
    ap.add_argument("--variant", nargs="+", required=True)
    args = ap.parse_args(argv)
    for tb, budgets in BUDGETS.items():
        base, var = runs(args.base, tb), runs(args.variant, tb)
        names = sorted(set(base) & set(var))
        if not names:
            continue
        for it in (b // 10 for b in budgets):
            a = np.array([returns(tb, base[n])[it - 5:it].mean() for n in names])
            b = np.array([returns(tb, var[n])[it - 5:it].mean() for n in names])
            d = b - a
            se = d.std(ddof=1) / np.sqrt(d.size) if d.size > 1 else float("nan")
            print(f"{tb} at {it * 10} trials ({d.size} runs): base {a.mean():.4g}, variant {b.mean():.4g}, "
                  f"variant - base {d.mean():+.4g} ± {se:.3g}, variant better in {int(np.sum(d > 0))}/{d.size}")
        for label, sets in (("base", base), ("variant", var)):
            g = [gp_steps(sets[n]) for n in names]
            line = (f"{tb} {label}: GP steps per run {np.mean([x.sum() for x in g]):.1f} "
                    f"(in the first 20 proposals {np.mean([x[:20].sum() for x in g]):.1f})")
            if tb == "lqr":
                u = np.concatenate([returns(tb, sets[n])[15:20] for n in names])
                gp = np.concatenate([x[14:19] for x in g])
                line += (f"; iterations 16-20: {gp.mean():.0%} GP steps, closed form {u[gp].mean():.4g} (GP) "
                         f"vs {u[~gp].mean():.4g} (local)")
            print(line)


if __name__ == "__main__":
    main()
