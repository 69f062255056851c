"""Paired comparison of two sets of ``isps`` runs: the design sweep's numbers (docs/results.md).

Reads the ``<testbed>__isps__p<K>__s<seed>.csv`` runs of one or more ``--base`` and
``--variant`` directories (``isps reproduce --algorithm isps ... --out DIR``), pairs them by
file name (same testbed, pool policy and learner seed) and prints, per testbed and budget,
the base's and the variant's mean return over the paired runs, the mean paired difference
(variant - base) with its standard error, and how many runs the variant wins.  The return at
a budget is the mean over the 5 iterations ending there (LQR: the closed form of the
policies run), computed by ``bench/isps_targets.py``'s ``value``.  It also prints how many
runs differ at all, the mean number of GP steps per run (a proposal whose prediction is not
its own U_hat) and, for LQR, the closed-form return of the local and the GP steps among the
policies run at iterations 16-20.

    python bench/isps_paired.py --base runs/old_isps5 runs/fresh_s5 --variant runs/v_sepd runs/fresh_sepd
    python bench/isps_paired.py --base runs/v_harm0 runs/base69 --variant runs/v_seimp --seed 2 3 4 5 6 7 8 9
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from isps_ros import experiment as ex

sys.path.insert(0, str(Path(__file__).resolve().parent))
from isps_targets import mean_se, value  # noqa: E402

BUDGETS = {"lqr": (200, 500), "cartpole": (100, 250, 500), "mountain_car": (100, 250, 500),
           "acrobot": (100, 250, 500)}


def runs(dirs: list[str], testbed: str, seeds: list[int] | None = None) -> dict[str, list[dict]]:
    """File name -> rows of every ``isps`` run of ``testbed`` in ``dirs`` (later directories win), of ``seeds`` only if given."""
    out = {}
    for d in dirs:
        for p in sorted(Path(d).glob(f"{testbed}__isps__p*__s*.csv")):
            if seeds is None or int(p.stem.rsplit("__s", 1)[1]) in seeds:
                out[p.name] = ex.read_run(p)[0]
    return out


def same_run(a: list[dict], b: list[dict]) -> bool:
    """Do two runs have the same rows (NaN equal to NaN)?"""
    return len(a) == len(b) and all(x.keys() == y.keys() and all(u == v or (u != u and v != v) for u, v in
                                                                 zip(x.values(), y.values())) for x, y in zip(a, b))


def gp_steps(rows: list[dict]) -> np.ndarray:
    """Per iteration (from the second): was its policy a GP step (prediction != its own U_hat)?"""
    return np.array([not math.isclose(float(r["predicted"]), float(r["u_hat"]), rel_tol=0, abs_tol=1e-9)
                     for r in rows[1:]])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", nargs="+", required=True)
    ap.add_argument("--variant", nargs="+", required=True)
    ap.add_argument("--seed", type=int, nargs="+", help="only the runs of these learner seeds (default all)")
    args = ap.parse_args(argv)
    for tb, budgets in BUDGETS.items():
        base, var = runs(args.base, tb, args.seed), runs(args.variant, tb, args.seed)
        names = sorted(set(base) & set(var))
        if not names:
            continue
        key = "true_return" if tb == "lqr" else "mean_return"  # LQR: the closed form of the policy run
        for trials in budgets:
            a = np.array([value(base[n], trials, key) for n in names])
            b = np.array([value(var[n], trials, key) for n in names])
            d, se = b - a, mean_se(b - a)[1]
            print(f"{tb} at {trials} trials ({d.size} runs): base {a.mean():.4g}, variant {b.mean():.4g}, "
                  f"variant - base {d.mean():+.4g} ± {se:.3g}, variant better in {int(np.sum(d > 0))}/{d.size}")
        changed = sum(not same_run(base[n], var[n]) for n in names)
        print(f"{tb}: {changed} of {len(names)} runs differ between base and variant")
        for label, sets in (("base", base), ("variant", var)):
            g = [gp_steps(sets[n]) for n in names]
            line = (f"{tb} {label}: GP steps per run {np.mean([x.sum() for x in g]):.1f} "
                    f"(in the first 20 proposals {np.mean([x[:20].sum() for x in g]):.1f})")
            if tb == "lqr":
                u = np.array([r[key] for n in names for r in sets[n][15:20]])
                gp = np.concatenate([x[14:19] for x in g])
                line += (f"; iterations 16-20: {gp.mean():.0%} GP steps, closed form {u[gp].mean():.4g} (GP) "
                         f"vs {u[~gp].mean():.4g} (local)")
            print(line)


if __name__ == "__main__":
    main()
