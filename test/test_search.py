"""The ESS-bounded memory search (Section 5) and its ablation switches."""
import numpy as np
import pytest

from isps_ros.learners import ALGORITHMS, make_config, make_learner
from isps_ros.search import ESSSearch, SearchConfig
from isps_ros.trial import TrialMemory
from toy import POLICY, memory_from, run_trials, true_return


def run(cfg, iterations=12, T=3, seed=1, theta0=(-1.0, 0.5)):
    rng = np.random.default_rng(seed)
    mem = TrialMemory("bandit", 2)
    theta = np.array(theta0)
    search = ESSSearch(POLICY, cfg)
    results = []
    for it in range(iterations):
        mem.extend(run_trials(theta, 10, rng, f"p{it}", T=T))
        res = search.search(mem)
        results.append(res)
        theta = res.theta
    return mem, results


def test_search_improves_the_true_return_and_respects_the_ess_threshold():
    cfg = SearchConfig()
    mem, results = run(cfg)
    returns = [true_return(r.theta, 3) for r in results]
    assert true_return((-1.0, 0.5), 3) < -25
    assert returns[-1] > -0.5
    for r in results:
        assert r.ess >= r.threshold == cfg.ess_threshold
        assert r.u_hat >= r.start_u_hat


def test_search_uses_no_trials_and_is_deterministic():
    mem = memory_from([(0.0, 0.0), (0.5, 0.0)], 10, np.random.default_rng(0), T=2)
    n = len(mem)
    a = ESSSearch(POLICY, SearchConfig()).search(mem)
    b = ESSSearch(POLICY, SearchConfig()).search(mem)
    assert len(mem) == n
    np.testing.assert_array_equal(a.theta, b.theta)
    assert a.evaluations > 0 and a.candidates_tried >= 1


def test_analytic_step_direction_also_improves():
    _, results = run(SearchConfig(step_direction="analytic"))
    assert true_return(results[-1].theta, 3) > -1.0


def test_ess_switch_off_means_no_ess_rejection():
    mem = memory_from([(0.0, 0.0)], 10, np.random.default_rng(0), T=3)
    on = ESSSearch(POLICY, SearchConfig(ess_threshold=9.0)).search(mem)
    off = ESSSearch(POLICY, SearchConfig(ess_threshold=9.0, use_ess=False)).search(mem)
    assert on.ess_rejections > 0 and on.ess >= 9.0
    assert off.ess_rejections == 0 and off.threshold == 0.0
    assert off.ess < on.ess


def test_memory_switch_off_searches_from_the_last_policy_only():
    # policy p0 is good, p1 (the last) is bad: with memory the search backtracks to p0
    rng = np.random.default_rng(0)
    mem = TrialMemory("bandit", 2)
    mem.extend(run_trials((2.0, -1.0), 10, rng, "p0"))
    mem.extend(run_trials((-3.0, -1.0), 10, rng, "p1"))
    cfg = dict(ess_threshold=8.0, max_inner_iterations=1)
    with_m = ESSSearch(POLICY, SearchConfig(**cfg))
    without = ESSSearch(POLICY, SearchConfig(memory=False, **cfg))
    assert len(with_m.candidates(mem)) == 2 and len(without.candidates(mem)) == 1
    a, b = with_m.search(mem), without.search(mem)
    assert abs(a.theta[0] - 2.0) < abs(b.theta[0] - 2.0)
    assert a.u_hat > b.u_hat


def test_baseline_switch_changes_the_estimate():
    mem = memory_from([(0.0, 0.0), (0.5, 0.0)], 10, np.random.default_rng(0), T=2)
    on = ESSSearch(POLICY, SearchConfig()).estimator(mem).evaluate(np.array([0.2, 0.0]))
    off = ESSSearch(POLICY, SearchConfig(baseline_depth=0)).estimator(mem).evaluate(np.array([0.2, 0.0]))
    assert on.u_hat[0] != off.u_hat[0]
    assert off.u_hat[0] == off.u_hat_plain[0]


def test_fraction_threshold_scales_with_memory():
    cfg = SearchConfig(ess_threshold=0.25, ess_threshold_mode="fraction")
    assert cfg.threshold(40) == 10.0
    assert SearchConfig(ess_threshold=5.0).threshold(3) == 3.0  # never above N


@pytest.mark.parametrize(
    "kwargs",
    [dict(ess_threshold=-1), dict(ess_threshold_mode="x"), dict(ess_threshold=2.0, ess_threshold_mode="fraction"),
     dict(step_direction="x"), dict(armijo_beta=1.0), dict(trials_per_iteration=0), dict(n_starts=0), dict(initial_step=0)],
)
def test_bad_search_config_is_refused(kwargs):
    with pytest.raises(ValueError):
        SearchConfig(**kwargs)


