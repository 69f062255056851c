"""Issue 11's targets, measured on a reproduction grid: isps against bo, cmaes, gp, ours, ps+m.

Reads every run CSV in ``--out`` (``isps reproduce --algorithm isps ours bo ps+m cmaes gp
--seed 0 1 --out runs/reproduce``) and prints Markdown for docs/results.md:

* the grid's worker time from the runs' JSON sidecars;
* the mean return at 100, 200, 250 and 500 trials (the mean of the 5 iterations ending there;
  LQR: the closed-form return of the policies run, and its gap to U*), mean ± s.e. over
  every (initial policy, seed) run;
* paired differences isps - X at 500 trials over the same (initial policy, seed) runs:
  mean ± paired s.e., and how many runs isps wins;
* the runs in which isps ended below its initial policy: the last 5 iterations' mean
  against the first iteration's, beyond 2 standard errors of that difference; and the
  same comparison on fresh trials of the same policies (``--fresh``; not LQR, whose
  closed form is exact);
* calibration: the mean of predicted - realised per run, against the standard error of
  one iteration's realised mean.

    python bench/isps_targets.py --out runs/reproduce
    python bench/isps_targets.py --out runs/reproduce --seed 0 --window 1   # seed 0, single iterations
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from isps_ros import experiment as ex
from isps_ros.session import calibration
from isps_ros.testbeds.lqr import lqr_optimal_return

COMPARATORS = ("bo", "cmaes", "gp", "ours", "ps+m")
AT = (100, 200, 250, 500)


def wall_times(outs: list[str]) -> str:
    """Worker seconds of the grids in ``outs`` from the runs' JSON sidecars: in all, per testbed, per acrobot run."""
    import json

    t: dict = {}
    for p in (p for out in outs for p in Path(out).glob("*__*__p*__s*.json")):
        m = json.loads(p.read_text())
        t.setdefault((m["testbed"], m["algorithm"]), []).append(m["wall_time_s"])
    total = sum(sum(v) for v in t.values())
    lines = [f"{sum(len(v) for v in t.values())} runs, {total:.0f} worker-seconds = {total / 120:.1f} min on 2 workers"]
    for tb in sorted({k[0] for k in t}):
        per = {a: float(np.mean(v)) for (b, a), v in t.items() if b == tb}
        lines.append(f"  {tb}: {sum(sum(v) for (b, _), v in t.items() if b == tb):.0f} s; mean per run: "
                     + ", ".join(f"{a} {x:.0f} s" for a, x in sorted(per.items(), key=lambda kv: -kv[1])))
    return "\n".join(lines)


def load(outs: list[str], seeds=None) -> dict:
    """(testbed, algorithm) -> {(initial_policy, seed): rows} over the grids in ``outs`` (only ``seeds`` if given).

    A (testbed, algorithm, initial policy, seed) found in two of them is an error: the tables would count it once.
    """
    runs: dict = {}
    for p in sorted(p for out in outs for p in Path(out).glob("*__*__p*__s*.csv")):
        rows, meta = ex.read_run(p)
        if seeds is not None and meta["seed"] not in seeds:
            continue
        per = runs.setdefault((meta["testbed"], meta["algorithm"]), {})
        key = (meta["initial_policy"], meta["seed"])
        if key in per:
            raise SystemExit(f"{p}: run {p.stem} is in more than one of {outs}")
        per[key] = rows
    return runs


WINDOW = 5


def value(rows: list[dict], trials: int, key: str, window: int | None = None) -> float:
    """Mean of ``key`` over the ``window`` (default WINDOW) iterations ending at ``trials`` trials."""
    window = WINDOW if window is None else window
    end = next(i for i, r in enumerate(rows) if r["trials"] >= trials)
    return float(np.mean([r[key] for r in rows[max(0, end - window + 1): end + 1]]))


def fmt(m: float, se: float = math.nan) -> str:
    f = (lambda v: f"{v:.4g}" if abs(v) < 1e5 else f"{v:.3g}")
    return f(m) if not math.isfinite(se) else f"{f(m)} ± {f(se)}"


def mean_se(v) -> tuple[float, float]:
    v = np.asarray(v, dtype=float)
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else math.nan


