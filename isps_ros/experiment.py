"""Sections 7-8 reproduction: learning-curve runs, the grid over them, and their summary.

One *run* is one (testbed, algorithm, initial policy, seed): ``iterations`` iterations
of ``trials_per_iteration`` (M) trials, in process (:func:`isps_ros.runner.run_in_process`,
one vectorised rollout per request, no ROS), starting from entry ``initial_policy`` of
the testbed's Section-7 pool (the same pool for every algorithm).  It is written as

* ``<run_name>.csv``: one row per iteration, i.e. per M trials, for every algorithm
  (CMA-ES runs one trial per candidate; the runner groups its M consecutive trials
  into one iteration, so its row is one generation).  Columns: see :data:`BASE_COLUMNS`.
  The first line is a ``#`` comment with the run name, seeds and config (JSON);
* ``<run_name>.json``: the same metadata plus the wall time and ``final_theta``, the final
  policy the run hands over (the learner's ``recommend`` on the whole memory, what a ROS run
  publishes with ``trials_wanted = 0``; the CSV's last row is the last policy *run*).  The CSV
  holds neither, so the same seed gives byte-identical CSVs.

Both are written atomically (temp file + ``os.replace``), the JSON first, so a CSV that
exists is complete; :func:`run_grid` skips runs whose CSV is complete and whose
recorded config matches (resume).

Seeds: the learner gets ``np.random.default_rng(seed)`` (the search learners do not use
it); the simulator ``sim_seed = 1000 * seed + initial_policy``, the same for every
algorithm (common random numbers across algorithms for one initial policy).

This module never imports rclpy.
"""
from __future__ import annotations

import contextlib
import csv
import dataclasses
import functools
import io
import json
import math
import multiprocessing
import os
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from isps_ros.learners import ALGORITHMS, make_config, spec_for
from isps_ros.testbeds import TESTBEDS, make

#: Columns every run CSV starts with (then ``theta_0..theta_{n-1}``, then the optional ones).
BASE_COLUMNS = ("iteration", "trials", "mean_return", "return_se")
#: Search learners (isps, ours, ps*) add the proposal's estimate and effective sample size.
SEARCH_COLUMNS = ("u_hat", "ess", "predicted")
#: Trial counts at which docs/results.md reports the mean return.
REPORT_TRIALS = (100, 250, 500)


@dataclass
class ExperimentConfig:
    """The Section-7 protocol and the grid of runs (one dataclass; its fields are the CLI flags)."""

    #: testbeds of the grid (paper's appendix names)
    testbeds: list = field(default_factory=lambda: list(TESTBEDS))
    #: registered algorithm names of the grid (Section 8's labels in lower case)
    algorithms: list = field(default_factory=lambda: list(ALGORITHMS))
    #: indices into each testbed's 10-policy Section-7 pool
    initial_policies: list = field(default_factory=lambda: list(range(10)))
    #: iterations per run (Section 7: 50)
    iterations: int = 50
    #: trials per iteration M (Section 8: M = 10)
    trials_per_iteration: int = 10
    #: learner seeds; every (testbed, algorithm, initial policy) runs once per seed (simulator seed 1000 * seed + policy)
    seeds: list = field(default_factory=lambda: [0])
    #: worker processes (the machine has 2 cores)
    workers: int = 2
    #: output directory of the run CSVs, summary.csv, results.md and the figures
    out: str = "runs/reproduce"
    #: learner config overrides applied to every algorithm whose config has the field
    overrides: dict = field(default_factory=dict)
    #: gym_* options (isps_ros.testbeds.gym.GymOptions) applied to the grid's gym:<id> testbeds
    testbed_options: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- one run


def sim_seed_of(seed: int, initial_policy: int) -> int:
    """The simulator seed of a run: ``1000 * seed + initial_policy``."""
    return 1000 * int(seed) + int(initial_policy)


