"""Estimators of U(theta) against closed forms and brute force (Sections 2-5)."""
import numpy as np
import pytest

from isps_ros.baselines import baselined_mean
from isps_ros.estimators import (
    EstimatorConfig,
    MixtureCache,
    ReturnEstimator,
    log_ess,
    normalized_weights,
)
from isps_ros.trial import Trial, TrialMemory
from toy import POLICY, memory_from, run_trials, true_return

SAMPLERS = [(0.0, 0.0), (1.0, -0.5), (0.5, 0.3)]
TARGET = np.array([0.8, -0.2])  # away from every sampling policy


def estimates(cfg, n_each, seeds, T=1, target=TARGET, samplers=SAMPLERS):
    out = []
    for s in seeds:
        mem = memory_from(samplers, n_each, np.random.default_rng(s), T=T)
        out.append(ReturnEstimator(POLICY, mem, cfg).u_hat(target))
    return np.array(out)


@pytest.mark.parametrize("weighting", ["wis", "is"])
def test_u_hat_converges_to_true_return_as_one_over_sqrt_n(weighting):
    cfg = EstimatorConfig(weighting=weighting, estimate="trajectory", baseline_depth=0)
    truth = true_return(TARGET)
    seeds = range(40)
    rmse_small = np.sqrt(np.mean((estimates(cfg, 30, seeds) - truth) ** 2))
    rmse_large = np.sqrt(np.mean((estimates(cfg, 480, seeds) - truth) ** 2))
    # 16 times the trials: the error falls about 4 times
    assert 2.5 < rmse_small / rmse_large < 6.5, (rmse_small, rmse_large)
    assert rmse_large < 0.08


def test_plain_is_is_unbiased_in_both_forms_and_they_agree():
    T = 4
    truth = true_return(TARGET, T)
    seeds = range(150)
    traj = estimates(EstimatorConfig(weighting="is", estimate="trajectory", baseline_depth=0), 20, seeds, T)
    pd = estimates(EstimatorConfig(weighting="is", estimate="per_decision", baseline_depth=0), 20, seeds, T)
    for x in (traj, pd):
        se = x.std(ddof=1) / np.sqrt(len(x))
        assert abs(x.mean() - truth) < 4 * se
    diff = traj - pd
    assert abs(diff.mean()) < 4 * diff.std(ddof=1) / np.sqrt(len(diff))
    # the per-decision form has lower variance here: later steps don't weight earlier rewards
    assert pd.var() < traj.var()


def test_weighted_forms_agree_with_the_truth_at_large_n():
    T = 4
    truth = true_return(TARGET, T)
    for estimate in ("trajectory", "per_decision"):
        x = estimates(EstimatorConfig(estimate=estimate, baseline_depth=0), 300, range(20), T)
        assert abs(x.mean() - truth) < 4 * x.std(ddof=1) / np.sqrt(len(x)) + 0.02 * abs(truth)


@pytest.mark.parametrize("estimate, depth", [("trajectory", 1), ("per_decision", 1), ("per_decision", 2), ("trajectory", 3)])
def test_baselines_with_data_splitting_are_unbiased(estimate, depth):
    T = 3
    truth = true_return(TARGET, T)
    cfg = EstimatorConfig(weighting="is", estimate=estimate, baseline_depth=depth, baseline_folds=2)
    base = estimates(cfg, 40, range(120), T)
    se = base.std(ddof=1) / np.sqrt(len(base))
    assert abs(base.mean() - truth) < 4 * se, (base.mean(), truth, se)


@pytest.mark.parametrize("weighting", ["wis", "is"])
@pytest.mark.parametrize("estimate, depth", [("trajectory", 1), ("per_decision", 1), ("per_decision", 2)])
def test_baselines_reduce_variance_across_seeds(estimate, depth, weighting):
    seeds = range(60)
    none = estimates(EstimatorConfig(weighting=weighting, estimate=estimate, baseline_depth=0), 40, seeds)
    base = estimates(EstimatorConfig(weighting=weighting, estimate=estimate, baseline_depth=depth), 40, seeds)
    assert base.var() < 0.5 * none.var()


