"""Where the optimism of ``isps`` comes from: GP steps against local steps, and lucky tight batches (docs/results.md).

Reads the ``<testbed>__isps__p<K>__s<seed>.csv`` runs of ``--out`` (``isps reproduce``) and
prints, per testbed, the mean of predicted - realised (a proposal's ``predicted`` minus the
mean return of its batch, iterations 2-50) over the GP steps (a proposal whose prediction is
not its own U_hat) and over the local steps, with their counts.  For the local steps it also
splits off those whose prediction lies within ``--within`` return units of (or above) the
best earlier batch whose standard error was below ``--tight-se``: a batch whose trials all
agreed, such as 10 balanced acrobot trials from a policy that falls in many of its others:
a prediction near such a batch repeats the value the batch gave its own policy.  And the
proposals that predict a return above the testbed's upper bound (``return_upper_bound``, 0 on
the paper's four testbeds): how many (GP, local), their realised mean, and how much of the
optimism per proposal they carry.

    python bench/isps_optimism.py --out runs/reproduce --testbed acrobot [--seed 0 1]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from isps_ros import experiment as ex
from isps_ros.testbeds import return_upper_bound

sys.path.insert(0, str(Path(__file__).resolve().parent))
from isps_paired import gp_steps  # noqa: E402


def run_steps(path: Path, tight_se: float, within: float) -> list[tuple[bool, float, float, bool]]:
    """(GP step?, predicted, realised, prediction near the best earlier tight batch?) per proposal of one run."""
    rows = ex.read_run(path)[0]
    means = np.array([float(r["mean_return"]) for r in rows])
    ses = np.array([float(r["return_se"]) for r in rows])
    out = []
    for k, gp in enumerate(gp_steps(rows), start=1):
        predicted = float(rows[k]["predicted"])
        tight = means[:k][ses[:k] < tight_se]
        near = bool(tight.size) and predicted >= float(tight.max()) - within
        out.append((bool(gp), predicted, float(means[k]), near))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/reproduce", help="directory of isps run CSVs")
    ap.add_argument("--testbed", nargs="+", default=["lqr", "cartpole", "mountain_car", "acrobot"])
    ap.add_argument("--tight-se", type=float, default=5.0, help="a batch is tight when its s.e. is below this")
    ap.add_argument("--within", type=float, default=30.0, help="return units below the tight batch still counted")
    ap.add_argument("--seed", type=int, nargs="+", help="only the runs of these learner seeds (default all)")
    a = ap.parse_args(argv)
    for testbed in a.testbed:
        paths = sorted(Path(a.out).glob(f"{testbed}__isps__p*__s*.csv"))
        if a.seed is not None:
            paths = [p for p in paths if int(p.stem.rsplit("__s", 1)[1]) in a.seed]
        if not paths:
            continue
        s = [x for p in paths for x in run_steps(p, a.tight_se, a.within)]
        gp = np.array([x[0] for x in s])
        opt = np.array([x[1] - x[2] for x in s])
        near = np.array([x[3] for x in s]) & ~gp
        far = ~gp & ~near
        print(f"{testbed}: {len(paths)} runs, optimism {opt.mean():.4g} per proposal; "
              f"GP steps {opt[gp].mean() if gp.any() else float('nan'):.4g} ({gp.sum()}), "
              f"local steps {opt[~gp].mean() if (~gp).any() else float('nan'):.4g} ({(~gp).sum()}): "
              f"predicting within {a.within:g} of an earlier batch of s.e. < {a.tight_se:g} "
              f"{opt[near].mean() if near.any() else float('nan'):.4g} ({near.sum()}), "
              f"the others {opt[far].mean() if far.any() else float('nan'):.4g} ({far.sum()}); "
              f"local steps predicted {np.mean([x[1] for x, g in zip(s, gp) if not g]):.4g}, "
              f"realised {np.mean([x[2] for x, g in zip(s, gp) if not g]):.4g}")
        bound = return_upper_bound(testbed)
        if bound is not None:
            pred = np.array([x[1] for x in s])
            above = pred > bound
            print(f"{testbed}: {above.sum()} of {len(s)} proposals predict above the return's bound {bound:g} "
                  f"({(above & gp).sum()} GP, {(above & ~gp).sum()} local), realised "
                  f"{np.mean([x[2] for x, a_ in zip(s, above) if a_]) if above.any() else float('nan'):.4g}, "
                  f"carrying {np.sum(opt[above]) / len(s):.4g} of the optimism per proposal")


if __name__ == "__main__":
    main()
