"""The state-value control variate of the per-decision estimate (``state_baseline``).

U_hat = mean_i V_0(s_i0) + sum_t WIS_t(r_t - V_t(s_t) + V_{t+1}(s_{t+1})) estimates U(theta)
for any V that does not depend on theta (isps_ros/estimators.py, :func:`state_values`).
Checked against LQR's closed form by brute-force Monte Carlo, for the variance it removes
from a difference of U_hat between two thetas (the LQR detection problem of
docs/results.md), and for the properties of the fitted V.
"""
import numpy as np
import pytest

from isps_ros.estimators import (CV_MIN_SHARE, EstimatorConfig, ReturnEstimator, control_variate_coefficient,
                                 state_values, tempered_weights)
from isps_ros.testbeds import make
from isps_ros.testbeds.lqr import lqr_expected_return, lqr_theta
from isps_ros.trial import TrialMemory

TB = make("lqr")


def _memory(thetas, n, rng, testbed="lqr"):
    tb = make(testbed)
    mem = TrialMemory(testbed, tb.policy.n_params)
    for k, th in enumerate(thetas):
        ro = tb.rollout(np.asarray(th, float), n, rng)
        mem.extend(ro.to_trials(np.asarray(th, float), testbed, f"p{k}", [f"p{k}/{i}" for i in range(n)]))
    return mem


def test_state_baseline_needs_the_per_decision_form():
    with pytest.raises(ValueError, match="per_decision"):
        EstimatorConfig(estimate="trajectory", state_baseline=True)


def test_plain_is_with_the_state_baseline_matches_the_closed_form():
    # two sampling policies, a target between them: the mean over 300 memories is U(theta) within 4 s.e.
    samplers = [lqr_theta(-0.3, 0.3), lqr_theta(-0.5, 0.2)]
    target = lqr_theta(-0.4, 0.25)
    cfg = EstimatorConfig(weighting="is", baseline_depth=0, state_baseline=True)
    rng = np.random.default_rng(0)
    u = np.array([ReturnEstimator(TB.policy, _memory(samplers, 20, rng), cfg).u_hat(target) for _ in range(300)])
    truth = float(lqr_expected_return(target))
    assert abs(u.mean() - truth) < 4 * u.std(ddof=1) / np.sqrt(u.size), (u.mean(), truth, u.std())


def test_the_state_baseline_lets_the_estimate_see_a_narrowing_of_sigma_near_the_optimum():
    # docs/results.md: at sigma 0.0055 a 10% narrowing gains 0.00025, and without the state baseline the
    # estimated difference has a standard deviation of about 0.0005 at N = 500 (100 trials here: 0.0011);
    # with it the initial state's noise is gone
    L, sigma = -0.392, 0.0055
    base, narrow = lqr_theta(L, sigma), lqr_theta(L, 0.9 * sigma)
    gain = float(lqr_expected_return(narrow) - lqr_expected_return(base))
    rng = np.random.default_rng(1)
    diffs = {False: [], True: []}
    for _ in range(60):
        mem = _memory([base], 100, rng)
        for sb in diffs:
            est = ReturnEstimator(TB.policy, mem, EstimatorConfig(state_baseline=sb))
            u = est.u_hat(np.vstack([narrow, base]))
            diffs[sb].append(u[0] - u[1])
    sd = {k: np.std(v, ddof=1) for k, v in diffs.items()}
    assert sd[True] < sd[False] / 5, sd
    assert sd[True] < gain / 2, (sd, gain)  # the gain shows at 2 standard deviations from 100 trials
    assert abs(np.mean(diffs[True]) - gain) < 4 * sd[True] / np.sqrt(60) + 0.1 * gain, (np.mean(diffs[True]), gain)


def test_the_search_starts_are_ranked_with_the_same_control_variate():
    # three past policies near the optimum (closed form: the middle one is best by 0.010), 10 trials each:
    # the raw returns' initial-state noise ranks the best policy first in about half of the memories,
    # the trajectory estimate of R - V_0(s_0) (+ mean V_0) in all of them (session 24: isps's ascents
    # started from a policy 0.010 worse than the best in memory, LQR's gap at 500 trials 6.5% against 0.3%)
    thetas = np.array([lqr_theta(L, 0.01) for L in (-0.2, -0.39, -0.6)])
    best = int(np.argmax(lqr_expected_return(thetas)))
    rng = np.random.default_rng(3)
    top = {False: 0, True: 0}
    for _ in range(40):
        mem = _memory(thetas, 10, rng)
        for sb in top:
            est = ReturnEstimator(TB.policy, mem, EstimatorConfig(state_baseline=sb))
            assert est.state_baseline_degree == (2 if sb else 0)
            top[sb] += int(np.argmax(est.rank_past_policies().u_hat)) == best
    assert top[True] >= 38 and top[False] <= 30, top