def test_matrix_baseline_reduces_per_decision_variance_over_several_steps():
    seeds = range(60)
    none = estimates(EstimatorConfig(estimate="per_decision", baseline_depth=0), 60, seeds, T=4)
    mat = estimates(EstimatorConfig(estimate="per_decision", baseline_depth=1), 60, seeds, T=4)
    assert mat.var() < none.var()  # paired: same trials, same seeds


def test_baseline_matches_a_brute_force_least_squares_fit():
    # the minimum-variance baseline is the weighted least-squares regression of h on g (eq. 4.2)
    rng = np.random.default_rng(3)
    N, n = 200, 3
    w = rng.gamma(2.0, size=(1, N))
    g = rng.normal(size=(1, N, n))
    h = rng.normal(size=(1, N, 1)) + g[..., :1] * 2.0
    b_ls, *_ = np.linalg.lstsq(w[0, :, None] * g[0], w[0] * h[0, :, 0], rcond=None)
    got = baselined_mean(w, g, h, depth=1, ridge=0.0, centre=False)
    want = np.mean(w[0] * (h[0, :, 0] - g[0] @ b_ls))
    assert got[0, 0] == pytest.approx(want, rel=1e-10)
    # centred (weighted IS): the same regression of h - h_bar, h_bar the weighted mean
    h_bar = np.sum(w[0] * h[0, :, 0]) / np.sum(w[0])
    b_c, *_ = np.linalg.lstsq(w[0, :, None] * g[0], w[0] * (h[0, :, 0] - h_bar), rcond=None)
    got = baselined_mean(w, g, h, depth=1, ridge=0.0)
    assert got[0, 0] == pytest.approx(np.mean(w[0] * (h[0, :, 0] - g[0] @ b_c)), rel=1e-10)


def test_gradient_at_the_sampling_policy_is_the_reinforce_estimate():
    theta = np.array([0.3, -0.4])
    mem = memory_from([theta], 50, np.random.default_rng(0), T=3)
    arr = mem.arrays()
    R = mem.returns()
    g_traj = POLICY.grad_log_prob(theta, arr.states, arr.actions).sum(axis=1)
    reinforce = np.mean(g_traj * R[:, None], axis=0)
    est = ReturnEstimator(POLICY, mem, EstimatorConfig(weighting="is", estimate="trajectory", baseline_depth=0))
    np.testing.assert_allclose(est.grad_u_hat(theta), reinforce, rtol=0, atol=1e-10)
    # weighted IS: REINFORCE with the mean return as its scalar baseline
    est_w = ReturnEstimator(POLICY, mem, EstimatorConfig(weighting="wis", estimate="trajectory", baseline_depth=0))
    np.testing.assert_allclose(est_w.grad_u_hat(theta), np.mean(g_traj * (R - R.mean())[:, None], axis=0), atol=1e-10)
    # per-decision plain IS: GPOMDP, sum_t r_t * sum_{k<=t} grad log pi_k
    est_pd = ReturnEstimator(POLICY, mem, EstimatorConfig(weighting="is", estimate="per_decision", baseline_depth=0))
    prefix = np.cumsum(POLICY.grad_log_prob(theta, arr.states, arr.actions), axis=1)
    gpomdp = np.mean(np.einsum("nt,ntk->nk", arr.rewards, prefix), axis=0)
    np.testing.assert_allclose(est_pd.grad_u_hat(theta), gpomdp, atol=1e-10)


