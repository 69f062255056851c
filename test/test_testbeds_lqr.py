"""LQR testbed: Monte Carlo return vs the closed form, the optimum, the policy density."""
import numpy as np
import pytest
from scipy.stats import norm

from isps_ros.testbeds import make
from isps_ros.testbeds.lqr import (
    LQRPolicy,
    lqr_best_gain,
    lqr_expected_return,
    lqr_gain,
    lqr_optimal_policy,
    lqr_optimal_return,
    lqr_sigma,
    lqr_theta,
)


@pytest.mark.parametrize("theta", [(0.0, 0.0), (-1.0, 2.0), (1.5, -1.0), (2.5, 0.5)])
def test_monte_carlo_mean_matches_closed_form(theta):
    tb = make("lqr")
    R = tb.rollout(np.array(theta), 4000, np.random.default_rng(1)).returns
    se = R.std(ddof=1) / np.sqrt(R.size)
    assert abs(R.mean() - lqr_expected_return(np.array(theta))) < 3 * se


def test_closed_form_is_sensitive_to_the_gain():
    # the test above can fail: a wrong closed form differs by many standard errors
    th = np.array([[0.0, 0.0], [2.5, 0.5]])
    J = lqr_expected_return(th)
    assert J.shape == (2,) and J[1] < J[0] - 1.0


def test_closed_form_by_hand_for_one_step():
    # H = 1: U = -(1 + L^2) E[x0^2] - sigma^2 with E[x0^2] = 0.3^2 + 0.1^2
    th = np.array([0.3, -0.4])
    L, s = lqr_gain(0.3), lqr_sigma(-0.4)
    assert lqr_expected_return(th, horizon=1) == pytest.approx(-(1 + L**2) * 0.1 - s**2)


def test_squashing_formulas_and_inverse():
    assert lqr_gain(0.0) == pytest.approx(-1.999 + 0.999)
    assert lqr_sigma(0.0) == pytest.approx(0.501)
    assert lqr_gain(-50.0) == pytest.approx(-0.001) and lqr_gain(50.0) == pytest.approx(-1.999)
    K = lqr_theta(-0.5, 0.2)
    assert lqr_gain(K[0]) == pytest.approx(-0.5) and lqr_sigma(K[1]) == pytest.approx(0.2)


def test_optimum_is_the_riccati_gain_and_dominates():
    L, sigma, U = lqr_optimal_policy()
    # stationary Riccati gain of x' = 0.7x + u, Q = R = 1: P^2 - 0.49P - 1 = 0, L = -0.7P/(1+P)
    P = (0.49 + np.sqrt(0.49**2 + 4)) / 2
    assert L == pytest.approx(-0.7 * P / (1 + P), abs=2e-3)
    assert sigma == 0.001 and U == lqr_optimal_return()
    thetas = np.random.default_rng(0).uniform(-4, 4, size=(500, 2))
    assert np.all(lqr_expected_return(thetas) <= U)
    assert lqr_expected_return(lqr_theta(L, 0.0010001)) == pytest.approx(U, abs=1e-6)


def test_best_gain_at_a_fixed_sigma_maximises_the_closed_form_and_u_falls_with_sigma():
    gains = np.linspace(-1.99, -0.01, 3001)
    previous = np.inf
    for sigma in (0.0011, 0.01, 0.05, 0.3):  # lqr_theta needs sigma > 0.001
        L, U = lqr_best_gain(sigma)
        grid = lqr_expected_return(np.stack([lqr_theta(g, sigma) for g in gains]))
        assert U >= grid.max() - 1e-12 and U == pytest.approx(float(lqr_expected_return(lqr_theta(L, sigma))), abs=1e-9)
        assert U < previous  # U is decreasing in sigma (the reason sigma* is the class's infimum)
        previous = U
    assert lqr_best_gain(0.001) == (lqr_optimal_policy()[0], lqr_optimal_return())


def test_log_prob_matches_scipy_for_a_batch_of_thetas():
    pol = LQRPolicy()
    rng = np.random.default_rng(3)
    states, actions = rng.normal(size=(4, 6, 1)), rng.normal(size=(4, 6, 1))
    thetas = rng.normal(size=(5, 2))
    lp = pol.log_prob(thetas, states, actions)
    assert lp.shape == (5, 4, 6)
    for k, th in enumerate(thetas):
        ref = norm.logpdf(actions[..., 0], loc=lqr_gain(th[0]) * states[..., 0], scale=lqr_sigma(th[1]))
        np.testing.assert_allclose(lp[k], ref, rtol=1e-12)
        np.testing.assert_allclose(pol.log_prob(th, states, actions), ref, rtol=1e-12)
