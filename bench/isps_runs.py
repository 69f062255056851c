"""Per-run view of ``isps`` runs: start, end, GP steps and when the run first counted as "improved".

For every ``<testbed>__isps__p<K>__s<seed>.csv`` in the ``--out`` directories it prints the
first batch's mean, the mean of the last 5 iterations, the number of GP steps (a proposal
whose prediction is not its own U_hat; in all and among the last 10), and the first
iteration after which :meth:`isps_ros.learners.isps.TrustRegionISPSLearner.improved` holds,
with the run's own configuration (``-1``: never).  The learner's rule is applied to the
policies' mean returns and standard errors rebuilt from the CSV's batch means and standard
errors (a policy run twice, a replication, pools its batches), so no trial is needed.

    python bench/isps_runs.py --testbed acrobot --out runs/fresh_base [--seed 2 3]
    python bench/isps_runs.py --testbed cartpole --out runs/reproduce --overrides '{"improve_fraction": 0}'
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from isps_ros import experiment as ex
from isps_ros.learners import make_config
from isps_ros.learners.isps import ISPSConfig, TrustRegionISPSLearner
from isps_ros.testbeds import make

sys.path.insert(0, str(Path(__file__).resolve().parent))
from isps_paired import gp_steps, runs  # noqa: E402

FIELDS = {f.name for f in dataclasses.fields(ISPSConfig)}


def policy_means(rows: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each distinct policy's theta (J, n), mean return (J,) and standard error (J,), in order of first run."""
    names = sorted((k for k in rows[0] if k.startswith("theta_")), key=lambda k: int(k.split("_")[1]))
    thetas = np.array([[r[k] for k in names] for r in rows])
    n = np.diff([0] + [r["trials"] for r in rows]).astype(float)
    m = np.array([r["mean_return"] for r in rows])
    se = np.array([r["return_se"] for r in rows])
    _, first, index = np.unique(thetas, axis=0, return_index=True, return_inverse=True)
    index = np.asarray(index).ravel()
    order = np.argsort(first)
    means, sems = [], []
    for j in order:
        k = index == j
        nk = n[k]
        mu = float(np.sum(nk * m[k]) / nk.sum())
        ss = float(np.sum((se[k] ** 2 * nk) * (nk - 1)) + np.sum(nk * (m[k] - mu) ** 2))  # within + between
        means.append(mu)
        sems.append(np.sqrt(ss / max(nk.sum() - 1, 1) / nk.sum()))
    return thetas[first[order]], np.array(means), np.array(sems)


class _Replay(TrustRegionISPSLearner):
    """The learner's own ``improved`` on policy means given from outside (no trial memory)."""

    def policy_means(self, memory):
        return memory.means


class _Memory:
    def __init__(self, testbed, means):
        self.testbed, self.means = testbed, means


def improved_at(rows: list[dict], testbed: str, learner: _Replay) -> int:
    """First iteration after whose batch the run counts as improved (-1: never)."""
    for k in range(1, len(rows) + 1):
        if learner.improved(_Memory(testbed, policy_means(rows[:k]))):
            return rows[k - 1]["iteration"]
    return -1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--testbed", required=True)
    ap.add_argument("--out", nargs="+", default=["runs/reproduce"])
    ap.add_argument("--seed", type=int, nargs="+")
    ap.add_argument("--overrides", default="{}", help="JSON object of isps config fields to replace the run's own")
    a = ap.parse_args(argv)
    policy = make(a.testbed).policy
    print("run first last5 gp_steps gp_steps_last10 improved_at")
    n_never = 0
    found = runs(a.out, a.testbed, a.seed)
    for name, rows in found.items():
        meta = ex.read_run(next(Path(d) / name for d in reversed(a.out) if (Path(d) / name).exists()))[1]
        recorded = {k: v for k, v in meta["config"].items() if k in FIELDS}
        recorded.setdefault("improve_fraction", 0.0)  # a run from before the field existed: significance alone
        cfg = make_config("isps", **{**recorded, **json.loads(a.overrides)})
        learner = _Replay(policy, cfg, np.random.default_rng(0))
        at = improved_at(rows, a.testbed, learner)
        n_never += at < 0
        gp = gp_steps(rows)
        last5 = float(np.mean([r["mean_return"] for r in rows[-5:]]))
        print(f"{Path(name).stem} {rows[0]['mean_return']:.1f} {last5:.1f} {int(gp.sum())} {int(gp[-10:].sum())} {at}")
    print(f"{len(found)} runs; never improved: {n_never}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