def run_name(testbed: str, algorithm: str, initial_policy: int, seed: int) -> str:
    """CleanRL-style run name carrying testbed, algorithm, initial policy and seed."""
    return f"{testbed}__{algorithm}__p{int(initial_policy)}__s{int(seed)}"


def applicable_overrides(algorithm: str, overrides: dict) -> dict:
    """The subset of ``overrides`` that ``algorithm``'s config has and does not fix."""
    spec = spec_for(algorithm)
    names = {f.name for f in dataclasses.fields(spec.config)}
    return {k: v for k, v in overrides.items() if k in names and k not in spec.switches}


def is_search(algorithm: str) -> bool:
    """True for the search learners (isps, ours, its ablations and ps*), which report u_hat and ess."""
    from isps_ros.search import SearchConfig

    return issubclass(spec_for(algorithm).config, SearchConfig)


def _options_for(testbed: str, testbed_options: dict | None) -> dict:
    """The gym_* options that apply to ``testbed`` (none for the paper's testbeds)."""
    from isps_ros.testbeds import is_gym_name

    return dict(testbed_options or {}) if is_gym_name(testbed) else {}


def testbed_order(testbed: str) -> tuple:
    """Sort key: the paper's testbeds in the paper's order, then gym:<id> testbeds by name."""
    return (TESTBEDS.index(testbed), "") if testbed in TESTBEDS else (len(TESTBEDS), testbed)


def columns_of(testbed: str, algorithm: str, testbed_options: dict | None = None) -> list[str]:
    """The CSV columns of a run."""
    n = len(make(testbed, **_options_for(testbed, testbed_options)).policy.param_names)
    cols = list(BASE_COLUMNS) + [f"theta_{i}" for i in range(n)]
    if is_search(algorithm):
        cols += list(SEARCH_COLUMNS)
    if testbed == "lqr":
        cols.append("true_return")
    cols.append("n_policies")
    return cols


def rows_from_reports(testbed: str, algorithm: str, reports: Sequence) -> list[dict]:
    """CSV rows (dicts) from the runner's iteration reports.

    Parameters
    ----------
    testbed, algorithm : str
    reports : sequence of IterationReport
        As returned by :func:`isps_ros.runner.run_in_process`.

    Returns
    -------
    list of dict
        One per report.  ``trials`` is the cumulative number of trials run; ``return_se``
        the standard error of ``mean_return`` (std of the iteration's returns / sqrt(M)); ``theta_i``
        the policy run at that iteration (the mean of the policies run when there are
        several, i.e. CMA-ES's candidates; ``n_policies`` says how many);
        ``u_hat``/``ess`` are the diagnostics of the proposal that chose this
        iteration's policy (the previous report's ``next_diagnostics``; NaN on
        iteration 1, the initial policy), ``predicted`` the return it predicted for
        it (:attr:`IterationReport.predicted`; ``u_hat`` for ``ours``), to compare with
        ``mean_return``, the realised one; ``true_return`` (LQR) is the closed-form
        expected return of the policy run (the mean over the policies run).
    """
    rows = []
    cumulative = 0
    previous: dict = {}
    search = is_search(algorithm)
    for rep in reports:
        cumulative += len(rep.trials)
        thetas = np.asarray(rep.thetas, dtype=float).reshape(len(rep.thetas), -1)
        R = np.array([t.discounted_return() for t in rep.trials])
        row = {"iteration": int(rep.iteration), "trials": int(cumulative), "mean_return": float(rep.mean_return),
               "return_se": float(np.std(R, ddof=1) / math.sqrt(R.size)) if R.size > 1 else math.nan}
        for i, v in enumerate(thetas.mean(axis=0)):
            row[f"theta_{i}"] = float(v)
        if search:
            row["u_hat"] = float(previous.get("u_hat", math.nan))
            row["ess"] = float(previous.get("ess", math.nan))
            row["predicted"] = float(rep.predicted)
        if testbed == "lqr":
            from isps_ros.testbeds.lqr import lqr_expected_return

            row["true_return"] = float(np.mean([lqr_expected_return(t) for t in thetas]))
        row["n_policies"] = int(len(thetas))
        rows.append(row)
        previous = rep.next_diagnostics
    return rows


