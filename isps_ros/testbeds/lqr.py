"""The one-dimensional LQR testbed of the paper's appendix (i), with its closed form.

This module never imports rclpy.
"""
from __future__ import annotations

import numpy as np
from scipy import optimize
from scipy.special import expit

from isps_ros.policies import Policy, as_theta_batch, store
from isps_ros.testbeds.base import Rollout, Testbed
from isps_ros.testbeds.common import RolloutBuffers, check_n_trials, gaussian_log_prob, gaussian_score

A_DYN = 0.7  # x(t+1) = A_DYN x(t) + u(t) + w(t)   (dimensionless)
X0_MEAN = 0.3  # mean of x(0)
X0_STD = 0.1  # standard deviation of x(0)
W_STD = 0.01  # standard deviation of the process noise w(t)
L_LOW, L_SPAN = -1.999, 1.998  # L = L_LOW + L_SPAN / (1 + exp(K1))  in (-1.999, -0.001)
SIGMA_LOW = 0.001  # sigma = SIGMA_LOW + 1 / (1 + exp(K2))    in (0.001, 1.001)
HORIZON = 20  # steps per episode


def lqr_gain(K1: np.ndarray) -> np.ndarray:
    """L = -1.999 + 1.998 / (1 + e^K1) (appendix (i)), elementwise."""
    return L_LOW + L_SPAN * expit(-np.asarray(K1, dtype=float))


def lqr_sigma(K2: np.ndarray) -> np.ndarray:
    """sigma = 0.001 + 1 / (1 + e^K2) (appendix (i)), a standard deviation, elementwise."""
    return SIGMA_LOW + expit(-np.asarray(K2, dtype=float))


def lqr_theta(L: float, sigma: float) -> np.ndarray:
    """Inverse of (:func:`lqr_gain`, :func:`lqr_sigma`): theta = (K1, K2) giving L and sigma.

    Requires -1.999 < L < -0.001 and 0.001 < sigma < 1.001.
    """
    pL = (L - L_LOW) / L_SPAN
    ps = sigma - SIGMA_LOW
    if not (0.0 < pL < 1.0 and 0.0 < ps < 1.0):
        raise ValueError("need -1.999 < L < -0.001 and 0.001 < sigma < 1.001")
    return np.array([np.log(1.0 / pL - 1.0), np.log(1.0 / ps - 1.0)])


def _closed_form(L: np.ndarray, sigma: np.ndarray, horizon: int) -> np.ndarray:
    a2 = (A_DYN + L) ** 2
    s2 = sigma**2
    m = np.full(np.shape(L), X0_MEAN**2 + X0_STD**2)  # m_0 = E[x_0^2]
    J = np.zeros(np.shape(L))
    for _ in range(horizon):
        J -= (1.0 + L**2) * m + s2  # E[x_t^2 + u_t^2]
        m = a2 * m + s2 + W_STD**2  # m_{t+1} = (A + L)^2 m_t + sigma^2 + sigma_w^2
    return J


def lqr_expected_return(theta: np.ndarray, horizon: int = HORIZON) -> np.ndarray | float:
    """Exact expected return U(theta) of the LQR testbed.

    With u_t = L x_t + sigma e_t, the closed loop is x_{t+1} = (A + L) x_t + sigma e_t + w_t,
    so the second moment m_t = E[x_t^2] obeys

        m_0 = mu_0^2 + s_0^2,   m_{t+1} = (A + L)^2 m_t + sigma^2 + s_w^2,

    and, since E[u_t^2] = L^2 m_t + sigma^2,

        U(theta) = - sum_{t=0}^{H-1} [ (1 + L^2) m_t + sigma^2 ]

    (A = 0.7, mu_0 = 0.3, s_0 = 0.1, s_w = 0.01, H = 20; derivation in docs/testbeds.md).

    Parameters
    ----------
    theta : ndarray, shape (2,) or (K, 2)
        (K1, K2) in the paper's parameterisation.
    horizon : int
        Number of rewarded steps H.

    Returns
    -------
    float for a single theta, ndarray of shape (K,) for a batch.
    """
    batch, single = as_theta_batch(theta, 2)
    J = _closed_form(lqr_gain(batch[:, 0]), lqr_sigma(batch[:, 1]), horizon)
    return float(J[0]) if single else J


def lqr_best_gain(sigma: float, horizon: int = HORIZON) -> tuple[float, float]:
    """The best gain of the class at a fixed ``sigma``: (L, U(L, sigma)).

    L maximises the closed form over (-1.999, -0.001): a grid, then a bounded scalar
    search around the best grid point.
    """
    grid = np.linspace(L_LOW + 1e-6, L_LOW + L_SPAN - 1e-6, 2001)
    J = _closed_form(grid, np.full_like(grid, sigma), horizon)
    i = int(np.argmax(J))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    res = optimize.minimize_scalar(
        lambda L: -_closed_form(np.array(L), np.array(sigma), horizon),
        bounds=(lo, hi),
        method="bounded",
        options={"xatol": 1e-10},
    )
    return float(res.x), float(-res.fun)


def lqr_optimal_policy(horizon: int = HORIZON) -> tuple[float, float, float]:
    """The best policy of the class: (L*, sigma*, U*).

    U is decreasing in sigma, so sigma* = 0.001 (the infimum of the class, reached as
    K2 -> +inf); L* is :func:`lqr_best_gain` there.
    """
    L, U = lqr_best_gain(SIGMA_LOW, horizon)
    return L, SIGMA_LOW, U


