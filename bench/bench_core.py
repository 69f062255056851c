"""Benchmark of the core learner (issue 2): one search call, scaling, mixture cache.

Memories: (synthetic) N trials of horizon T from N/10 policies of a 5-parameter
linear-Gaussian policy on a 4-D state (the shape of the cartpole problem), rewards
-|s|^2; (cartpole, acrobot) N real trials from N/10 policies along a random walk
from a pool policy.  "no feature memo" turns off FeatureGaussianPolicy's memo of
the stored states' features (same run, for the ratio).

    python bench/bench_core.py            # full table (about a minute)
    python bench/bench_core.py --quick    # one configuration
    python bench/bench_core.py --isps     # only: one isps proposal against one ours proposal, same memory

The isps/ours comparison times ``learner.propose`` of each on the same 500-trial memory of
real trials (isps: its local search, and its GP step where it takes one), alternating
the two so that machine load hits both alike; and isps once more with the per-decision
standard error throughout (``se_form`` "per_decision"), so that both of the standard errors
isps uses (before and after a run has improved, ``se_form_improved``) are timed; and isps without
the state-value control variate (``state_baseline``, on since session 24), whose fit every refresh of
the estimator repeats; that refresh is also timed alone, without and with it.  Two more isps
learners take the GP step's path: one considers the GP step at every proposal (``explore_below``
1e9), the other also searches the whole box (``gp_escape_compare`` "always", the escape allowed
at any best); each of their timed calls fits its GP afresh, as a proposal after a new batch does.

Prints a Markdown table; results are copied into docs/benchmarks.md.
"""
from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from isps_ros.estimators import EstimatorConfig, MixtureCache, ReturnEstimator
from isps_ros.learners import make_config
from isps_ros.policies import LinearGaussianPolicy
from isps_ros.search import ESSSearch
from isps_ros.trial import Trial, TrialMemory

POLICY = LinearGaussianPolicy(state_dim=4)