@functools.lru_cache(maxsize=None)
def _pool(testbed: str, options_json: str = "{}") -> tuple:
    from isps_ros.testbeds.pool import initial_policy_pool

    pool = initial_policy_pool(testbed, testbed_options=json.loads(options_json))
    return tuple(tuple(float(v) for v in t) for t in pool)


def run_metadata(testbed: str, algorithm: str, initial_policy: int, seed: int, iterations: int,
                 trials_per_iteration: int, overrides: dict | None = None,
                 testbed_options: dict | None = None, initial_theta: Sequence[float] | None = None) -> dict:
    """Everything that determines a run's CSV: names, seeds, theta0, the learner config (and gym_* options).

    ``initial_theta`` replaces pool entry ``initial_policy`` as theta0 (which still sets the
    simulator seed); the run name then says ``ptheta`` instead of ``p<K>``.
    """
    overrides = dict(overrides or {})
    options = _options_for(testbed, testbed_options)
    config = make_config(algorithm, trials_per_iteration=int(trials_per_iteration), **overrides)
    names = list(make(testbed, **options).policy.param_names)
    if initial_theta is not None and len(initial_theta):
        theta0 = tuple(float(v) for v in initial_theta)
        if len(theta0) != len(names) or not all(math.isfinite(v) for v in theta0):
            raise ValueError(f"initial theta for {testbed} needs {len(names)} finite values "
                             f"({', '.join(names)}), got {list(theta0)}")
        name = run_name(testbed, algorithm, initial_policy, seed).replace(f"__p{int(initial_policy)}__", "__ptheta__")
    else:  # the Section-7 pool, drawn once per process
        theta0 = _pool(testbed, json.dumps(options, sort_keys=True))[int(initial_policy)]
        name = run_name(testbed, algorithm, initial_policy, seed)
    meta = {
        "run_name": name,
        "testbed": testbed,
        "algorithm": algorithm,
        "initial_policy": int(initial_policy),
        "theta0": [float(v) for v in theta0],
        "param_names": names,
        "seed": int(seed),
        "sim_seed": sim_seed_of(seed, initial_policy),
        "iterations": int(iterations),
        "trials_per_iteration": int(trials_per_iteration),
        "config": dataclasses.asdict(config),
    }
    if options:
        meta["testbed_options"] = options
    return meta


def run_experiment(testbed: str, algorithm: str, initial_policy: int = 0, seed: int = 0,
                   iterations: int = 50, trials_per_iteration: int = 10,
                   overrides: dict | None = None, testbed_options: dict | None = None,
                   initial_theta: Sequence[float] | None = None) -> tuple[list[dict], dict]:
    """One learning run; returns its CSV rows and its metadata.

    Parameters
    ----------
    testbed, algorithm : str
        Registry names.
    initial_policy : int
        Index into the testbed's Section-7 pool.
    seed : int
        Learner seed; the simulator seed is :func:`sim_seed_of`.
    iterations, trials_per_iteration : int
        Section 7: 50 and M = 10.
    overrides : dict or None
        Learner config fields (e.g. ``{"ess_threshold": 3.0}``).
    testbed_options : dict or None
        ``gym_*`` options of a gym testbed.
    initial_theta : sequence of float or None
        Start here instead of at the pool policy (see :func:`run_metadata`).

    Returns
    -------
    rows : list of dict
        See :func:`rows_from_reports`.
    meta : dict
        See :func:`run_metadata`, plus ``wall_time_s`` and ``final_theta`` (the final policy, shape (n,)).
    """
    from isps_ros.runner import run_in_process

    meta = run_metadata(testbed, algorithm, initial_policy, seed, iterations, trials_per_iteration, overrides,
                        testbed_options, initial_theta)
    config = make_config(algorithm, trials_per_iteration=int(trials_per_iteration), **dict(overrides or {}))
    t0 = time.perf_counter()
    reports = run_in_process(testbed, algorithm, iterations=int(iterations),
                             trials_per_iteration=int(trials_per_iteration), seed=int(seed),
                             sim_seed=meta["sim_seed"], config=config, per_trial=False,
                             initial_policy=int(initial_policy), theta0=meta["theta0"],
                             testbed_options=meta.get("testbed_options"))
    meta["wall_time_s"] = time.perf_counter() - t0
    meta["final_theta"] = [float(v) for v in reports[-1].next_theta]  # the last report's proposal: recommend()
    return rows_from_reports(testbed, algorithm, reports), meta