def test_state_values_are_exact_after_termination_bounded_and_equivariant():
    rng = np.random.default_rng(2)
    mem = _memory([np.array([0.0, 0.0, 0.0, 0.0, 0.0])], 30, rng, testbed="cartpole")
    arr = mem.arrays()
    N, T = arr.mask.shape
    assert not arr.mask.all(), "some trials fail, so there are steps after termination"
    r = arr.rewards[:, :T].copy()
    r[:, -1] += arr.rewards[:, T:].sum(axis=1)
    G = np.cumsum(r[:, ::-1], axis=1)[:, ::-1]
    w = rng.random(N)
    V = state_values(arr.states, r, arr.mask, w)
    assert V.shape == (N, T)
    np.testing.assert_array_equal(V[~arr.mask], G[~arr.mask])
    for t in range(T):
        alive = arr.mask[:, t]
        if alive.any():
            assert G[alive, t].min() - 1e-9 <= V[alive, t].min() and V[alive, t].max() <= G[alive, t].max() + 1e-9
    c = 1.5
    V_shift = state_values(arr.states, r + c, arr.mask, w)
    np.testing.assert_allclose(V_shift - V, c * (T - np.arange(T))[None, :] * np.ones((N, 1)), atol=1e-9)
    np.testing.assert_allclose(state_values(arr.states, 3.0 * r, arr.mask, w), 3.0 * V, atol=1e-9)


def test_state_values_leave_each_trial_out_of_its_own_value():
    # with uniform weights and no ridge to speak of, V_t(s_i) is the fit on the other trials, exactly
    rng = np.random.default_rng(3)
    N, T = 40, 3
    states = rng.standard_normal((N, T, 1))
    r = rng.standard_normal((N, T))
    mask = np.ones((N, T), bool)
    V = state_values(states, r, mask, ridge=0.0)
    G = np.cumsum(r[:, ::-1], axis=1)[:, ::-1]
    i, t = 7, 1
    keep = np.arange(N) != i
    x = states[keep, t, 0]
    F = np.stack([np.ones(keep.sum()), x, x * x], axis=1)
    coef = np.linalg.lstsq(F, G[keep, t], rcond=None)[0]
    xi = states[i, t, 0]
    np.testing.assert_allclose(V[i, t], coef @ [1.0, xi, xi * xi], rtol=1e-9)


def test_tempered_weights_reach_the_ess_they_are_asked_for():
    log_w = np.array([0.0, -50.0, -60.0, -70.0] + [-80.0] * 96)
    w = tempered_weights(log_w, 20)
    assert np.sum(w) ** 2 / np.sum(w * w) >= 20
    assert w[0] == w.max()
    np.testing.assert_allclose(tempered_weights(log_w, 1.0), len(log_w) * np.exp(log_w - log_w.max())
                               / np.exp(log_w - log_w.max()).sum())
    np.testing.assert_array_equal(tempered_weights(np.array([0.0, -1e6]), 5), np.ones(2))


def test_the_degree_of_the_state_value_fit_follows_the_memory():
    # cartpole, ds = 4: linear needs 10 x 5 = 50 trials, quadratic 10 x 15 = 150; below 50 the option is
    # off and U_hat is the estimate without it, to the last rounding
    rng = np.random.default_rng(4)
    tb = make("cartpole")
    thetas = np.vstack([np.zeros(tb.policy.n_params), 0.1 * np.ones(tb.policy.n_params)])
    for n, degree in ((20, 0), (25, 1), (75, 2)):
        mem = _memory(thetas, n, rng, testbed="cartpole")
        on = ReturnEstimator(tb.policy, mem, EstimatorConfig(state_baseline=True))
        off = ReturnEstimator(tb.policy, mem, EstimatorConfig())
        assert on.state_baseline_degree == degree, (n, on.state_baseline_degree)
        target = 0.05 * np.ones(tb.policy.n_params)
        # unfitted, or (here, shares 0 and 0.27) fitted and explaining less than CV_MIN_SHARE of the variance:
        # the plain estimate; where the coefficient is used, see the LQR test below
        assert (on.state_baseline_beta == 0.0) == (degree == 0 or on.state_baseline_share < CV_MIN_SHARE)
        assert on.state_baseline_beta == 0.0
        np.testing.assert_allclose(on.u_hat(target), off.u_hat(target), rtol=1e-12)


def test_the_control_variate_coefficient_is_the_regression_one_clipped_to_0_1():
    # h = k c + noise, c independent per step: with uniform weights e_i is the centred row sum, so beta is
    # the least-squares slope of sum_t h on sum_t c and the share its R^2
    rng = np.random.default_rng(5)
    N, T = 400, 6
    c = rng.standard_normal((N, T))
    noise = 0.5 * rng.standard_normal((N, T))
    flat = np.zeros((N, T))
    for k in (0.3, 0.8, 1.0):
        h = k * c + noise
        beta, share = control_variate_coefficient(h, c, flat)
        a, b = h.sum(1) - h.sum(1).mean(), c.sum(1) - c.sum(1).mean()
        assert beta == pytest.approx(a @ b / (b @ b), rel=1e-12)
        assert share == pytest.approx(1 - np.sum((a - beta * b) ** 2) / (a @ a), rel=1e-12)
        assert abs(beta - k) < 0.1
    assert control_variate_coefficient(2.0 * c + noise, c, flat)[0] == 1.0  # clipped: 1 is the full baseline
    assert control_variate_coefficient(-c + noise, c, flat) == (0.0, 0.0)  # never a negative coefficient
    beta, share = control_variate_coefficient(noise, c, flat)  # unrelated: no coefficient worth using
    assert beta < 0.1 and share < 0.02
    # the weights are the policy's prefix weights: a trial of zero weight never enters
    log_w = np.zeros((N, T))
    log_w[:200] = -np.inf
    h = c.copy()
    h[:200] = rng.standard_normal((200, T))
    assert control_variate_coefficient(h, c, log_w) == pytest.approx((1.0, 1.0))


