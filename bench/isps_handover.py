"""What an ``isps`` run hands over: its final policy against its start and its last policies run, on fresh trials.

The targets judge a run by the trials of its last 5 iterations, which include exploratory
(GP) steps.  What a robot user keeps at the end is the *final* policy: ``recommend`` on the
whole memory, the local search's best lower bound, never a GP step (what a ROS run publishes
with ``trials_wanted = 0``; a grid run's JSON sidecar records it as ``final_theta``).  For
every ``isps`` run of a grid directory this measures, on fresh trials:

* the initial policy (``--fresh`` trials) and the last 5 policies run (``--fresh // 5``
  each), exactly as ``bench/isps_targets.py --fresh`` does (its generator, so the same
  numbers);
* the final policy (``--fresh`` trials; generator ``np.random.default_rng([20261221,
  policy, seed])``);
* the policy of the run's best batch (``--fresh`` trials; generator ``[20261222, policy,
  seed]``): what a user who keeps the best-looking policy run would get.  LQR: every value
  is the closed form instead.
* with ``--incumbent``, the GP step's incumbent at the end of the run: the past policy of the
  best GP mean capped at its own mean + tr_z s.e. (:func:`~isps_ros.learners.isps.incumbent_index`,
  the GP refitted from the CSV's batches by the run's learner, seed and config), a policy that
  was run, on the final policy's fresh trials (common random numbers).

and prints per testbed the means, final - initial and final - last 5 (mean ± s.e. over the
runs), and the runs whose final policy is below the initial one, or below the last 5,
beyond 2 standard errors of that run's difference.  Then the final policy of every other
algorithm of the directory (``bo``: its best batch, as ``gp_minimize`` returns; ``cmaes``:
its mean; the search and gradient learners: their next step), on ``--fresh`` fresh trials of
the same generator, and isps - X over the same (initial policy, seed) runs.  ``--compare DIR
...`` adds the runs of other grid directories as further algorithms, their ``isps`` runs as
``isps@<DIR name>``: the same fresh trials (common random numbers), so isps - isps@base is a
paired comparison of two learners' final policies.

    python bench/isps_handover.py --out runs/base15h
    python bench/isps_handover.py --out runs/base15h --testbed acrobot --fresh 200
    python bench/isps_handover.py --out runs/base15h --testbed cartpole --runs     # and run by run
    python bench/isps_handover.py --out runs/cov --compare runs/base15h            # against another grid's runs
    python bench/isps_handover.py --out runs/oos17 --testbed cartpole --incumbent  # and the GP's incumbent
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from isps_ros import testbeds
from isps_ros.experiment import read_run
from isps_ros.testbeds.lqr import lqr_expected_return
from isps_runs import FIELDS, _Memory, _Replay, policy_means
from isps_targets import WINDOW, fresh_returns

from isps_ros.learners import make_config
from isps_ros.learners.isps import incumbent_index


def final_returns(testbed: str, theta: np.ndarray, n: int, run: tuple[int, int], key: int = 20261221) -> np.ndarray:
    """``n`` fresh returns of a policy (the final one by default), shape (n,) (generator [key, policy, seed])."""
    return testbeds.make(testbed).rollout(theta, n, np.random.default_rng([key, *run])).returns


def final_policy(path: Path) -> np.ndarray:
    """``final_theta`` of a run's JSON sidecar, shape (n,)."""
    sidecar = json.loads(path.with_suffix(".json").read_text())
    if "final_theta" not in sidecar:
        raise SystemExit(f"{path.with_suffix('.json')}: no final_theta (a grid made before it was recorded: rerun it)")
    return np.asarray(sidecar["final_theta"], float)


def sem(x: np.ndarray) -> float:
    """Standard error of the mean of x (k,)."""
    return float(np.std(x, ddof=1) / math.sqrt(x.size))


def mean_se(R: np.ndarray) -> tuple[float, float]:
    return float(R.mean()), sem(R)


