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
    python bench/isps_paired.py --base runs/base13 --variant runs/v_cap --fresh 500 [--policy 2 4 6 8 9]
    python bench/isps_paired.py --base runs/base15h --variant runs/esc --runs     # where each run first differs

With ``--fresh N`` (not LQR) each paired run of both sets is also checked on fresh trials, as
``bench/isps_targets.py --fresh`` does (N of the initial policy, N/5 of each of the last 5
policies, the same generator per run): the fresh mean of the last 5 policies, paired, and
how many runs end below their start beyond 2 standard errors.
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from isps_ros import experiment as ex

sys.path.insert(0, str(Path(__file__).resolve().parent))
from isps_targets import WINDOW, fresh_check, mean_se, value  # noqa: E402

BUDGETS = {"lqr": (200, 500), "cartpole": (100, 250, 500), "mountain_car": (100, 250, 500),
           "acrobot": (100, 250, 500)}


def run_key(name: str) -> tuple[int, int]:
    """(initial policy, learner seed) of a run's file name ``<testbed>__isps__p<K>__s<seed>.csv``."""
    stem = Path(name).stem
    return int(stem.rsplit("__p", 1)[1].split("__s")[0]), int(stem.rsplit("__s", 1)[1])


def runs(dirs: list[str], testbed: str, seeds: list[int] | None = None,
         policies: list[int] | None = None) -> dict[str, list[dict]]:
    """File name -> rows of every ``isps`` run of ``testbed`` in ``dirs`` (later directories win), of ``seeds``
    and initial ``policies`` only if given."""
    out = {}
    for d in dirs:
        for p in sorted(Path(d).glob(f"{testbed}__isps__p*__s*.csv")):
            policy, seed = run_key(p.name)
            if (seeds is None or seed in seeds) and (policies is None or policy in policies):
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
    ap.add_argument("--policy", type=int, nargs="+", help="only the runs from these pool policies (default all)")
    ap.add_argument("--runs", action="store_true",
                    help="also every run that differs: the first iteration whose mean differs, the best batch mean "
                         "before it, and the last-5 mean of both")
    ap.add_argument("--fresh", type=int, default=0,
                    help="also check every paired run (not LQR) on this many fresh trials of its start (0: no)")
    args = ap.parse_args(argv)
    for tb, budgets in BUDGETS.items():
        base, var = runs(args.base, tb, args.seed, args.policy), runs(args.variant, tb, args.seed, args.policy)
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
        if args.runs:
            print_divergence(tb, names, base, var, key)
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
        if args.fresh and tb != "lqr":
            print_fresh(tb, names, base, var, args.fresh)


def print_divergence(tb: str, names: list[str], base: dict, var: dict, key: str) -> None:
    """``--runs``: per run whose returns differ, where they first do and the best batch mean before that."""
    for n in names:
        a, b = ([float(r[key]) for r in rows] for rows in (base[n], var[n]))
        k = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), None)
        if k is None:
            continue
        run, best = n.split("__", 2)[2][:-4].replace("__", " "), max(a[:k], default=float("nan"))
        last_a, last_b = np.mean(a[-WINDOW:]), np.mean(b[-WINDOW:])
        print(f"{tb} {run}: differs from iteration {k + 1}, best batch before it {best:.4g}; last {WINDOW} base "
              f"{last_a:.4g}, variant {last_b:.4g} ({last_b - last_a:+.4g})")


def print_fresh(tb: str, names: list[str], base: dict, var: dict, n: int) -> None:
    """The paired fresh-trial check of ``--fresh``: (start, end, end - start, its s.e.) per run of each set."""
    checks = {label: [fresh_check(tb, sets[name], n, run_key(name)) for name in names]
              for label, sets in (("base", base), ("variant", var))}
    ends = {label: np.array([c[1] for c in cs]) for label, cs in checks.items()}
    d = ends["variant"] - ends["base"]
    print(f"{tb} on fresh trials ({n} of the start, {n // WINDOW} of each of the last {WINDOW} policies): "
          f"last {WINDOW} policies base {ends['base'].mean():.4g}, variant {ends['variant'].mean():.4g}, "
          f"variant - base {d.mean():+.4g} ± {mean_se(d)[1]:.3g}")
    for label, cs in checks.items():
        gain = np.array([c[2] for c in cs])
        below = [f"{name.split('__', 2)[2][:-4]} {c[2]:+.3g} ± {c[3]:.2g}" for name, c in zip(names, cs)
                 if c[2] < -2 * c[3]]
        print(f"{tb} {label}: last {WINDOW} - start {gain.mean():+.4g} ± {mean_se(gain)[1]:.3g}, below the start "
              f"in {int(np.sum(gain < 0))}/{gain.size}, beyond 2 s.e. in {len(below)}"
              + (": " + "; ".join(below) if below else ""))


if __name__ == "__main__":
    main()
