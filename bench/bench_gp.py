"""Benchmark of the GP step's surrogate (``isps_ros.surrogate.PolicyGP``): one fit and one EI maximisation.

``isps``'s global step fits a GP to the past policies' mean returns (L-BFGS-B on the log marginal
likelihood, its gradient by finite differences: thousands of likelihood evaluations per fit) and
maximises the expected improvement over 2,000 random points and 3 L-BFGS-B polishes.  At J = 50
policies of 9 parameters (acrobot) the arrays are small and the wrappers' checks and copies cost
more than the arithmetic, so since session 22 the likelihood loop computes the inputs' differences
once per fit, adds the noise to the kernel's diagonal in place, calls LAPACK's ``potrf`` / ``potrs``
directly, and the EI uses ``scipy.special.ndtr`` instead of ``scipy.stats.norm``.  The first time
column runs the module as it was at ``--before`` (git revision, default 772da01:
``scipy.linalg.cho_factor`` / ``cho_solve``, ``scipy.stats.norm``), loaded from git into the same
process; the two alternate (which goes first alternates too, after one untimed call of each).  Every
fit's hyperparameters and every EI maximum must be the same to the bit (the last column; the
script exits with status 1 where they are not).

    OPENBLAS_NUM_THREADS=1 python bench/bench_gp.py            # J = 10, 25, 50; n = 4 and 9
    OPENBLAS_NUM_THREADS=1 python bench/bench_gp.py --quick    # J = 50, n = 9

Prints a Markdown table; results are copied into docs/benchmarks.md.
"""
from __future__ import annotations

import argparse
import platform
import subprocess
import time
import types
from pathlib import Path

import numpy as np

from isps_ros.surrogate import PolicyGP


def module_at(revision: str) -> types.ModuleType:
    """``isps_ros.surrogate`` as it was at a git revision, as a fresh module."""
    root = Path(__file__).resolve().parent.parent
    text = subprocess.run(["git", "show", f"{revision}:isps_ros/surrogate.py"], cwd=root, check=True,
                          capture_output=True, text=True).stdout
    module = types.ModuleType(f"surrogate_{revision}")
    exec(compile(text, f"{revision}:isps_ros/surrogate.py", "exec"), module.__dict__)
    return module


def problem(J: int, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """J policies X (J, n) uniform in [-1, 1]^n, their mean returns (J,), quadratic plus noise, and standard
    errors (J,)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, (J, n))
    means = -100.0 * np.sum(X ** 2, axis=1) + rng.normal(0.0, 20.0, J)
    return X, means, rng.uniform(5.0, 80.0, J)


def one_step(gp_class: type, X: np.ndarray, means: np.ndarray, sems: np.ndarray, seed: int) -> tuple[float, bytes]:
    """Fit ``gp_class`` (a ``PolicyGP``) to policies X (J, n) with mean returns (J,) and standard errors (J,), and
    maximise its safe EI in the middle half of the box, as ``isps``'s global step does.

    Returns
    -------
    seconds : float
    answer : bytes
        The hyperparameters, the EI's incumbent and the EI maximum (n,), as bytes.
    """
    n = X.shape[1]
    low, high = -np.ones(n), np.ones(n)
    t0 = time.perf_counter()
    gp = gp_class(low, high).fit(X, means, sems, np.random.default_rng(seed))
    x = gp.maximise_ei(np.random.default_rng(seed), box=(low / 2, high / 2), safe=(float(np.min(means)), 2.0))
    dt = time.perf_counter() - t0
    answer = np.r_[gp.lengths, gp.signal, gp.noise, gp.best, x if x is not None else np.full(n, np.nan)]
    return dt, answer.tobytes()


def main(argv=None) -> int:
    """Print the table; returns 1 where an answer differs between the two versions, else 0."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only J = 50, n = 9")
    ap.add_argument("--repeats", type=int, default=5, help="fits per variant and configuration (seeds 0..)")
    ap.add_argument("--before", default="772da01", help="git revision of the code to compare with")
    a = ap.parse_args(argv)
    before = module_at(a.before).PolicyGP
    configs = [(50, 9)] if a.quick else [(J, n) for n in (4, 9) for J in (10, 25, 50)]
    print(f"python {platform.python_version()}, numpy {np.__version__}, median of {a.repeats} fits\n")
    print(f"| J policies | n parameters | {a.before}: s per fit + EI | now: s per fit + EI | ratio | same answers |")
    print("|---|---|---|---|---|---|")
    all_same = True
    for J, n in configs:
        X, means, sems = problem(J, n)
        one_step(before, X, means, sems, 0), one_step(PolicyGP, X, means, sems, 0)  # warm-up, untimed
        times, answers = {before: [], PolicyGP: []}, {before: [], PolicyGP: []}
        for seed in range(a.repeats):  # alternate, so that machine load hits both alike
            for gp_class in ((before, PolicyGP) if seed % 2 == 0 else (PolicyGP, before)):
                t, answer = one_step(gp_class, X, means, sems, seed)
                times[gp_class].append(t)
                answers[gp_class].append(answer)
        same = answers[before] == answers[PolicyGP]
        all_same &= same
        s, f = float(np.median(times[before])), float(np.median(times[PolicyGP]))
        print(f"| {J} | {n} | {s:.3f} | {f:.3f} | {s / f:.2f}x | {'yes' if same else 'NO'} |")
    return 0 if all_same else 1


if __name__ == "__main__":
    raise SystemExit(main())