def gp_incumbent(rows: list[dict], meta: dict) -> np.ndarray:
    """The GP step's incumbent after the run's last batch, shape (n,): its learner (seed, config) refits the GP
    on the policies' means rebuilt from the CSV (``bench/isps_runs.py``)."""
    cfg = make_config("isps", **{k: v for k, v in meta["config"].items() if k in FIELDS})
    if cfg.batch_noise_prior_df:  # the CSV's batch means cannot give the moderated variances
        raise SystemExit("--incumbent: runs with batch_noise_prior_df > 0 are not supported")
    learner = _Replay(testbeds.make(meta["testbed"]).policy, cfg, np.random.default_rng(meta["seed"]))
    gp, thetas, means, sems, _ = learner.fit_gp(_Memory(meta["testbed"], policy_means(rows)))
    return thetas[incumbent_index(gp.predict(thetas)[0], means, sems, cfg.tr_z)]


def measure(path: Path, n: int, final_only: bool = False, incumbent: bool = False) -> dict:
    """One run: fresh (LQR: closed-form) mean and s.e. of its final policy and, unless ``final_only``, of its
    initial policy and of its last WINDOW policies run; with ``incumbent`` also of the GP's incumbent
    (:func:`gp_incumbent`, on the final policy's generator)."""
    rows, meta = read_run(path)
    out = _measure(path, rows, meta, n, final_only)
    if incumbent:
        theta, testbed = gp_incumbent(rows, meta), meta["testbed"]
        out["incumbent"] = ((float(lqr_expected_return(theta)), 0.0) if testbed == "lqr"
                            else mean_se(final_returns(testbed, theta, n, out["run"])))
    return out


def _measure(path: Path, rows: list[dict], meta: dict, n: int, final_only: bool) -> dict:
    final = final_policy(path)
    testbed, run = meta["testbed"], (meta["initial_policy"], meta["seed"])
    names = sorted((c for c in rows[0] if c.startswith("theta_")), key=lambda c: int(c.split("_")[1]))
    best = np.array([rows[int(np.argmax([r["mean_return"] for r in rows]))][c] for c in names])  # its best batch
    if testbed == "lqr":
        out = {"run": run, "final": (float(lqr_expected_return(final)), 0.0)}
        if not final_only:
            thetas = np.array([[r[c] for c in names] for r in rows])
            out["start"] = (float(lqr_expected_return(thetas[0])), 0.0)
            out["last"] = (float(np.mean(lqr_expected_return(thetas[-WINDOW:]))), 0.0)
            out["best"] = (float(lqr_expected_return(best)), 0.0)
        return out
    out = {"run": run, "final": mean_se(final_returns(testbed, final, n, run))}
    if not final_only:
        R0, R1 = fresh_returns(testbed, rows, n, run)
        out["start"], out["last"] = mean_se(R0), mean_se(R1)
        out["best"] = mean_se(final_returns(testbed, best, n, run, 20261222))
    return out


def handover_row(tb: str, ms: list[dict]) -> str:
    """The isps table's row of one testbed."""
    v = {k: np.array([m[k][0] for m in ms]) for k in ("start", "last", "final", "best")}
    se = {k: np.array([m[k][1] for m in ms]) for k in ("start", "last", "final")}
    cells = []
    for ref in ("start", "last"):
        d = v["final"] - v[ref]
        below = [m["run"] for m, dd, s in zip(ms, d, np.hypot(se["final"], se[ref])) if dd < -2 * s]  # LQR: s = 0
        cells.append((f"{d.mean():+.4g} ± {sem(d):.2g}",
                      f"{len(below)}" + (" (" + ", ".join(f"p{p} s{s}" for p, s in below) + ")" if below else "")))
    return (f"| {tb} | {len(ms)} | {v['start'].mean():.4g} | {v['last'].mean():.4g} | {v['final'].mean():.4g} | "
            f"{v['best'].mean():.4g} | {cells[0][0]} | {cells[1][0]} | {cells[0][1]} | {cells[1][1]} |")


