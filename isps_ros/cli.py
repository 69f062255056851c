"""The ``isps`` command line: one subcommand per function, registered on one subparsers object.

    isps evaluate --testbed cartpole --theta 1 2 25 4 0.5 --trials 100 --seed 0 [--json]
    isps offline --bag run.mcap [--bag more.mcap] [--algorithm isps] [--ess-threshold 3] [--json]
    isps experiment --testbed lqr [--algorithm isps] [--initial-policy 0 | --initial-theta V ...] --seed 0 --csv run.csv
    isps reproduce [--quick] [--testbed ...] [--algorithm ...] [--initial-policy 0-9] [--out DIR]
    isps bag repair IN [OUT]      (a cut-off bag rewritten as a complete MCAP, like ros2 bag reindex)
    isps bag info FILE

To add a subcommand, write ``add_<name>_parser(subparsers)`` that registers its
arguments and sets ``func=<handler>``, and append it to :data:`SUBCOMMANDS`.  A
handler takes ``(args, parser)`` and returns the exit status.

This module never imports rclpy.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Callable

import numpy as np

from isps_ros.testbeds import TESTBEDS, check_name, make, testbed_options


def evaluate(testbed: str, theta: np.ndarray, trials: int, seed: int, options: dict | None = None) -> dict:
    """Mean return and its standard error of ``trials`` seeded trials at ``theta``.

    Returns
    -------
    dict
        ``{"mean_return": float, "stderr": float or None, "trials": int}``; the
        standard error is ``std(ddof=1) / sqrt(trials)``, None for a single trial.
    """
    tb = make(testbed, **(options or {}))
    R = tb.rollout(np.asarray(theta, dtype=float), trials, np.random.default_rng(seed)).returns
    stderr = float(R.std(ddof=1) / math.sqrt(trials)) if trials > 1 else None
    return {"mean_return": float(R.mean()), "stderr": stderr, "trials": int(trials)}


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _testbed_name(text: str) -> str:
    try:
        return check_name(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_gym_flags(p: argparse.ArgumentParser) -> None:
    """``--gym-horizon``, ``--gym-policy``, ... : the GymOptions fields (for gym:<id> testbeds)."""
    from isps_ros.run_config import options_of
    from isps_ros.testbeds.gym import GymOptions

    g = p.add_argument_group("gym testbed options", "for --testbed gym:<Gymnasium id> (isps_ros/testbeds/gym.py)")
    for opt in options_of(GymOptions):
        flag = f"--{opt.name.replace('_', '-')}"
        if opt.kind is list:
            g.add_argument(flag, dest=opt.name, type=float, nargs="+", default=[], metavar="F",
                           help=opt.doc.replace("%", "%%"))
        else:
            g.add_argument(flag, dest=opt.name, type=opt.kind, default=opt.default,
                           metavar=opt.kind.__name__.upper(), help=opt.doc.replace("%", "%%"))


def gym_options(args: argparse.Namespace, testbed: str) -> dict:
    """The gym_* flags as ``make`` keyword arguments (ValueError if set for a paper testbed)."""
    return testbed_options(testbed, vars(args))


def _run_evaluate(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    try:
        options = gym_options(args, args.testbed)
        tb = make(args.testbed, **options)
    except ValueError as exc:
        parser.error(str(exc))
    names = tb.policy.param_names
    if len(args.theta) != len(names):
        parser.error(
            f"--theta for {args.testbed} needs {len(names)} values ({' '.join(names)}), got {len(args.theta)}"
        )
    if not all(math.isfinite(v) for v in args.theta):
        parser.error("--theta values must be finite")
    result = evaluate(args.testbed, np.array(args.theta), args.trials, args.seed, options)
    if args.json:
        print(json.dumps(result))
    else:
        se = "n/a" if result["stderr"] is None else f"{result['stderr']:.6g}"
        print(f"{args.testbed}: mean return {result['mean_return']:.6g} +- {se} (standard error, "
              f"{args.trials} trials, seed {args.seed})")
    return 0


def add_evaluate_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``isps evaluate``: run trials of one policy and report the mean return."""
    p = subparsers.add_parser(
        "evaluate",
        help="run trials of one policy on a testbed and print the mean return",
        description="Run seeded trials of the policy theta (in the paper's parameterisation) "
        "on a testbed; print the mean return and its standard error.",
    )
    p.add_argument("--testbed", required=True, type=_testbed_name, metavar="TESTBED",
                   help=f"{', '.join(TESTBEDS)} or gym:<Gymnasium id>")
    p.add_argument("--theta", required=True, nargs="+", type=float, metavar="T",
                   help="policy parameters: lqr K1 K2; cartpole K1..K4 sigma; "
                   "mountain_car K1 K2 sigma; acrobot K1..K8 sigma; gym: see docs/testbeds.md")
    p.add_argument("--trials", type=_positive_int, default=10, help="number of trials (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random generator (default 0)")
    p.add_argument("--json", action="store_true",
                   help='print {"mean_return": ..., "stderr": ..., "trials": N} only')
    add_gym_flags(p)
    p.set_defaults(func=_run_evaluate, subparser=p)
    return p