def fresh_returns(testbed: str, rows: list[dict], n: int, run: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The fresh returns of :func:`fresh_check`: the initial policy's, shape (n,), and the last WINDOW policies'
    (n // WINDOW each), concatenated."""
    from isps_ros import testbeds

    tb = testbeds.make(testbed)
    rng = np.random.default_rng([20261215, *run])
    names = sorted((c for c in rows[0] if c.startswith("theta_")), key=lambda c: int(c.split("_")[1]))
    theta = lambda r: np.array([r[c] for c in names])  # noqa: E731
    start = tb.rollout(theta(rows[0]), n, rng).returns
    return start, np.concatenate([tb.rollout(theta(r), n // WINDOW, rng).returns for r in rows[-WINDOW:]])


def fresh_check(testbed: str, rows: list[dict], n: int, run: tuple[int, int]) -> tuple[float, float, float, float]:
    """The same comparison on fresh trials: the initial policy and each of the last WINDOW policies run again.

    A 10-trial first batch can be lucky (acrobot's returns are bimodal: balance, about 0, or
    fall, -400 to -800), so the run's own first batch is a noisy reference.  Here the initial
    policy gets ``n`` fresh trials and each of the last WINDOW policies ``n // WINDOW``;
    generator ``np.random.default_rng([20261215, policy, seed])``.  Returns the fresh means of
    the initial and of the last policies, their difference and its standard error.
    """
    start, end = fresh_returns(testbed, rows, n, run)
    se = math.sqrt(start.var(ddof=1) / start.size + end.var(ddof=1) / end.size)
    return float(start.mean()), float(end.mean()), float(end.mean() - start.mean()), se


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", nargs="+", default=["runs/reproduce"],
                    help="reproduction grid directories; several are pooled (e.g. the grid and its out-of-sample seeds)")
    ap.add_argument("--seed", type=int, nargs="+", help="only the runs of these learner seeds (default all)")
    ap.add_argument("--window", type=int, default=WINDOW,
                    help="iterations averaged for the value at a trial count (default 5; 1: that iteration alone)")
    ap.add_argument("--fresh", type=int, default=500,
                    help="every isps run (not LQR) is checked again on this many fresh trials of its initial "
                         "policy and a fifth as many of each of its last 5 policies (0: no check)")
    a = ap.parse_args(argv)
    runs = load(a.out, a.seed)
    print(wall_times(a.out))
    testbeds = [tb for tb in ("lqr", "cartpole", "mountain_car", "acrobot") if (tb, "isps") in runs]
    for tb in testbeds:
        key = "true_return" if tb == "lqr" else "mean_return"
        algs = ["isps"] + [c for c in COMPARATORS if (tb, c) in runs]
        n = len(runs[(tb, "isps")])
        print(f"\n#### {tb}: mean return at 100 / 200 / 250 / 500 trials ({'closed form; ' if tb == 'lqr' else ''}"
              f"mean ± s.e. over {n} runs of (pool policy, seed))\n")
        head = "| algorithm | initial | " + " | ".join(f"{t} trials" for t in AT)
        if tb == "lqr":
            head += " | " + " | ".join(f"gap to U* at {t}" for t in AT)
        print(head + " |")
        print("|" + "---|" * (2 + len(AT) * (2 if tb == "lqr" else 1)))
        opt = lqr_optimal_return() if tb == "lqr" else None
        for alg in algs:
            r = runs[(tb, alg)]
            cells = [fmt(*mean_se([rows[0][key] for rows in r.values()]))]
            means = []
            for t in AT:
                m, se = mean_se([value(rows, t, key, a.window) for rows in r.values()])
                means.append(m)
                cells.append(fmt(m, se))
            if opt is not None:
                cells += [f"{100 * (opt - m) / abs(opt):.2f}%" for m in means]
            print(f"| {alg} | " + " | ".join(cells) + " |")
        print(f"\npaired at 500 trials, isps - X over the same (initial policy, seed) runs:\n")
        print("| X | isps - X | isps better in |")
        print("|---|---|---|")
        for c in algs[1:]:
            keys = sorted(set(runs[(tb, "isps")]) & set(runs[(tb, c)]))
            d = [value(runs[(tb, "isps")][k], 500, key, a.window) - value(runs[(tb, c)][k], 500, key, a.window) for k in keys]
            m, se = mean_se(d)
            print(f"| {c} | {fmt(m, se)} | {int(np.sum(np.array(d) > 0))}/{len(d)} |")
        worse = []
        for (k, s), rows in sorted(runs[(tb, "isps")].items()):
            first, last = rows[0], rows[-WINDOW:]
            diff = np.mean([r["mean_return"] for r in last]) - first["mean_return"]
            se = math.sqrt(first["return_se"] ** 2 + np.mean([r["return_se"] ** 2 for r in last]) / WINDOW)
            if diff < -2 * se:
                worse.append(f"p{k} s{s}: {first['mean_return']:.4g} -> {np.mean([r['mean_return'] for r in last]):.4g}")
        print(f"\nisps ended below its initial policy (last {WINDOW} iterations vs the first, beyond 2 s.e.) in "
              f"{len(worse)}/{n} runs" + (": " + "; ".join(worse) if worse else ""))
        if a.fresh and tb != "lqr":
            checks = {run: fresh_check(tb, rows, a.fresh, run) for run, rows in sorted(runs[(tb, "isps")].items())}
            below = [f"p{k} s{s}: {c[0]:.4g} -> {c[1]:.4g} ({c[2]:+.3g} ± {c[3]:.2g})"
                     for (k, s), c in checks.items() if c[2] < -2 * c[3]]
            d = np.array([c[2] for c in checks.values()])
            print(f"\non fresh trials ({a.fresh} of the initial policy, {a.fresh // WINDOW} of each of the last {WINDOW} "
                  f"policies; generator [20261215, policy, seed]): last {WINDOW} - initial {fmt(*mean_se(d))}; below "
                  f"beyond 2 s.e. in {len(below)}/{n} runs" + (": " + "; ".join(below) if below else ""))
        print(f"\ncalibration (mean over iterations 2-50 of predicted - realised, per run; mean ± s.e. over runs):\n")
        print("| algorithm | optimism | s.e. of one iteration's realised mean | within 1 s.e. |")
        print("|---|---|---|---|")
        for alg in algs:
            r = runs[(tb, alg)]
            if "predicted" not in next(iter(r.values()))[0]:
                continue
            opt_run = [calibration([x["predicted"] for x in rows], [x["mean_return"] for x in rows])["optimism"]
                       for rows in r.values()]
            m, se = mean_se(opt_run)
            rse = float(np.nanmean([x["return_se"] for rows in r.values() for x in rows]))
            print(f"| {alg} | {fmt(m, se)} | {rse:.3g} | {'yes' if abs(m) <= rse else 'no'} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