def _atomic_write(path: Path, text: str) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _comparable(meta: dict) -> dict:
    """The metadata that determines a run (what its CSV records): without what the run measured."""
    return {k: v for k, v in meta.items() if k not in ("wall_time_s", "final_theta")}


def csv_text(rows: list[dict], columns: list[str], meta: dict) -> str:
    """The CSV of a run: a ``#`` comment line with the metadata (JSON), a header, the rows."""
    buf = io.StringIO()
    buf.write("# " + json.dumps(_comparable(meta), sort_keys=True) + "\n")
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    return buf.getvalue()


def write_run(path: Path, rows: list[dict], meta: dict) -> None:
    """Write ``<path>`` (CSV) and its sidecar ``<path>.json``, each atomically, JSON first."""
    path = Path(path)
    _atomic_write(path.with_suffix(".json"), json.dumps(meta, indent=1, sort_keys=True) + "\n")
    _atomic_write(path, csv_text(rows, columns_of(meta["testbed"], meta["algorithm"], meta.get("testbed_options")),
                                 meta))


def read_run(path: Path) -> tuple[list[dict], dict]:
    """Rows (numbers as float, ``iteration``/``trials`` as int) and metadata of a run CSV."""
    with open(path) as f:
        first = f.readline()
        meta = json.loads(first[2:]) if first.startswith("# ") else {}
        rows = []
        for r in csv.DictReader(f):
            row = {k: float(v) for k, v in r.items()}
            row["iteration"], row["trials"] = int(row["iteration"]), int(row["trials"])
            rows.append(row)
    return rows, meta


def is_complete(path: Path, meta: dict) -> bool:
    """True if the run CSV exists, records the same metadata and has every iteration."""
    path = Path(path)
    if not path.exists():
        return False
    try:
        rows, recorded = read_run(path)
    except (ValueError, OSError, json.JSONDecodeError):
        return False
    same = json.dumps(recorded, sort_keys=True) == json.dumps(_comparable(meta), sort_keys=True)
    return same and len(rows) == meta["iterations"]


# --------------------------------------------------------------------------- the grid


def grid_tasks(cfg: ExperimentConfig) -> list[tuple]:
    """(testbed, algorithm, initial_policy, seed) of every run of the grid, in a fixed order."""
    return [(tb, alg, int(k), int(s)) for tb in cfg.testbeds for alg in cfg.algorithms for s in cfg.seeds
            for k in cfg.initial_policies]


def scouts_first(tasks: list[tuple]) -> list[tuple]:
    """``tasks`` reordered so the first run of every (testbed, algorithm) comes first.

    The ETA estimates a run by the finished runs of its (testbed, algorithm); run one of
    each early and the ETA is right from then on (acrobot's search runs cost 100 times
    LQR's), and the most expensive runs do not all wait for the end.
    """
    seen, first, rest = set(), [], []
    for a in tasks:
        (rest if (a[0], a[1]) in seen else first).append(a)
        seen.add((a[0], a[1]))
    return first + rest


