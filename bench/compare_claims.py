"""Paired comparisons behind docs/results.md: algorithm A vs B from the same initial policies.

For each pair, the difference of mean returns (A - B) averaged over the last
``--window`` iterations of each run (default 5: trials 460-500), its paired
standard error over the initial policies, and how many initial policies A wins.

    PYTHONPATH=. python bench/compare_claims.py --out runs/reproduce
"""
from __future__ import annotations

import argparse
import math

import numpy as np

from isps_ros import experiment as ex

#: Figure 2 and 3's comparisons (the paper makes them on cartpole; run on every testbed here)
FIGURE_PAIRS = [("ours", "gp"), ("ours", "isgp"), ("ours", "ps"), ("ours", "ps+m"), ("isgp", "gp"),
                ("ours", "ours-rec"), ("ours", "ours-b"), ("ours", "ours-vec"), ("ps+m", "ps"), ("ps+b", "ps"),
                ("ps+e", "ps"), ("ours", "ours-m"), ("ours", "ours-e"), ("ours-m", "isgp"), ("ours-b", "isgp"),
                ("ours-e", "isgp"), ("cmaes", "ours"), ("ours", "reinforce"), ("gp", "reinforce")]
PAIRS = {tb: FIGURE_PAIRS for tb in ("lqr", "cartpole", "mountain_car", "acrobot")}


def final_value(rows: list[dict], window: int, key: str = "mean_return") -> float:
    return float(np.mean([r[key] for r in rows[-window:]]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/reproduce")
    ap.add_argument("--window", type=int, default=5)
    args = ap.parse_args(argv)
    runs = ex.load_runs(args.out)
    for tb, pairs in PAIRS.items():
        print(f"\n{tb}: A - B, mean return averaged over the last {args.window} iterations (paired over initial policies)")
        for a, b in pairs:
            if (tb, a) not in runs or (tb, b) not in runs:
                continue
            ra = {r[0]["theta_0"]: r for r in runs[(tb, a)]}
            rb = {r[0]["theta_0"]: r for r in runs[(tb, b)]}
            keys = sorted(set(ra) & set(rb))
            key = "true_return" if tb == "lqr" else "mean_return"
            d = np.array([final_value(ra[k], args.window, key) - final_value(rb[k], args.window, key) for k in keys])
            se = d.std(ddof=1) / math.sqrt(len(d)) if len(d) > 1 else math.nan
            print(f"  {a:>8s} - {b:<8s}: {d.mean():10.4g} ± {se:8.3g}   A better on {int((d > 0).sum())}/{len(d)}"
                  f"   median diff {np.median(d):.4g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
