"""The cartpole testbed of the paper's appendix (ii).

This module never imports rclpy.
"""
from __future__ import annotations

import numpy as np

from isps_ros.testbeds.base import Rollout, Testbed
from isps_ros.testbeds.common import FeatureGaussianPolicy, check_n_trials, rollout_with_failure

GRAVITY = 9.81  # g, m/s^2
MASS_CART = 1.0  # m_c, kg
MASS_POLE = 0.1  # m_p, kg
HALF_LENGTH = 0.5  # l, m: distance from the pivot to the pole's centre of mass (half the pole)
TOTAL_MASS = MASS_CART + MASS_POLE  # kg
POLEMASS_LENGTH = MASS_POLE * HALF_LENGTH  # kg m
TAU = 0.02  # seconds between control updates (one RK4 step each)
X_FAIL = 2.4  # m: failure when |x| > X_FAIL
THETA_FAIL = 0.7  # rad: failure when |theta| > THETA_FAIL
X_GOAL = 0.05  # m: reward 0 when |x| < X_GOAL (and not failed)
X0_HALF_WIDTH = 0.5  # m: x(0) ~ U(-0.5, 0.5)
NOISE0_HALF_WIDTH = 0.05  # x_dot(0), theta(0), theta_dot(0) ~ U(-0.05, 0.05) (m/s, rad, rad/s)
FAIL_REWARD = -2.0  # reward of every step from the failing one on
HORIZON = 200  # steps per episode
_DEN_A = HALF_LENGTH * 4.0 / 3.0  # m, first term of the theta_dd denominator
_DEN_B = HALF_LENGTH * MASS_POLE / TOTAL_MASS  # m, coefficient of cos^2 theta in it