def _task(args: tuple) -> tuple[str, float]:
    testbed, algorithm, k, seed, iterations, m, overrides, out, options = args
    rows, meta = run_experiment(testbed, algorithm, k, seed, iterations, m, overrides, options)
    write_run(Path(out) / f"{meta['run_name']}.csv", rows, meta)
    return meta["run_name"], meta["wall_time_s"]


def format_progress(done: int, total: int, elapsed: float, eta: float, name: str = "") -> str:
    """One progress line: ``[done/total] pct  elapsed  ETA  name``."""
    def hms(s: float) -> str:
        s = max(0, int(round(s)))
        return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"

    pct = 100.0 * done / total if total else 100.0
    return f"[{done}/{total}] {pct:5.1f}%  elapsed {hms(elapsed)}  ETA {hms(eta)}  {name}".rstrip()


def _exit_with_parent(parent: int, period: float = 0.5) -> None:
    """Worker initializer: a daemon thread that ends the worker once its parent ``parent`` (a pid) is gone.

    A parent stopped by SIGTERM or SIGKILL runs no clean-up, and its spawned workers would go on
    with the queued runs; the run a worker leaves half-written is not complete, and the grid reruns it.
    """
    def watch():
        while os.getppid() == parent:
            time.sleep(period)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="exit-with-parent").start()


#: environment variables that cap a BLAS library's threads
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def worker_pool(workers: int):
    """A pool of ``workers`` fresh processes with one BLAS thread each (a context manager).

    The workers already fill the cores; a BLAS that also threads its larger products
    (OpenBLAS does for the policies' means) puts twice as many busy threads as cores,
    which measured 1.5x slower on acrobot with 2 workers.  The cap is an environment
    variable read when numpy loads, so the workers are spawned, not forked, while it
    is set (variables the user set are left alone; all are restored afterwards).  A worker
    ends itself once this process is gone (:func:`_exit_with_parent`).
    """
    saved = {k: os.environ.get(k) for k in BLAS_THREAD_VARIABLES}
    for k in BLAS_THREAD_VARIABLES:
        os.environ.setdefault(k, "1")
    try:
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_exit_with_parent, initargs=(os.getpid(),)) as pool:
            yield pool
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def run_grid(cfg: ExperimentConfig, log: Callable[[str], None] | None = None) -> dict:
    """Run every run of the grid not already complete in ``cfg.out``, on ``cfg.workers`` processes.

    Progress (one line per finished run, with an ETA) goes to ``log`` (default: stderr).
    The ETA is the mean wall time of the finished runs of the same (testbed, algorithm)
    -- or of all finished runs -- summed over the remaining runs, divided by the workers;
    one run of every (testbed, algorithm) goes first (:func:`scouts_first`) so that
    estimate exists early.  The workers are spawned with one BLAS thread each
    (:func:`worker_pool`; with ``workers`` 1 too, so a run's CSV does not depend on the
    number of workers), so a script calling this needs the usual
    ``if __name__ == "__main__":`` guard.

    Returns
    -------
    dict
        ``{"ran": [...], "skipped": [...], "wall_time_s": float}``.
    """
    log = log or (lambda s: print(s, file=sys.stderr, flush=True))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    todo, skipped = [], []
    for tb, alg, k, seed in grid_tasks(cfg):
        ov = applicable_overrides(alg, cfg.overrides)
        meta = run_metadata(tb, alg, k, seed, cfg.iterations, cfg.trials_per_iteration, ov, cfg.testbed_options)
        if is_complete(out / f"{meta['run_name']}.csv", meta):
            skipped.append(meta["run_name"])
        else:
            todo.append((tb, alg, k, seed, cfg.iterations, cfg.trials_per_iteration, ov, str(out),
                         cfg.testbed_options))
    todo = scouts_first(todo)
    log(f"grid: {len(todo) + len(skipped)} runs, {len(skipped)} already complete in {out}, "
        f"{len(todo)} to run on {cfg.workers} worker(s)")
    t0 = time.perf_counter()
    times: dict[tuple, list[float]] = {}
    ran = []

    def eta(remaining: list[tuple]) -> float:
        all_t = [t for ts in times.values() for t in ts]
        if not all_t:
            return float("nan")
        mean_all = float(np.mean(all_t))
        est = sum(float(np.mean(times[(a[0], a[1])])) if (a[0], a[1]) in times else mean_all for a in remaining)
        return est / max(1, cfg.workers)

    pending = {}
    if todo:
        # even one worker is a spawned process with one BLAS thread: a threaded BLAS sums in another
        # order, and over 50 iterations that changes a run (cartpole isps policy 5 seed 0 from iteration 17)
        with worker_pool(max(1, cfg.workers)) as ex:
            for a in todo:
                pending[ex.submit(_task, a)] = a
            left = list(todo)
            for fut in as_completed(pending):
                a = pending[fut]
                name, dt = fut.result()
                left.remove(a)
                times.setdefault((a[0], a[1]), []).append(dt)
                ran.append(name)
                e = eta(left)
                log(format_progress(len(ran), len(todo), time.perf_counter() - t0,
                                    0.0 if not left else e, name))
    wall = time.perf_counter() - t0
    log(f"grid: done, {len(ran)} runs in {wall:.1f} s")
    return {"ran": ran, "skipped": skipped, "wall_time_s": wall}