def _bool(text: str) -> bool:
    t = text.strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _config_options() -> dict:
    """Every field of every registered learner config, by name (the CLI flags)."""
    from isps_ros.learners import ALGORITHMS
    from isps_ros.run_config import options_of

    out: dict = {}
    for spec in ALGORITHMS.values():
        for opt in options_of(spec.config):
            out.setdefault(opt.name, opt)
    return out


def add_config_flags(p: argparse.ArgumentParser, exclude: tuple = ()) -> None:
    """One ``--<field>`` flag per learner config field (only the chosen algorithm's are accepted).

    Fields in ``exclude`` are left out (the caller has its own flag for them).
    """
    g = p.add_argument_group("learner options", "fields of the chosen algorithm's config dataclass "
                             "(defaults: that algorithm's; see isps_ros/learners)")
    for name, opt in _config_options().items():
        if name in exclude:
            continue
        kind = {bool: _bool, int: int, float: float, str: str}.get(opt.kind, str)
        g.add_argument(f"--{name.replace('_', '-')}", dest=f"cfg_{name}", type=kind, default=argparse.SUPPRESS,
                       metavar=opt.kind.__name__.upper(), help=opt.doc.replace("%", "%%"))


def config_overrides(args: argparse.Namespace) -> dict:
    """The learner config values given on the command line."""
    return {k[4:]: v for k, v in vars(args).items() if k.startswith("cfg_")}


def offline(bags: list[str], algorithm: str = "isps", seed: int = 0, testbed_options: dict | None = None,
            **overrides) -> dict:
    """Learn from recorded bags alone: the learner's final policy (``Learner.recommend``) from their trials.

    ``testbed_options`` (the ``gym_*`` options of a gym testbed) default to those the
    first bag recorded.

    Returns
    -------
    dict
        ``testbed``, ``algorithm``, ``trials``, ``param_names``, ``theta``, ``u_hat``,
        ``ess``, ``n_trials`` (trials the learner would run there), ``diagnostics``, ``bags``
        (one line per bag: complete or how many trials were recovered).

    Raises
    ------
    ValueError
        Bags of different testbeds, an unknown algorithm or option, a bad value.
    isps_ros.bag.BagError, isps_ros.bag.MissingBagError
    """
    from isps_ros import bag as bagmod
    from isps_ros.learners import make_config
    from isps_ros.run_config import RunConfig
    from isps_ros.session import LearnerSession

    contents = [bagmod.read_bag(b) for b in bags]
    testbeds = {c.testbed for c in contents}
    if len(testbeds) != 1 or None in testbeds:
        raise ValueError(f"the bags are for testbeds {sorted(map(str, testbeds))}; offline learning needs one testbed")
    testbed = testbeds.pop()
    if not any(c.trials for c in contents):
        raise ValueError("the bags hold no trials")
    config = make_config(algorithm, **overrides)
    options = testbed_options or contents[0].testbed_options
    session = LearnerSession(RunConfig(testbed=testbed, algorithm=algorithm, iterations=1, seed=seed, **options),
                             config)
    lines = session.restore(contents)
    prop = session.learner.recommend(session.memory)
    d = prop.diagnostics
    return {
        "testbed": testbed,
        "algorithm": algorithm,
        "trials": session.memory.n_trials,
        "param_names": list(session.param_names),
        "theta": [float(v) for v in prop.theta],
        "u_hat": float(d["u_hat"]) if "u_hat" in d else None,
        "ess": float(d["ess"]) if "ess" in d else None,
        "n_trials": int(prop.n_trials),
        "diagnostics": {k: float(v) for k, v in d.items() if isinstance(v, (int, float))},
        "bags": lines,
    }