def make_memory(n_trials: int, horizon: int, seed: int = 0, per_policy: int = 10) -> TrialMemory:
    rng = np.random.default_rng(seed)
    mem = TrialMemory("bench", POLICY.n_params)
    theta = np.array([0.1, 0.2, -0.3, 0.1, np.log(0.5)])
    for j in range(n_trials // per_policy):
        theta = theta + rng.normal(scale=0.05, size=theta.size)
        states = rng.normal(size=(per_policy * horizon, 4))
        actions, logp = POLICY.sample(theta, states, rng)
        states = states.reshape(per_policy, horizon, 4)
        actions = actions.reshape(per_policy, horizon, 1)
        logp = logp.reshape(per_policy, horizon)
        rewards = -np.sum(states**2, axis=-1) - actions[..., 0] ** 2
        for i in range(per_policy):
            mem.add(Trial(f"p{j}/{i}", f"p{j}", theta, "bench", states[i], actions[i], rewards[i], logp[i]))
    return mem


def testbed_memory(name: str, n_trials: int, seed: int = 0, per_policy: int = 10) -> tuple[TrialMemory, object]:
    """A memory of real trials of testbed ``name`` along a random walk in theta from a pool policy."""
    from isps_ros.testbeds import make
    from isps_ros.testbeds.pool import initial_policy_pool

    tb = make(name)
    rng = np.random.default_rng(seed)
    theta = initial_policy_pool(name, n=1, seed=seed)[0]
    mem = TrialMemory(name, tb.policy.n_params)
    for j in range(n_trials // per_policy):
        theta = theta + rng.normal(scale=0.05, size=theta.size) * np.maximum(1.0, np.abs(theta)) * 0.1
        ro = tb.rollout(theta, per_policy, rng)
        mem.extend(ro.to_trials(theta, name, f"p{j}", [f"p{j}/{i}" for i in range(per_policy)]))
    return mem, tb.policy


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def search_time(n_trials, horizon, algorithm="ours", repeats=3, testbed=None, memo=True):
    if testbed:
        mem, policy = testbed_memory(testbed, n_trials)
        if not memo:  # the feature memo of FeatureGaussianPolicy off: features recomputed per call
            policy.memo_size = 0
    else:
        mem, policy = make_memory(n_trials, horizon), POLICY
    cfg = make_config(algorithm)
    search = ESSSearch(policy, cfg)
    search.estimator(mem)  # the mixture cache is built once per new batch, not per search call
    res = search.search(mem)
    t = median_time(lambda: search.search(mem), repeats)
    return t, res


def propose_ratio(testbed: str, n_trials: int = 500, repeats: int = 5) -> dict:
    """Median time of one isps and one ours proposal on the same memory, alternated; and their ratio."""
    from isps_ros.learners import make_learner

    mem, policy = testbed_memory(testbed, n_trials)
    learners = {a: make_learner(a, policy, np.random.default_rng(0)) for a in ("ours", "isps")}
    # isps's standard error is the per-decision one once a run has improved (se_form_improved), the
    # trajectory one before; this memory is one or the other, so time the other form too
    learners["isps_pd"] = make_learner("isps", policy, np.random.default_rng(0), se_form="per_decision")
    # without the state-value control variate (on since session 24; its fit runs on every refresh)
    learners["isps_nosb"] = make_learner("isps", policy, np.random.default_rng(0), state_baseline=False)
    # the path where isps considers the GP step (the local step gains less than explore_below standard errors),
    # and where it also searches the whole box (gp_escape_compare, the escape allowed: gp_escape_below 1)
    learners["isps_gp"] = make_learner("isps", policy, np.random.default_rng(0), explore_below=1e9)
    learners["isps_box"] = make_learner("isps", policy, np.random.default_rng(0), explore_below=1e9,
                                        explore_gate="always", gp_escape_below=1.0, gp_escape_compare="always")
    for lr in learners.values():
        lr.propose(mem)  # builds the mixture cache (once per new batch in a run, not per call)
    times = {a: [] for a in learners}
    last = {}
    for _ in range(repeats):
        for a, lr in learners.items():
            if hasattr(lr, "_gp_fit"):
                lr._gp_fit = None  # in a run each proposal has a new batch, so it fits its GP afresh
            t0 = time.perf_counter()
            last[a] = lr.propose(mem)
            times[a].append(time.perf_counter() - t0)
    med = {a: float(np.median(t)) for a, t in times.items()}
    d = {a: p.diagnostics for a, p in last.items()}
    return {"ours": med["ours"], "isps": med["isps"], "ratio": med["isps"] / med["ours"],
            "isps_pd": med["isps_pd"], "ratio_pd": med["isps_pd"] / med["ours"],
            "isps_nosb": med["isps_nosb"], "ratio_nosb": med["isps_nosb"] / med["ours"],
            "se_per_decision": bool(d["isps"]["se_per_decision"]),
            "global_step": d["isps"].get("global_step", 0.0),
            "global_step_nosb": d["isps_nosb"].get("global_step", 0.0),
            "isps_gp": med["isps_gp"], "ratio_gp": med["isps_gp"] / med["ours"],
            "isps_box": med["isps_box"], "ratio_box": med["isps_box"] / med["ours"],
            **refresh_times(mem, policy, repeats),
            "steps": {a: (int(d[a]["inner_iterations"]), int(d[a]["evaluations"])) for a in d}}


def refresh_times(mem: TrialMemory, policy, repeats: int = 5) -> dict:
    """Median time of one estimator refresh (mixture cache current), without and with the state baseline."""
    out = {}
    for key, sb in (("refresh", False), ("refresh_sb", True)):
        est = ReturnEstimator(policy, mem, EstimatorConfig(state_baseline=sb))
        out[key] = median_time(est.refresh, repeats)
    return out


def cache_gain(n_trials, horizon, per_policy=10):
    """Time to absorb one new batch: incremental update vs full recompute, same run."""
    mem = make_memory(n_trials, horizon, per_policy=per_policy)
    extra = make_memory(per_policy, horizon, seed=99, per_policy=per_policy)
    cache = MixtureCache(POLICY, mem)
    cache.update()
    for tr in extra.trials:
        mem.add(Trial("new/" + tr.trial_id, "new", tr.theta, tr.testbed, tr.states, tr.actions, tr.rewards, tr.log_probs))
    mem.arrays()
    t0 = time.perf_counter()
    cache.update()
    t_inc = time.perf_counter() - t0
    t_full = median_time(cache.full_recompute, 3)
    assert np.allclose(cache._log_s, cache.full_recompute())
    return t_inc, t_full


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--isps", action="store_true", help="only the isps / ours proposal comparison")
    args = ap.parse_args(argv)
    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}, numpy {np.__version__}")
    print()
    print("| memory | N trials | ours propose (s, median of 5) | isps propose (s) | isps / ours | "
          "accepted steps / U_hat evaluations: ours, isps | isps took a GP step | isps's standard error | "
          "isps with the per-decision one throughout (s), / ours | isps without state_baseline (s), / ours, GP step | "
          "estimator refresh (s): plain, state_baseline | isps considering the GP step (s), / ours | "
          "... and searching the whole box too (s), / ours |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for tb in (["acrobot"] if args.quick or args.isps else ["cartpole", "acrobot"]):
        r = propose_ratio(tb)
        st = r["steps"]
        print(f"| {tb} | 500 | {r['ours']:.3f} | {r['isps']:.3f} | {r['ratio']:.2f} | "
              f"{st['ours'][0]} / {st['ours'][1]}, {st['isps'][0]} / {st['isps'][1]} | {'yes' if r['global_step'] else 'no'} | "
              f"{'per-decision' if r['se_per_decision'] else 'trajectory'} | {r['isps_pd']:.3f}, {r['ratio_pd']:.2f} | "
              f"{r['isps_nosb']:.3f}, {r['ratio_nosb']:.2f}, {'yes' if r['global_step_nosb'] else 'no'} | "
              f"{r['refresh']:.3f}, {r['refresh_sb']:.3f} | {r['isps_gp']:.3f}, {r['ratio_gp']:.2f} | "
              f"{r['isps_box']:.3f}, {r['ratio_box']:.2f} |")
    print()
    if args.isps:
        return
    print("| memory | algorithm | N trials | horizon | search call (s, median of 3) | evaluations | ESS | stop |")
    print("|---|---|---|---|---|---|---|---|")
    configs = [("ours", 500, 200)] if args.quick else [
        ("cartpole:ours", 500, 200), ("cartpole:ours-rec", 500, 200),
        ("acrobot:ours", 500, 400), ("acrobot:ours (no memo)", 500, 400), ("acrobot:ours-rec", 500, 400),
        ("ours", 500, 200), ("ours-vec", 500, 200), ("ours-rec", 500, 200), ("ours-b", 500, 200),
        ("ours", 100, 200), ("ours", 250, 200), ("ours", 1000, 200),
        ("ours", 500, 50), ("ours", 500, 100), ("ours", 500, 400),
    ]
    for alg, n, h in configs:
        testbed, _, alg = alg.rpartition(":")
        alg, memo = alg.removesuffix(" (no memo)"), not alg.endswith(" (no memo)")
        t, res = search_time(n, h, alg, testbed=testbed or None, memo=memo)
        alg = alg if memo else alg + " (no feature memo)"
        print(f"| {testbed or 'synthetic'} | {alg} | {n} | {h} | {t:.3f} | {res.evaluations} | {res.ess:.1f} | {res.stop_reason} |")
    print()
    print("| N trials | horizon | new batch: incremental (s) | full recompute (s) | gain |")
    print("|---|---|---|---|---|")
    for n, h in ([(500, 200)] if args.quick else [(100, 200), (500, 200), (1000, 200)]):
        t_inc, t_full = cache_gain(n, h)
        print(f"| {n} | {h} | {t_inc:.4f} | {t_full:.4f} | {t_full / t_inc:.1f}x |")


if __name__ == "__main__":
    main()