# --------------------------------------------------------------------------- summary


def load_runs(out: Path | str, cfg: ExperimentConfig | None = None) -> dict:
    """Every run CSV under ``out`` (or only the grid's), by (testbed, algorithm): a list of rows lists."""
    out = Path(out)
    runs: dict[tuple, list] = {}
    if cfg is not None:
        paths = [out / f"{run_name(tb, alg, k, s)}.csv" for tb, alg, k, s in grid_tasks(cfg)]
        paths = [p for p in paths if p.exists()]
    else:
        paths = sorted(out.glob("*__*__p*__s*.csv"))
    for p in paths:
        rows, meta = read_run(p)
        runs.setdefault((meta["testbed"], meta["algorithm"]), []).append(rows)
    return runs


def summarise(runs: dict) -> list[dict]:
    """Per (testbed, algorithm, iteration): mean, standard error and median over the runs.

    ``stderr`` is ``std(ddof=1) / sqrt(n_runs)`` over the initial policies (NaN for one run).
    For LQR, also ``true_mean``/``true_stderr`` of the closed-form return of the policy run.
    """
    out = []
    for (tb, alg), lists in sorted(runs.items(), key=lambda kv: (testbed_order(kv[0][0]), list(ALGORITHMS).index(kv[0][1]))):
        n_it = min(len(r) for r in lists)
        for i in range(n_it):
            vals = np.array([r[i]["mean_return"] for r in lists])
            n = len(vals)
            row = {"testbed": tb, "algorithm": alg, "iteration": lists[0][i]["iteration"],
                   "trials": lists[0][i]["trials"], "n_runs": n, "mean": float(vals.mean()),
                   "stderr": float(vals.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan,
                   "median": float(np.median(vals))}
            if "true_return" in lists[0][i]:
                tv = np.array([r[i]["true_return"] for r in lists])
                row["true_mean"] = float(tv.mean())
                row["true_stderr"] = float(tv.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
                row["true_median"] = float(np.median(tv))
            else:
                row["true_mean"] = row["true_stderr"] = row["true_median"] = math.nan
            out.append(row)
    return out


def calibration_summary(runs: dict) -> list[dict]:
    """Per (testbed, algorithm) with predictions: how far the predictions were from the realised returns.

    For each run, its optimism is the mean over iterations 2.. of ``predicted -
    mean_return`` (:func:`isps_ros.session.calibration`).  Returned per (testbed,
    algorithm): ``optimism`` (mean over runs), ``optimism_se`` (its standard error over
    runs), ``return_se`` (the mean standard error of one iteration's realised mean
    return) and ``n_runs``.  Algorithms without a ``predicted`` column are left out.
    """
    from isps_ros.session import calibration

    out = []
    for (tb, alg), lists in sorted(runs.items(), key=lambda kv: (testbed_order(kv[0][0]), list(ALGORITHMS).index(kv[0][1]))):
        if "predicted" not in lists[0][0]:
            continue
        per_run = [calibration([r["predicted"] for r in rows], [r["mean_return"] for r in rows])["optimism"]
                   for rows in lists]
        per_run = np.array([v for v in per_run if math.isfinite(v)])
        se = np.array([r["return_se"] for rows in lists for r in rows if math.isfinite(r.get("return_se", math.nan))])
        n = per_run.size
        out.append({"testbed": tb, "algorithm": alg, "n_runs": n,
                    "optimism": float(per_run.mean()) if n else math.nan,
                    "optimism_se": float(per_run.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan,
                    "return_se": float(se.mean()) if se.size else math.nan})
    return out


def calibration_table(rows: list[dict]) -> str:
    """Markdown table of :func:`calibration_summary`."""
    lines = ["| testbed | algorithm | runs | optimism: mean of predicted - realised (± s.e. over runs) | "
             "s.e. of one iteration's realised mean | within 1 s.e. |", "|---|---|---|---|---|---|"]
    for r in rows:
        ok = "yes" if abs(r["optimism"]) <= r["return_se"] else "no"
        lines.append(f"| {r['testbed']} | {r['algorithm']} | {r['n_runs']} | {_fmt(r['optimism'], r['optimism_se'])} | "
                     f"{_fmt(r['return_se'], math.nan)} | {ok} |")
    return "\n".join(lines) + "\n"


SUMMARY_COLUMNS = ("testbed", "algorithm", "iteration", "trials", "n_runs", "mean", "stderr", "median",
                   "true_mean", "true_stderr", "true_median")


def write_summary(path: Path, summary: list[dict]) -> None:
    """The aggregated curves as one compact CSV (what docs/figures/summary.csv holds)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=SUMMARY_COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in summary:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    _atomic_write(Path(path), buf.getvalue())


def read_summary(path: Path) -> list[dict]:
    """Rows of :func:`write_summary`'s CSV."""
    with open(path) as f:
        rows = []
        for r in csv.DictReader(f):
            row = dict(r)
            for k in SUMMARY_COLUMNS[2:]:
                row[k] = float(row[k]) if row[k] not in ("", "nan") else math.nan
            row["iteration"], row["trials"], row["n_runs"] = int(row["iteration"]), int(row["trials"]), int(row["n_runs"])
            rows.append(row)
    return rows


def _fmt(mean: float, se: float) -> str:
    if not math.isfinite(mean):
        return "–"
    def f(v):
        return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.3g}"
    return f(mean) if not math.isfinite(se) else f"{f(mean)} ± {f(se)}"


def results_tables(summary: list[dict], at: Iterable[int] = REPORT_TRIALS) -> str:
    """Markdown tables (one per testbed): mean return ± standard error at ``at`` trials.

    For LQR, a second block gives the closed-form expected return of the policy run and
    its gap to the optimum of the policy class (``lqr_optimal_return``).
    """
    at = list(at)
    lines = []
    by = {}
    for r in summary:
        by.setdefault(r["testbed"], {}).setdefault(r["algorithm"], {})[r["trials"]] = r
    for tb in sorted(by, key=testbed_order):
        algs = by[tb]
        n_runs = sorted({r["n_runs"] for a in algs.values() for r in a.values()})
        lines.append(f"### {tb} (mean return ± s.e. over {'/'.join(map(str, n_runs))} initial policies)\n")
        head = "| algorithm | initial (10 trials) | " + " | ".join(f"{t} trials" for t in at) + " |"
        lines += [head, "|" + "---|" * (2 + len(at))]
        for alg, pts in algs.items():
            first = pts[min(pts)]
            cells = [_fmt(first["mean"], first["stderr"])]
            cells += [_fmt(pts[t]["mean"], pts[t]["stderr"]) if t in pts else "–" for t in at]
            lines.append(f"| {alg} | " + " | ".join(cells) + " |")
        lines.append("")
        if tb == "lqr":
            from isps_ros.testbeds.lqr import lqr_optimal_return

            opt = lqr_optimal_return()
            lines.append(f"LQR, closed-form expected return of the policy run (mean ± s.e.; median) and mean gap "
                         f"to the optimum of the policy class, U* = {opt:.5g}:\n")
            lines += ["| algorithm | " + " | ".join(f"U at {t} | gap at {t}" for t in at) + " |",
                      "|" + "---|" * (1 + 2 * len(at))]
            for alg, pts in algs.items():
                cells = []
                for t in at:
                    if t in pts and math.isfinite(pts[t]["true_mean"]):
                        p = pts[t]
                        cells += [f"{_fmt(p['true_mean'], p['true_stderr'])}; {p['true_median']:.4g}",
                                  f"{opt - p['true_mean']:.3g}"]
                    else:
                        cells += ["–", "–"]
                lines.append(f"| {alg} | " + " | ".join(cells) + " |")
            lines.append("")
    return "\n".join(lines)


def reproduce(cfg: ExperimentConfig, figures: str | None = None, log: Callable[[str], None] | None = None,
              run: bool = True) -> dict:
    """Grid + summary.csv + results.md (tables) + figures in ``figures`` (default ``cfg.out``).

    The summary, tables and figures cover every run CSV in ``cfg.out``, not only this
    grid's, so several grids run into one directory (e.g. all algorithms on three
    testbeds, a subset on acrobot) give one set of outputs.  Keep runs of other
    protocols (iterations, overrides) in other directories.  With ``run`` False nothing
    is run: the outputs summarise the CSVs already there (a grid assembled from several
    directories, or runs whose config header predates options added since, which
    :func:`is_complete` counts as stale).  Raises FileNotFoundError where ``cfg.out`` then
    holds no run CSV (``<testbed>__<algorithm>__p<K>__s<seed>.csv``).
    """
    from isps_ros import plots

    info = run_grid(cfg, log) if run else {"ran": [], "skipped": []}
    runs = load_runs(cfg.out)  # every run in OUT: grids run one after another into OUT add up
    if not runs:
        raise FileNotFoundError(f"no run CSVs in {cfg.out} to summarise")
    summary = summarise(runs)
    fig_dir = Path(figures or cfg.out)
    write_summary(fig_dir / "summary.csv", summary)
    calib = calibration_table(calibration_summary(runs))
    _atomic_write(Path(cfg.out) / "results.md", results_tables(summary) + "\n### calibration\n\n" + calib)
    info["figures"] = [str(p) for p in plots.plot_all(summary, fig_dir)]
    info["summary"] = str(fig_dir / "summary.csv")
    info["results"] = str(Path(cfg.out) / "results.md")
    return info


#: The ``--quick`` smoke grid: the whole pipeline in well under three minutes.
QUICK = dict(testbeds=["lqr", "cartpole"], algorithms=["ours", "ps", "gp"], initial_policies=[0, 1], iterations=10)


__all__ = ["BASE_COLUMNS", "ExperimentConfig", "QUICK", "REPORT_TRIALS", "columns_of", "format_progress",
           "grid_tasks", "is_complete", "load_runs", "read_run", "read_summary", "reproduce", "results_tables",
           "rows_from_reports", "run_experiment", "calibration_summary", "calibration_table", "run_grid", "run_metadata", "run_name", "sim_seed_of",
           "summarise", "write_run", "write_summary"]