@pytest.mark.parametrize("estimate", ["trajectory", "per_decision"])
@pytest.mark.parametrize("weighting", ["wis", "is"])
def test_finite_difference_gradient_matches_the_analytic_one(estimate, weighting):
    mem = memory_from(SAMPLERS, 30, np.random.default_rng(1), T=2)
    est = ReturnEstimator(POLICY, mem, EstimatorConfig(weighting=weighting, estimate=estimate, baseline_depth=0))
    fd, u = est.fd_grad_u_hat(TARGET, step=1e-6)
    np.testing.assert_allclose(fd, est.grad_u_hat(TARGET), rtol=1e-5, atol=1e-6)
    assert u == pytest.approx(est.u_hat(TARGET))


def test_ess_is_n_on_policy_and_falls_away_from_it():
    theta = np.array([0.0, 0.0])
    mem = memory_from([theta], 100, np.random.default_rng(2))
    est = ReturnEstimator(POLICY, mem)
    assert est.ess(theta) == pytest.approx(100.0, rel=1e-12)
    ess = [est.ess(theta + np.array([d, 0.0])) for d in (0.0, 0.25, 0.5, 1.0, 2.0)]
    assert all(a > b for a, b in zip(ess, ess[1:]))
    assert ess[-1] < 20


def test_ess_formula_is_n_over_one_plus_variance_of_normalised_weights():
    rng = np.random.default_rng(0)
    log_w = rng.normal(size=50)
    w = np.exp(log_w) / np.mean(np.exp(log_w))
    assert np.exp(log_ess(log_w)) == pytest.approx(50 / (1 + np.var(w)))
    np.testing.assert_allclose(normalized_weights(log_w), w)


def test_extreme_log_ratios_give_no_overflow_or_nan():
    log_w = np.array([5000.0, -5000.0, 4999.0, 0.0])
    # exp(-10000) relative to the largest weight is exactly 0 in floating point; that
    # harmless underflow is allowed, overflow and invalid operations are not
    with np.errstate(over="raise", invalid="raise", divide="raise"):
        w = normalized_weights(log_w)
        e = np.exp(log_ess(log_w))
    assert np.all(np.isfinite(w)) and w.mean() == pytest.approx(1.0)
    assert 1.0 <= e <= 2.0
    e_ref = (1 + np.exp(-1.0)) ** 2 / (1 + np.exp(-2.0))  # the two weights that matter
    assert e == pytest.approx(e_ref, rel=1e-12)
    # through the estimator: a near-deterministic sampler evaluated far away
    mem = TrialMemory("bandit", 2)
    sharp = np.array([0.0, -8.0])  # sigma = 3e-4: log ratios in the thousands
    mem.extend(run_trials(sharp, 20, np.random.default_rng(0), "p0"))
    mem.extend(run_trials(np.array([0.5, -8.0]), 20, np.random.default_rng(1), "p1"))
    est = ReturnEstimator(POLICY, mem, EstimatorConfig(estimate="trajectory", baseline_depth=1))
    lw = est.log_weights(np.array([0.1, -8.0]))
    assert np.max(np.abs(lw)) > 5000
    with np.errstate(over="raise", invalid="raise", divide="raise"):
        e = est.evaluate(np.array([[0.1, -8.0], [0.0, -8.0]]))
    assert np.all(np.isfinite(e.u_hat)) and np.all(e.ess >= 1.0)


def test_mixture_cache_incremental_update_equals_full_recompute():
    mem = TrialMemory("bandit", 2)
    cache = MixtureCache(POLICY, mem)
    rng = np.random.default_rng(0)
    mem.extend(run_trials((0.0, 0.0), 5, rng, "p0", T=2))
    cache.update()
    mem.extend(run_trials((1.0, 0.2), 5, rng, "p1", T=4))  # longer trials: padding grows
    cache.update()
    mem.extend(run_trials((0.0, 0.0), 3, rng, "p0", T=3, start=5))  # an old policy gets more trials
    mem.extend(run_trials((-0.5, 0.1), 4, rng, "p2", T=1))
    cache.update()
    np.testing.assert_allclose(cache._log_s, cache.full_recompute(), rtol=1e-12, atol=1e-12)
    # and log Q is the log of the count-weighted mixture density of each whole trajectory
    arr = mem.arrays()
    dens = np.exp(POLICY.trajectory_log_prob(mem.policy_thetas, arr.states, arr.actions, arr.mask).sum(-1))
    q = (mem.policy_counts[:, None] * dens).sum(0) / len(mem)
    np.testing.assert_allclose(cache.log_q, np.log(q), rtol=1e-10)