def files_by_algorithm(dirs: list[Path], own: Path, testbed: str | None = None) -> dict:
    """Run CSVs of ``dirs`` by algorithm ({alg: [path]} for one ``testbed``, else {(testbed, alg): [path]});
    the isps runs of a directory other than ``own`` are labelled isps@<its name>."""
    out: dict = {}
    for d in dirs:
        for f in sorted(d.glob(f"{testbed or '*'}__*.csv")):
            tb, alg = f.name.split("__")[:2]
            if alg == "isps" and d.resolve() != own.resolve():
                alg = f"isps@{d.name}"
            out.setdefault(alg if testbed else (tb, alg), []).append(f)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/reproduce", help="a grid directory")
    ap.add_argument("--testbed", nargs="+", default=["lqr", "cartpole", "mountain_car", "acrobot"])
    ap.add_argument("--fresh", type=int, default=500, help="fresh trials of the initial and of each final policy")
    ap.add_argument("--runs", action="store_true", help="also every run's final policies, one line per run")
    ap.add_argument("--incumbent", action="store_true",
                    help="also the GP's incumbent at the end of each isps run, against its final policy")
    ap.add_argument("--compare", nargs="+", default=[], metavar="DIR",
                    help="also the runs of these grid directories (their isps runs as isps@<DIR name>)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    others = files_by_algorithm([Path(d) for d in a.compare], own=out)
    print(f"fresh trials: {a.fresh} of the initial and of each final policy, {a.fresh // WINDOW} of each of the last "
          f"{WINDOW} run (LQR: closed form)\n")
    print("| testbed | runs | initial | last 5 run | final (handed over) | best batch's policy | final - initial | "
          "final - last 5 | final below initial (2 s.e.) | final below last 5 (2 s.e.) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    isps = {}
    for tb in a.testbed:
        files = sorted(out.glob(f"{tb}__isps__*.csv"))
        if files:
            isps[tb] = [measure(f, a.fresh, incumbent=a.incumbent) for f in files]
            print(handover_row(tb, isps[tb]))
    if a.incumbent:
        print("\nthe GP's incumbent (a policy run) against the final policy, on the same fresh trials\n")
        print("| testbed | runs | final | GP incumbent | incumbent - final | incumbent better in | incumbent below initial "
              "(2 s.e.) |\n|---|---|---|---|---|---|---|")
        for tb, ms in isps.items():
            f, g = (np.array([m[k][0] for m in ms]) for k in ("final", "incumbent"))
            below = [m["run"] for m in ms if m["incumbent"][0] - m["start"][0] < -2 * np.hypot(m["incumbent"][1],
                                                                                               m["start"][1])]
            print(f"| {tb} | {len(ms)} | {f.mean():.4g} | {g.mean():.4g} ± {sem(g):.2g} | {np.mean(g - f):+.4g} ± "
                  f"{sem(g - f):.2g} | {int(np.sum(g > f))}/{len(ms)} | {len(below)} |")
    print("\nfinal policies of every algorithm (mean ± s.e. over the runs; isps - X paired over the same runs)\n")
    print("| testbed | algorithm | runs | final policy | isps - X | isps better in |")
    print("|---|---|---|---|---|---|")
    finals = {}  # (testbed, algorithm) -> {run: final policy's mean}
    for tb, ms in isps.items():
        mine = finals[tb, "isps"] = {m["run"]: m["final"][0] for m in ms}
        by_alg = files_by_algorithm([out], own=out, testbed=tb)
        for (t, alg), fs in others.items():
            if t == tb:  # a run already in the directory (the same file name) is measured once
                have = {f.name for f in by_alg.get(alg, [])}
                by_alg.setdefault(alg, []).extend(f for f in fs if f.name not in have)
        by_alg.pop("isps", None)
        mine_all = np.array(list(mine.values()))
        print(f"| {tb} | isps | {len(ms)} | {mine_all.mean():.4g} ± {sem(mine_all):.2g} | | |")
        for alg in sorted(by_alg):
            theirs = finals[tb, alg] = {m["run"]: m["final"][0] for m in (
                measure(f, a.fresh, final_only=True) for f in sorted(by_alg[alg]))}
            both = sorted(set(mine) & set(theirs))
            d = np.array([mine[r] - theirs[r] for r in both])
            t = np.array(list(theirs.values()))
            print(f"| {tb} | {alg} | {len(t)} | {t.mean():.4g} ± {sem(t):.2g} | {d.mean():+.4g} ± {sem(d):.2g} | "
                  f"{int(np.sum(d > 0))}/{d.size} |")
    if a.runs:
        for tb in isps:
            algs = [alg for t, alg in finals if t == tb]
            print(f"\n{tb}: final policy of each run\n\n| run | " + " | ".join(algs) + " |\n|---|"
                  + "---|" * len(algs))
            for run in sorted(finals[tb, "isps"]):
                cells = [f"{finals[tb, alg][run]:.4g}" if run in finals[tb, alg] else "" for alg in algs]
                print(f"| p{run[0]} s{run[1]} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