def test_the_state_baseline_is_used_where_it_removes_the_noise_of_the_estimate():
    # LQR near the optimum: the state carries most of the return's noise and the fit takes nearly all of it
    rng = np.random.default_rng(6)
    mem = _memory([lqr_theta(-0.39, 0.02)], 100, rng)
    est = ReturnEstimator(TB.policy, mem, EstimatorConfig(state_baseline=True))
    assert est.state_baseline_degree == 2
    assert est.state_baseline_beta > 0.9 and est.state_baseline_share > 0.9, (est.state_baseline_beta,
                                                                              est.state_baseline_share)
    # and it is in U_hat: the estimate moves, and its standard error at the policy falls by more than half
    plain = ReturnEstimator(TB.policy, mem, EstimatorConfig(), se_form="per_decision")
    est.se_form = "per_decision"
    theta = mem.policy_thetas[0]
    on, off = est.evaluate(theta), plain.evaluate(theta)
    assert on.u_hat[0] != off.u_hat[0]
    assert on.se[0] < 0.5 * off.se[0], (on.se[0], off.se[0])


@pytest.mark.parametrize("degree", [1, 2])
def test_state_values_are_weighted_least_squares_refitted_without_each_trial(degree):
    # brute force: for each trial alive at t, refit the weighted least squares on the others (no ridge)
    # and predict it, clipped to the range of G_t; dead steps keep G, a step with one live trial its G
    rng = np.random.default_rng(5)
    N, T, ds = 30, 4, 2
    states = rng.standard_normal((N, T, ds))
    r = rng.standard_normal((N, T))
    mask = np.ones((N, T), bool)
    mask[:6, 2:] = False
    mask[1:, 3] = False  # step 3: one live trial, no fit
    w = rng.uniform(0.2, 2.0, N)
    V = state_values(states, r, mask, w, ridge=0.0, degree=degree)
    G = np.cumsum(r[:, ::-1], axis=1)[:, ::-1]

    def features(x):
        quad = [x[:, a] * x[:, b] for a in range(ds) for b in range(a, ds)] if degree == 2 else []
        return np.column_stack([np.ones(len(x)), x] + quad)

    for t in range(3):
        alive = np.flatnonzero(mask[:, t])
        for i in alive[::4]:
            keep = alive[alive != i]
            sw = np.sqrt(w[keep])
            coef = np.linalg.lstsq(features(states[keep, t]) * sw[:, None], G[keep, t] * sw, rcond=None)[0]
            want = np.clip(features(states[i:i + 1, t]) @ coef, G[alive, t].min(), G[alive, t].max())[0]
            np.testing.assert_allclose(V[i, t], want, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(V[~mask], G[~mask])
    assert V[0, 3] == G[0, 3]


@pytest.mark.parametrize("clip", [False, True])
def test_clip_sum_to_hull_keeps_the_baselined_estimate_in_the_step_rewards_range(clip):
    # with the state baseline U_hat = beta mean V_0 + sum_t WIS_t(residual_t) can leave the range
    # [sum_t min_i r_it, sum_t max_i r_it] that the per-decision weighted mean of the rewards lies in
    rng = np.random.default_rng(6)
    mem = _memory([lqr_theta(-0.39, 0.02)], 100, rng)
    est = ReturnEstimator(TB.policy, mem, EstimatorConfig(state_baseline=True, clip_sum_to_hull=clip))
    steps = mem.arrays().rewards  # LQR: one reward per action step, gamma 1
    lo, hi = steps.min(axis=0).sum(), steps.max(axis=0).sum()
    np.testing.assert_allclose(est._u_range, (lo, hi))
    thetas = np.array([lqr_theta(k, s) for k in (-0.5, -0.39, -0.3) for s in (0.01, 0.02, 0.04)])
    inside = est.evaluate(thetas)
    assert np.all((inside.u_hat > lo) & (inside.u_hat < hi))  # here the clip changes nothing
    for push in (+1.0, -1.0):  # an offset that takes the estimate out of the range on either side
        est._u_offset += push * (hi - lo)
        e = est.evaluate(thetas)
        est._u_offset -= push * (hi - lo)
        for u in (e.u_hat, e.u_hat_plain):
            if clip:
                np.testing.assert_array_equal(u, np.full(len(thetas), hi if push > 0 else lo))
            else:
                assert np.all(u > hi) if push > 0 else np.all(u < lo)