def test_incremental_update_only_touches_new_rows_and_policies():
    mem = TrialMemory("bandit", 2)
    cache = MixtureCache(POLICY, mem)
    rng = np.random.default_rng(0)
    for j in range(5):
        mem.extend(run_trials((0.1 * j, 0.0), 10, rng, f"p{j}", T=3))
        cache.update()
    before = cache.evaluations
    mem.extend(run_trials((0.7, 0.0), 10, rng, "p5", T=3))
    cache.update()
    # 10 new trials x 6 policies + 50 old trials x 1 new policy, 3 steps each
    assert cache.evaluations - before == (10 * 6 + 50 * 1) * 3


def test_post_termination_rewards_use_the_full_ratio():
    # a trial with 1 action and 3 rewards: per-decision and trajectory IS coincide
    theta = np.array([0.0, 0.0])
    trials = []
    rng = np.random.default_rng(0)
    for i in range(30):
        u, lp = POLICY.sample(theta, np.ones((1, 1)), rng)
        trials.append(Trial(f"t{i}", "p0", theta, "bandit", np.ones((1, 1)), u, np.array([-u[0, 0] ** 2, -2.0, -2.0]), lp))
    mem = TrialMemory("bandit", 2)
    mem.extend(trials)
    a = ReturnEstimator(POLICY, mem, EstimatorConfig(weighting="is", estimate="trajectory", baseline_depth=0))
    b = ReturnEstimator(POLICY, mem, EstimatorConfig(weighting="is", estimate="per_decision", baseline_depth=0))
    th = np.array([0.3, 0.1])
    assert a.u_hat(th) == pytest.approx(b.u_hat(th), rel=1e-12)


@pytest.mark.parametrize(
    "kwargs", [dict(weighting="x"), dict(estimate="x"), dict(baseline_depth=-1), dict(ridge=-1), dict(baseline_folds=0), dict(gamma=0)]
)
def test_bad_estimator_config_is_refused(kwargs):
    with pytest.raises(ValueError):
        EstimatorConfig(**kwargs)


def test_empty_memory_is_refused():
    with pytest.raises(ValueError, match="empty"):
        ReturnEstimator(POLICY, TrialMemory())


@pytest.mark.parametrize("centre", [False, True])
def test_data_splitting_fits_each_fold_on_the_other_folds_only(centre):
    # reference: fold k's baseline, ridge included, uses only the samples of the other folds
    from isps_ros.baselines import data_matched_ridge, min_variance_baseline

    rng = np.random.default_rng(5)
    N, n = 9, 2
    w = rng.gamma(1.0, size=(1, N))
    g = rng.normal(size=(1, N, n))
    h = rng.normal(size=(1, N, 1)) + g[..., :1]
    got = baselined_mean(w, g, h, depth=1, ridge=1e-3, folds=3, shrinkage=10.0, centre=centre)
    want = 0.0
    for k in range(3):
        tr, te = np.arange(N) % 3 != k, np.arange(N) % 3 == k
        wt, gt, ht = w[:, tr], g[:, tr], h[:, tr]
        if centre:  # centred at the training folds' own weighted mean
            ht = ht - np.sum(wt[0] * ht[0, :, 0]) / np.sum(wt[0])
        num = np.matmul((wt[..., None] * gt).transpose(0, 2, 1), wt[..., None] * ht) / tr.sum()
        b = min_variance_baseline(wt, gt, num, data_matched_ridge(wt, n, 1e-3, 10.0))
        want += np.sum(w[0, te] * (h[0, te, 0] - g[0, te] @ b[0, :, 0]))
    assert got[0, 0] == pytest.approx(want / N, rel=1e-12)


