"""The GP an ``isps`` run's global step fits, at one iteration: why its expected improvement is what it is.

Re-runs a grid run in process for ``--iterations`` iterations (the grid's simulator seed; set
``OPENBLAS_NUM_THREADS=1`` to reproduce the grid's run byte for byte), fits the global step's
GP on the memory with :meth:`~isps_ros.learners.isps.TrustRegionISPSLearner.fit_gp`, as the
global step does (same box, same generator), and prints its hyperparameters (length scales in box
widths, their bounds 0.01..10), the best observed mean return and its standard error, the
GP's best posterior mean at the past policies, and over ``--points`` uniform points of the
whole box the largest posterior mean, the median and largest posterior sd and the largest
expected improvement (return units).

    OPENBLAS_NUM_THREADS=1 python bench/isps_gp.py --testbed cartpole --policy 6 --seed 1 --iterations 35
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from isps_missing_mass import rerun



def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--testbed", default="cartpole")
    ap.add_argument("--policy", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--iterations", type=int, default=35)
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--overrides", default="{}", help="JSON object of isps config overrides")
    a = ap.parse_args(argv)
    memory, _, learner = rerun(a.testbed, a.policy, a.seed, a.iterations, json.loads(a.overrides))
    gp, thetas, means, sems, _ = learner.fit_gp(memory)
    low, high = gp.low, gp.high
    b = int(np.argmax(means))
    at_data = gp.predict(thetas)[0]
    pts = low + (high - low) * np.random.default_rng(0).random((a.points, low.size))
    m, s = gp.predict(pts)
    ei = gp.sd * gp.expected_improvement(pts)
    print(f"{a.testbed} policy {a.policy} seed {a.seed}, after {a.iterations} iterations: {len(thetas)} policies")
    print(f"length scales (box widths): {np.array2string(gp.lengths, precision=3)}; signal sd "
          f"{gp.sd * np.sqrt(gp.signal):.4g}; noise sd {gp.sd * np.sqrt(gp.noise):.4g}")
    print(f"best observed mean {means[b]:.4g} +- {sems[b]:.3g}; "
          f"best posterior mean at the policies {at_data.max():.4g}")
    print(f"over {a.points} points of the box: largest posterior mean {m.max():.4g}, posterior sd median "
          f"{np.median(s):.4g} / largest {s.max():.4g}, largest expected improvement {ei.max():.3g}")


if __name__ == "__main__":
    main()