def cartpole_deriv(s: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Frictionless cart-pole of Barto, Sutton & Anderson (1983), as in Gymnasium.

    theta_dd = (g sin th - cos th (F + m_p l th_d^2 sin th)/(m_c + m_p))
               / (l (4/3 - m_p cos^2 th / (m_c + m_p)))
    x_dd     = (F + m_p l (th_d^2 sin th - th_dd cos th)) / (m_c + m_p)

    Parameters
    ----------
    s : ndarray, shape (M, 4)
        (x [m], x_dot [m/s], theta [rad, 0 = upright], theta_dot [rad/s]).
    F : ndarray, shape (M,)
        Horizontal force on the cart [N].

    Returns
    -------
    ndarray, shape (M, 4): ds/dt.
    """
    x_dot, theta, theta_dot = s[:, 1], s[:, 2], s[:, 3]
    sin, cos = np.sin(theta), np.cos(theta)
    temp = (F + POLEMASS_LENGTH * theta_dot * theta_dot * sin) * (1.0 / TOTAL_MASS)
    theta_acc = (GRAVITY * sin - cos * temp) / (_DEN_A - _DEN_B * cos * cos)
    out = np.empty_like(s)
    out[:, 0] = x_dot
    out[:, 1] = temp - (POLEMASS_LENGTH / TOTAL_MASS) * theta_acc * cos
    out[:, 2] = theta_dot
    out[:, 3] = theta_acc
    return out


def cartpole_energy(s: np.ndarray) -> np.ndarray:
    """Mechanical energy [J] of the cart-pole (uniform pole of length 2l, I = m_p l^2 / 3).

    E = 1/2 (m_c + m_p) x_d^2 + m_p l x_d th_d cos th + 2/3 m_p l^2 th_d^2 + m_p g l cos th.

    Parameters
    ----------
    s : ndarray, shape (..., 4)

    Returns
    -------
    ndarray, shape (...)
    """
    x_dot, theta, theta_dot = s[..., 1], s[..., 2], s[..., 3]
    return (
        0.5 * TOTAL_MASS * x_dot**2
        + POLEMASS_LENGTH * x_dot * theta_dot * np.cos(theta)
        + (2.0 / 3.0) * MASS_POLE * HALF_LENGTH**2 * theta_dot**2
        + POLEMASS_LENGTH * GRAVITY * np.cos(theta)
    )


def cartpole_failed(s: np.ndarray) -> np.ndarray:
    """|x| > 2.4 m or |theta| > 0.7 rad (or not finite); s of shape (M, 4) -> bool (M,)."""
    return ~((np.abs(s[:, 0]) <= X_FAIL) & (np.abs(s[:, 2]) <= THETA_FAIL))


def cartpole_reward(s: np.ndarray) -> np.ndarray:
    """Reward of reaching a non-failed state: 0 if |x| < 0.05 m, else -1; (M, 4) -> (M,)."""
    return np.where(np.abs(s[:, 0]) < X_GOAL, 0.0, -1.0)


class CartpolePolicy(FeatureGaussianPolicy):
    """u ~ N(K^T x, sigma), theta = (K1, K2, K3, K4, sigma), x = (x, x_dot, theta, theta_dot).

    sigma is a standard deviation [N]; the density uses sqrt(sigma^2 + 0.001^2)
    (:func:`~isps_ros.testbeds.common.positive_sigma`).
    """

    n_features = 4
    n_params = 5
    state_dim = 4
    param_names = ("K1", "K2", "K3", "K4", "sigma")

    def features(self, states):
        return states


class CartpoleTestbed(Testbed):
    """Balance a pole on a cart and bring the cart to the origin (appendix (ii)).

    Description
    -----------
    The frictionless cart-pole of Barto, Sutton & Anderson (1983) with the paper's
    constants m_p = 0.1 kg, m_c = 1.0 kg, l = 0.5 m (half the pole), g = 9.81 m/s^2,
    integrated by one fourth-order Runge-Kutta step per 0.02 s control interval
    (zero-order hold).  Linear-Gaussian policy u ~ N(K^T x, sigma).

    Action Space
    ------------
    Force ``u`` [N] on the cart, shape (1,), unbounded.

    Observation Space
    -----------------
    =====  =========  =========  =======  ======
    index  name       unit       min      max
    =====  =========  =========  =======  ======
    0      x          m          -2.4     2.4
    1      x_dot      m/s        -inf     inf
    2      theta      rad        -0.7     0.7
    3      theta_dot  rad/s      -inf     inf
    =====  =========  =========  =======  ======

    theta = 0 is upright; positive theta and positive force both point to +x.  Outside
    the min/max the trial has failed.

    Rewards
    -------
    Each of the H = 200 steps t is scored on the state s_{t+1} it leads to: -2 if the
    cartpole has failed at or before s_{t+1}, 0 if not failed and |x_{t+1}| < 0.05 m,
    -1 otherwise.  Returns lie in [-400, 0].

    Starting State
    --------------
    x ~ U(-0.5, 0.5) m; x_dot, theta, theta_dot ~ U(-0.05, 0.05) (m/s, rad, rad/s).

    Episode End
    -----------
    Failure (|x| > 2.4 m or |theta| > 0.7 rad) ends the actions: the mask is False from
    the next step on and every remaining step earns -2 (stored as rewards).  Otherwise
    200 actions.

    Arguments
    ---------
    horizon : int, default 200
        Steps per episode.

    References
    ----------
    Tang & Abbeel (2010), appendix (ii); A. G. Barto, R. S. Sutton, C. W. Anderson,
    "Neuronlike adaptive elements that can solve difficult learning control problems",
    IEEE SMC 13(5), 1983; Gymnasium ``classic_control/cartpole.py``; M. Riedmiller,
    J. Peters, S. Schaal, "Evaluation of policy gradient methods and variants on the
    cart-pole benchmark", ADPRL 2007 (the paper's [24], source of 0.7 rad, 0.05 m, RK4).

    Readings of the paper
    ---------------------
    * Dynamics: the appendix's equations, once F = u_t, are the frictionless BSA model;
      we use that model (Gymnasium's form, no friction terms).
    * N(K^T x, sigma): sigma is a standard deviation; the parameter stays sigma and the
      density uses sqrt(sigma^2 + 0.001^2) -- smooth, positive, = |sigma| to 5e-7
      relative error for |sigma| >= 1, and the 0.001 floor of the LQR policy.
    * Starting state (the paper is silent): the task is to "move the cartpole back to the
      origin", so the cart starts displaced, x ~ U(-0.5, 0.5) m, and the rest gets
      Gymnasium's U(-0.05, 0.05).
    * "balanced" = not failed; the reward is assessed on the state reached by the step,
      and the failing step itself is one of the "-2 after the failure" steps, so the
      worst return is exactly -2 H = -400.
    * Undiscounted (gamma = 1).
    * After failure the simulator stops (the state is frozen, padded with zeros).
    """

    name = "cartpole"
    return_upper_bound = 0.0  # every reward is <= 0
    step_reward_lower_bound = FAIL_REWARD  # a balanced step earns 0 or -1
    state_names = ("x", "x_dot", "theta", "theta_dot")
    action_names = ("u",)

    def __init__(self, horizon: int = HORIZON):
        self.horizon = int(horizon)
        self.policy = CartpolePolicy()
        self.worst_return = FAIL_REWARD * self.horizon

    def initial_state(self, M: int, rng: np.random.Generator) -> np.ndarray:
        """s_0 of M trials, shape (M, 4)."""
        half = np.array([X0_HALF_WIDTH, NOISE0_HALF_WIDTH, NOISE0_HALF_WIDTH, NOISE0_HALF_WIDTH])
        return rng.uniform(-half, half, size=(M, 4))

    def rollout(self, theta: np.ndarray, n_trials: int, rng: np.random.Generator) -> Rollout:
        """Run ``n_trials`` episodes at ``theta`` (shape (5,)); one loop over time."""
        M = check_n_trials(n_trials)
        return rollout_with_failure(
            self.policy.sampler(theta),
            self.initial_state(M, rng),
            cartpole_deriv,
            TAU,
            cartpole_failed,
            cartpole_reward,
            self.horizon,
            rng,
            FAIL_REWARD,
        )