def test_registry_names_and_switches():
    for name in ["ours", "ours-vec", "ours-rec", "ours-b", "ours-m", "ours-e", "ps", "ps+m", "ps+b", "ps+e"]:
        assert name in ALGORITHMS
    ps = make_config("ps")
    assert (ps.memory, ps.use_ess, ps.baseline_depth) == (False, False, 0)
    ours = make_config("ours")
    assert (ours.memory, ours.use_ess, ours.baseline_depth, ours.estimate) == (True, True, 1, "per_decision")
    assert make_config("ours-vec").estimate == "trajectory"
    assert make_config("ours-rec").baseline_depth == 2
    with pytest.raises(ValueError, match="unknown algorithm"):
        make_config("nope")
    with pytest.raises(ValueError, match="fixes"):
        make_config("ours-e", use_ess=True)
    with pytest.raises(ValueError, match="no option"):
        make_config("ours", bogus=1)


def test_learner_interface_proposes_with_diagnostics():
    mem = memory_from([(0.0, 0.0)], 10, np.random.default_rng(0), T=2)
    learner = make_learner("ours", POLICY, np.random.default_rng(0), trials_per_iteration=7)
    p = learner.propose(mem)
    assert p.n_trials == 7 and p.theta.shape == (2,)
    for key in ("u_hat", "ess", "candidates_tried", "evaluations"):
        assert key in p.diagnostics


def test_scarce_data_baseline_cannot_be_exploited_by_the_search():
    # Regression: with 10 cartpole trials and 5 coefficients per step, a matrix baseline
    # fitted on the uncentred rewards let the search climb to U_hat > 0 (the ridge alone
    # left it 86 above the sample hull), although no cartpole return exceeds 0.  Fitted on
    # the centred rewards (isps_ros/baselines.py), the estimate stays inside the hull
    # with no ridge and no clip; the data-matched ridge and the clip are kept as guards.
    from isps_ros.testbeds import make
    from isps_ros.testbeds.pool import initial_policy_pool

    tb = make("cartpole")
    theta = initial_policy_pool("cartpole", n=1, seed=0)[0]
    ro = tb.rollout(theta, 10, np.random.default_rng(0))
    mem = TrialMemory("cartpole", 5)
    mem.extend(ro.to_trials(theta, "cartpole", "p0", [f"p0/{i}" for i in range(10)]))
    # weighted per-decision IS without a baseline is a convex combination of each
    # step's rewards, so it lies within the per-step hull; no cartpole return exceeds 0
    lo, hi = ro.rewards.min(axis=0).sum(), ro.rewards.max(axis=0).sum()
    for kw in (dict(baseline_shrinkage=0.0, clip_to_hull=False), dict(clip_to_hull=False), {}):
        res = ESSSearch(tb.policy, SearchConfig(**kw)).search(mem)
        assert lo - 1e-9 <= res.u_hat <= hi + 1e-9, (kw, res.u_hat, lo, hi)
    # the uncentred fit (centre=False) is what was exploited: far outside the hull at the same theta
    from isps_ros.baselines import baselined_mean
    from isps_ros.estimators import ReturnEstimator

    est = ReturnEstimator(tb.policy, mem, SearchConfig(baseline_shrinkage=0.0, clip_to_hull=False).estimator_config())
    log_w = est.log_weights(res.theta, prefix=True)  # (N, T)
    from isps_ros.estimators import normalized_weights

    w = normalized_weights(log_w.T, axis=-1)  # (T, N)
    g = est._scores(res.theta)  # (T, N, n)
    h = est._step_rewards_tm[..., None]
    centred = baselined_mean(w, g.copy(), h, ridge=1e-3).sum()
    uncentred = baselined_mean(w, g.copy(), h, ridge=1e-3, centre=False).sum()
    assert lo - 1e-9 <= centred <= hi + 1e-9
    assert not lo <= uncentred <= hi, uncentred


def test_data_matched_ridge_vanishes_with_data_and_grows_when_scarce():
    from isps_ros.baselines import data_matched_ridge

    flat = data_matched_ridge(np.ones((1, 1000)), 5, 1e-3, 10.0)
    peaked = data_matched_ridge(np.array([[1.0, 1e-3, 1e-3, 1e-3]]), 5, 1e-3, 10.0)
    assert flat[0] == pytest.approx(1e-3 + 10.0 * 5 / 1000)
    assert peaked[0] > 49.0  # one effective sample: b is shrunk almost to 0