def lqr_optimal_return(horizon: int = HORIZON) -> float:
    """sup_theta U(theta) over the policy class (see :func:`lqr_optimal_policy`)."""
    return lqr_optimal_policy(horizon)[2]


class LQRPolicy(Policy):
    """u ~ N(L x, sigma^2), L = -1.999 + 1.998/(1+e^K1), sigma = 0.001 + 1/(1+e^K2).

    Appendix (i).  theta = (K1, K2); sigma is a standard deviation.
    """

    n_params = 2
    state_dim = 1
    action_dim = 1
    param_names = ("K1", "K2")

    def _L_sigma(self, theta):
        batch, single = as_theta_batch(theta, self.n_params)
        return lqr_gain(batch[:, 0]), lqr_sigma(batch[:, 1]), single

    def log_prob(self, theta, states, actions):
        L, sigma, single = self._L_sigma(theta)
        resid = actions[None, ..., 0] - L[:, None, None] * states[None, ..., 0]
        lp = gaussian_log_prob(resid, sigma[:, None, None])
        return lp[0] if single else lp

    def grad_log_prob(self, theta, states, actions, out=None):
        batch, _ = as_theta_batch(theta, self.n_params)
        K1, K2 = batch[0]
        s1, s2 = expit(-K1), expit(-K2)
        L, sigma = L_LOW + L_SPAN * s1, SIGMA_LOW + s2
        x = states[..., 0]
        d_mean, d_sigma = gaussian_score(actions[..., 0] - L * x, sigma)
        dL_dK1 = -L_SPAN * s1 * (1.0 - s1)
        dsigma_dK2 = -s2 * (1.0 - s2)
        return store(np.stack([d_mean * x * dL_dK1, d_sigma * dsigma_dK2], axis=-1), out)

    def sample(self, theta, states, rng):
        L, sigma, _ = self._L_sigma(theta)
        L, sigma = float(L[0]), float(sigma[0])
        e = rng.standard_normal(states.shape[0])
        actions = L * states[:, 0] + sigma * e
        log_prob = gaussian_log_prob(sigma * e, sigma)
        return actions[:, None], log_prob


class LQRTestbed(Testbed):
    """Scalar linear-quadratic regulator with a linear-Gaussian policy (appendix (i)).

    Description
    -----------
    x(t+1) = 0.7 x(t) + u(t) + w(t), w(t) ~ N(0, 0.01) (standard deviation 0.01), with a
    quadratic penalty.  The policy u(t) ~ N(L x(t), sigma) has
    L = -1.999 + 1.998/(1+e^K1) and sigma = 0.001 + 1/(1+e^K2), both squashed by the
    logistic function, so theta = (K1, K2) is unconstrained.  The expected return is
    known in closed form (:func:`lqr_expected_return`), the ground truth for tests.

    Action Space
    ------------
    ``u`` in R, shape (1,), unbounded.

    Observation Space
    -----------------
    =====  =====  ======  ======
    index  name   min     max
    =====  =====  ======  ======
    0      x      -inf    inf
    =====  =====  ======  ======

    Rewards
    -------
    r_t = -(x_t^2 + u_t^2) for t = 0 .. H-1, on the state and action of step t.

    Starting State
    --------------
    x(0) ~ N(0.3, 0.1), 0.1 a standard deviation.

    Episode End
    -----------
    Always H = 20 actions; no failure.

    Arguments
    ---------
    horizon : int, default 20
        Steps per episode.

    References
    ----------
    Tang & Abbeel (2010), appendix (i); Peters & Schaal (2008), "Reinforcement learning of
    motor skills with policy gradients" (the paper's [21]).

    Readings of the paper
    ---------------------
    * N(a, b): b is a standard deviation throughout (the paper writes N(Lx, sigma)).  So
      x(0) has sd 0.1 and w(t) sd 0.01.
    * 20 time steps = 20 actions u_0..u_19 and 20 penalties on (x_t, u_t); x_20 is not
      penalised.
    * Undiscounted (gamma = 1) finite horizon, as everywhere in this project.
    * worst_return = -inf (the penalty is unbounded), so the initial-policy pool never
      rejects an LQR policy.
    """

    name = "lqr"
    return_upper_bound = 0.0  # every reward is <= 0
    state_names = ("x",)
    action_names = ("u",)
    worst_return = -np.inf

    def __init__(self, horizon: int = HORIZON):
        self.horizon = int(horizon)
        self.policy = LQRPolicy()

    def expected_return(self, theta: np.ndarray) -> np.ndarray | float:
        """Closed-form U(theta); see :func:`lqr_expected_return`."""
        return lqr_expected_return(theta, self.horizon)

    def optimal_return(self) -> float:
        """sup_theta U(theta); see :func:`lqr_optimal_policy`."""
        return lqr_optimal_return(self.horizon)

    def rollout(self, theta: np.ndarray, n_trials: int, rng: np.random.Generator) -> Rollout:
        """Run ``n_trials`` episodes at ``theta`` (shape (2,)); one loop over time."""
        M, H = check_n_trials(n_trials), self.horizon
        buf = RolloutBuffers(M, H, 1)
        x = X0_MEAN + X0_STD * rng.standard_normal(M)
        buf.mask[:] = True
        for t in range(H):
            buf.states[:, t, 0] = x
            u, lp = self.policy.sample(theta, x[:, None], rng)
            u = u[:, 0]
            buf.actions[:, t, 0] = u
            buf.log_probs[:, t] = lp
            buf.rewards[:, t] = -(x * x + u * u)
            x = A_DYN * x + u + W_STD * rng.standard_normal(M)
        return buf.finish()