def _run_offline(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from isps_ros import bag as bagmod

    try:
        given = {k: v for k, v in vars(args).items() if k.startswith("gym_") and v not in ([], "", 0)}
        result = offline(args.bag, args.algorithm, args.seed, given, **config_overrides(args))
    except (ValueError, bagmod.BagError, FileNotFoundError) as exc:
        print(f"isps offline: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
        return 0
    for line in result["bags"]:
        print(line)
    theta = "  ".join(f"{n}={v:.6g}" for n, v in zip(result["param_names"], result["theta"]))
    u = "n/a" if result["u_hat"] is None else f"{result['u_hat']:.6g}"
    e = "n/a" if result["ess"] is None else f"{result['ess']:.4g}"
    print(f"{result['testbed']} / {result['algorithm']} from {result['trials']} trials: best theta  {theta}")
    print(f"U_hat {u}   ESS {e}")
    return 0


def add_offline_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``isps offline``: learn from bags alone (no simulator)."""
    from isps_ros.learners import ALGORITHMS

    p = subparsers.add_parser(
        "offline",
        help="learn from recorded bags alone and print the learner's best theta, U_hat and ESS",
        description="Load every trial of the given MCAP bags (cut-off bags are recovered) into the "
        "trial memory and print the chosen learner's proposal: its theta, U_hat and ESS.",
    )
    p.add_argument("--bag", required=True, action="append", metavar="FILE",
                   help="an MCAP bag recorded by the learner node (repeat for several)")
    p.add_argument("--algorithm", default="isps", choices=list(ALGORITHMS), help="registered learner (default isps)")
    p.add_argument("--seed", type=int, default=0, help="learner seed (default 0; the search learners ignore it)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    add_config_flags(p)
    add_gym_flags(p)
    p.set_defaults(func=_run_offline, subparser=p)
    return p


def _int_list(values: list[str]) -> list[int]:
    """``["0-9"]`` or ``["0", "2", "5-7"]`` -> list of ints (ranges inclusive)."""
    out: list[int] = []
    for v in values:
        for part in str(v).split(","):
            if "-" in part.strip()[1:]:
                a, b = part.split("-", 1)
                out += list(range(int(a), int(b) + 1))
            elif part.strip():
                out.append(int(part))
    return out


def _experiment_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--iterations", type=_positive_int, default=50, help="iterations per run (Section 7: 50)")
    p.add_argument("--trials-per-iteration", type=_positive_int, default=10, help="trials per iteration M (default 10)")
    p.add_argument("--seed", type=int, default=0,
                   help="learner seed (default 0); the simulator seed is 1000*seed + initial policy")
    add_config_flags(p, exclude=("trials_per_iteration",))


def _run_experiment(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from pathlib import Path

    from isps_ros import experiment as ex

    if not 0 <= args.initial_policy < 10:
        parser.error("--initial-policy must index the 10-policy pool (0..9)")
    try:
        rows, meta = ex.run_experiment(args.testbed, args.algorithm, args.initial_policy, args.seed,
                                       args.iterations, args.trials_per_iteration, config_overrides(args),
                                       gym_options(args, args.testbed), initial_theta=args.initial_theta)
    except ValueError as exc:
        print(f"isps experiment: error: {exc}", file=sys.stderr)
        return 2
    path = Path(args.csv or f"runs/{meta['run_name']}.csv")
    ex.write_run(path, rows, meta)
    last = rows[-1]
    print(f"{meta['run_name']}: {len(rows)} iterations, {last['trials']} trials, mean return "
          f"{rows[0]['mean_return']:.6g} -> {last['mean_return']:.6g} in {meta['wall_time_s']:.2f} s; "
          f"wrote {path} and {path.with_suffix('.json')}")
    return 0


def add_experiment_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``isps experiment``: one in-process learning run (Section 7) to a CSV."""
    from isps_ros.learners import ALGORITHMS

    p = subparsers.add_parser(
        "experiment",
        help="one in-process learning run (no DDS) from a pool policy; one CSV row per iteration",
        description="Run ITERATIONS iterations of M trials of one algorithm on one testbed from entry K of "
        "its Section-7 initial-policy pool, in process.  Writes FILE (columns iteration, trials, "
        "mean_return, theta_i, u_hat/ess for the search learners, true_return on LQR; a # line with "
        "the seeds and config) and FILE's .json sidecar.",
    )
    p.add_argument("--testbed", required=True, type=_testbed_name, metavar="TESTBED",
                   help=f"{', '.join(TESTBEDS)} or gym:<Gymnasium id>")
    p.add_argument("--algorithm", default="isps", choices=list(ALGORITHMS), help="registered learner (default isps)")
    p.add_argument("--initial-policy", type=int, default=0, metavar="K", help="index into the pool, 0..9 (default 0)")
    p.add_argument("--initial-theta", type=float, nargs="+", metavar="V",
                   help="start from this theta (the paper's parameterisation) instead of pool policy K; "
                   "K still sets the simulator seed")
    p.add_argument("--csv", default="", metavar="FILE",
                   help="output CSV (default runs/<testbed>__<algorithm>__p<K>__s<seed>.csv; ptheta with --initial-theta)")
    _experiment_common(p)
    add_gym_flags(p)
    p.set_defaults(func=_run_experiment, subparser=p)
    return p


def _run_reproduce(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    import time

    from isps_ros import experiment as ex
    from isps_ros.learners import ALGORITHMS

    kw = dict(ex.QUICK) if args.quick else {}
    for name in ("testbeds", "algorithms"):
        if getattr(args, name):
            kw[name] = list(getattr(args, name))
    if args.initial_policy:
        kw["initial_policies"] = _int_list(args.initial_policy)
    if args.iterations is not None:
        kw["iterations"] = args.iterations
    bad = [a for a in kw.get("algorithms", []) if a not in ALGORITHMS]
    if bad:
        parser.error(f"unknown algorithm(s) {bad}; choose from {', '.join(ALGORITHMS)}")
    if any(not 0 <= k < 10 for k in kw.get("initial_policies", [])):
        parser.error("--initial-policy values must index the 10-policy pool (0..9)")
    try:
        import matplotlib  # noqa: F401 - the figures need it; say so before hours of runs
    except ImportError:
        print("isps reproduce: error: the figures need matplotlib, which is not installed "
              "(pip install matplotlib, or pip install 'isps_ros[experiments]')", file=sys.stderr)
        return 2
    out = args.out or ("runs/quick" if args.quick else "runs/reproduce")
    from isps_ros.testbeds import GYM_OPTIONS, is_gym_name

    options = {k: getattr(args, k) for k in GYM_OPTIONS}  # applied to the grid's gym:<id> testbeds only
    if not any(is_gym_name(tb) for tb in kw.get("testbeds", TESTBEDS)):
        try:
            testbed_options("lqr", options)
        except ValueError as exc:
            parser.error(f"{exc} (give a gym:<id> testbed in --testbed)")
        options = {}
    cfg = ex.ExperimentConfig(**kw, trials_per_iteration=args.trials_per_iteration, seeds=list(args.seed),
                              workers=args.workers, out=out, overrides=config_overrides(args),
                              testbed_options=options)
    t0 = time.perf_counter()
    try:
        info = ex.reproduce(cfg, figures=args.figures or None, run=not args.no_run)
    except FileNotFoundError as exc:
        print(f"isps reproduce: error: {exc}", file=sys.stderr)
        return 2
    print(f"reproduce: {len(info['ran'])} runs ran, {len(info['skipped'])} skipped (complete); "
          f"wall time {time.perf_counter() - t0:.1f} s")
    print(f"reproduce: runs in {out}; summary {info['summary']}; tables {info['results']}; "
          f"{len(info['figures'])} figures in {args.figures or out}")
    return 0


def add_reproduce_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``isps reproduce``: the Section 7-8 grid, its summary, tables and figures."""
    p = subparsers.add_parser(
        "reproduce",
        help="the Section 7-8 grid of runs (2 workers, resumable) + summary.csv, results.md and Figures 2-3",
        description="Run every (testbed, algorithm, initial policy) of the grid not already complete in OUT "
        "(in parallel, with progress and an ETA; finished runs are skipped), then write OUT/results.md "
        "(tables at 100/250/500 trials), FIGURES/summary.csv and the figure PNGs to FIGURES.",
    )
    p.add_argument("--quick", action="store_true",
                   help="smoke grid: lqr+cartpole, ours/ps/gp, policies 0-1, 10 iterations (out runs/quick)")
    p.add_argument("--testbed", dest="testbeds", nargs="+", type=_testbed_name, metavar="TESTBED",
                   help=f"testbeds (default the paper's four: {', '.join(TESTBEDS)}); gym:<Gymnasium id> too")
    p.add_argument("--algorithm", dest="algorithms", nargs="+", metavar="A", help="algorithms (default: every registered one)")
    p.add_argument("--initial-policy", nargs="+", metavar="K", help="pool indices, e.g. 0-9 or 0 3 5 (default 0-9)")
    p.add_argument("--iterations", type=_positive_int, default=None, help="iterations per run (default 50)")
    p.add_argument("--trials-per-iteration", type=_positive_int, default=10, help="trials per iteration M (default 10)")
    p.add_argument("--seed", type=int, nargs="+", default=[0],
                   help="learner seeds; each run of the grid runs once per seed (default 0)")
    p.add_argument("--workers", type=_positive_int, default=2, help="worker processes (default 2)")
    p.add_argument("--out", default="", help="directory of the run CSVs and results.md (default runs/reproduce)")
    p.add_argument("--figures", default="", help="directory of the PNGs and summary.csv (default: OUT)")
    p.add_argument("--no-run", action="store_true",
                   help="run nothing: write summary.csv, results.md and the figures from the run CSVs already in OUT")
    add_config_flags(p, exclude=("trials_per_iteration",))
    add_gym_flags(p)
    p.set_defaults(func=_run_reproduce, subparser=p)
    return p

def _run_bag(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from isps_ros import bag as bagmod

    try:
        if args.bag_command == "info":
            c = bagmod.read_bag(args.file)
            print(c.message)
            return 0 if c.complete else 1
        r = bagmod.repair_bag(args.input, args.output, force=args.force)
    except (bagmod.BagError, OSError) as exc:
        print(f"isps bag {args.bag_command}: error: {exc}", file=sys.stderr)
        return 2
    print(r.message)
    return 1 if r.corrupt else 0


def add_bag_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``isps bag repair IN [OUT]`` and ``isps bag info FILE``."""
    p = subparsers.add_parser("bag", help="inspect or repair a recorded MCAP bag",
                              description="Tools for the learner's MCAP bags.")
    sub = p.add_subparsers(dest="bag_command", metavar="BAG_COMMAND", required=True)
    r = sub.add_parser(
        "repair", help="rewrite a bag cut off by a crash as a complete MCAP (summary and footer)",
        description="Like 'ros2 bag reindex': read every complete record of IN (every trial up to the last "
        "one written in full) and write it as a complete MCAP with summary, indexes and footer, which "
        "ros2 bag, Foxglove, rosbags and the mcap reader open.  Without OUT the bag is repaired in place "
        "and the original file is kept as IN.cut.  Exit status 0 when repaired (or already complete), "
        "1 when IN was corrupt in the middle (the readable part was written), 2 on errors.")
    r.add_argument("input", metavar="IN", help="the bag to repair")
    r.add_argument("output", metavar="OUT", nargs="?", default=None,
                   help="the repaired bag (must not exist; default: repair IN in place, keep IN.cut)")
    r.add_argument("--force", action="store_true", help="rewrite IN in place even if it is complete")
    i = sub.add_parser("info", help="one line: complete, or how many trials a cut-off bag holds")
    i.add_argument("file", metavar="FILE")
    p.set_defaults(func=_run_bag, subparser=p)
    return p


#: Functions that register one subcommand each.
SUBCOMMANDS: list[Callable] = [add_evaluate_parser, add_offline_parser, add_experiment_parser, add_reproduce_parser,
                               add_bag_parser]


def build_parser() -> argparse.ArgumentParser:
    """The ``isps`` parser with every subcommand of :data:`SUBCOMMANDS`."""
    parser = argparse.ArgumentParser(
        prog="isps", description="Importance-sampled policy search (Tang & Abbeel 2010) tools."
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in SUBCOMMANDS:
        add(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``isps`` console script; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    return int(args.func(args, args.subparser) or 0)


if __name__ == "__main__":
    sys.exit(main())