@pytest.mark.parametrize("centre", [False, True])
@pytest.mark.parametrize("folds", [1, 3])
def test_recursive_baseline_is_the_nested_formula_written_out(folds, centre):
    # depth 2 (Section 4): the numerator E_Q[w^2 g h] = E_Q[w f], f_i = w_i g_i h_i, is itself
    # estimated with a minimum-variance baseline b1 on the same samples; b = A^-1 that estimate
    from isps_ros.baselines import data_matched_ridge

    rng = np.random.default_rng(11)
    B, N, n = 2, 12, 3
    w = rng.gamma(1.5, size=(B, N))
    g = rng.normal(size=(B, N, n))
    h = rng.normal(size=(B, N, 1)) + g[..., :1] - g[..., 1:2] ** 2

    def solve(A, rhs, r):
        return np.linalg.solve(A + (r * np.trace(A) / n + np.finfo(float).tiny ** 0.5) * np.eye(n), rhs)

    got = baselined_mean(w, g, h, depth=2, ridge=1e-3, folds=folds, shrinkage=10.0, centre=centre)

    def centred(wt, x):  # x - its weighted mean (each level of the centred form)
        return x - (wt @ x) / wt.sum() if centre else x
    for j in range(B):
        want = 0.0
        for k in range(folds):
            tr = np.arange(N) % folds != k if folds > 1 else np.ones(N, bool)
            te = ~tr if folds > 1 else tr
            wt, gt, ht = w[j, tr], g[j, tr], h[j, tr, 0]
            r = data_matched_ridge(wt[None], n, 1e-3, 10.0)[0]
            A = np.einsum("i,ia,ib->ab", wt**2, gt, gt) / tr.sum()
            f = (wt * centred(wt, ht))[:, None] * gt  # (N_train, n)
            b1 = solve(A, np.einsum("i,ia,ib->ab", wt**2, gt, centred(wt, f)) / tr.sum(), r)  # (n, n)
            numerator = np.mean(wt[:, None] * (f - gt @ b1), axis=0)
            b = solve(A, numerator, r)
            want += np.sum(w[j, te] * (h[j, te, 0] - g[j, te] @ b))
        assert got[j, 0] == pytest.approx(want / N, rel=1e-10)


def test_prefix_sum_is_cumsum():
    from isps_ros.estimators import _prefix_sum

    a = np.random.default_rng(2).normal(size=(3, 5, 4))
    for axis in range(3):
        want = np.cumsum(a, axis=axis)
        np.testing.assert_allclose(_prefix_sum(a.copy(), axis), want, rtol=1e-14, atol=1e-14)
        out = np.empty_like(a)
        assert _prefix_sum(a, axis, out=out) is out
        np.testing.assert_allclose(out, want, rtol=1e-14, atol=1e-14)


def test_plain_is_is_never_clipped_and_underflowing_weights_give_no_nan():
    mem = memory_from(SAMPLERS, 20, np.random.default_rng(0), T=2)
    far = np.array([6.0, -3.0])  # every ratio underflows under plain IS
    for estimate in ("trajectory", "per_decision"):
        cfg = EstimatorConfig(weighting="is", estimate=estimate, baseline_depth=1)
        e = ReturnEstimator(POLICY, mem, cfg).evaluate(far)
        assert np.isfinite(e.u_hat[0])
    # plain IS with a baseline is not clipped to the hull of the sample values
    cfg = EstimatorConfig(weighting="is", estimate="trajectory", baseline_depth=1, clip_to_hull=True)
    est = ReturnEstimator(POLICY, mem, cfg)
    cfg_off = EstimatorConfig(weighting="is", estimate="trajectory", baseline_depth=1, clip_to_hull=False)
    assert est.u_hat(TARGET) == ReturnEstimator(POLICY, mem, cfg_off).u_hat(TARGET)
