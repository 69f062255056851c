"""The acrobot balancing testbed of the paper's appendix (iv), with its LQR-based policy.

This module never imports rclpy.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy import linalg

from isps_ros.testbeds.base import Rollout, Testbed
from isps_ros.testbeds.common import FeatureGaussianPolicy, check_n_trials, rollout_with_failure

LINK_MASS_1 = 1.0  # m1, kg
LINK_MASS_2 = 1.0  # m2, kg
LINK_LENGTH_1 = 1.0  # l1, m
LINK_LENGTH_2 = 2.0  # l2, m (enters only through lc2 and I2)
LINK_COM_POS_1 = 0.5  # lc1, m: joint 1 to the centre of mass of link 1
LINK_COM_POS_2 = 1.0  # lc2, m: joint 2 to the centre of mass of link 2
LINK_MOI_1 = 0.0833  # I1, kg m^2, about the centre of mass of link 1
LINK_MOI_2 = 0.33  # I2, kg m^2, about the centre of mass of link 2
GRAVITY = 9.81  # g, m/s^2
DT = 0.02  # seconds between control updates (one RK4 step each)
HEIGHT_FAIL = 0.5  # failure when -cos(th1) - cos(th1 + th2) < HEIGHT_FAIL
FAIL_REWARD = -2.0  # reward of every step from the failing one on
INIT_HALF_WIDTH = 0.1  # s_0 = [pi, 0, 0, 0] + U(-0.1, 0.1)^4 (rad, rad/s)
HORIZON = 400  # steps per episode
DIVERGED = 1e6  # |any state coordinate| above this (rad, rad/s) is a numerically diverged, failed trial
UPRIGHT = np.array([np.pi, 0.0, 0.0, 0.0])  # x* = [th1, th1_dot, th2, th2_dot] pointing straight up
LQR_Q = np.eye(4)  # state weight of the LQR design (state order th1, th1_dot, th2, th2_dot)
LQR_R = np.eye(1)  # input weight of the LQR design (torque, N m)

_M1, _M2, _L1, _LC1, _LC2, _I1, _I2, _G = (
    LINK_MASS_1, LINK_MASS_2, LINK_LENGTH_1, LINK_COM_POS_1, LINK_COM_POS_2, LINK_MOI_1, LINK_MOI_2, GRAVITY,
)
_M22 = _M2 * _LC2**2 + _I2  # constant entry of the mass matrix
_C = _M2 * _L1 * _LC2  # m2 l1 lc2


def acrobot_deriv(s: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Acrobot equations of motion, Sutton & Barto's "book" form (Gymnasium ``book_or_nips="book"``).

    d1 = m1 lc1^2 + m2 (l1^2 + lc2^2 + 2 l1 lc2 cos th2) + I1 + I2
    d2 = m2 (lc2^2 + l1 lc2 cos th2) + I2
    phi2 = m2 lc2 g cos(th1 + th2 - pi/2)
    phi1 = -m2 l1 lc2 th2_d^2 sin th2 - 2 m2 l1 lc2 th2_d th1_d sin th2
           + (m1 lc1 + m2 l1) g cos(th1 - pi/2) + phi2
    th2_dd = (u + d2/d1 phi1 - m2 l1 lc2 th1_d^2 sin th2 - phi2) / (m2 lc2^2 + I2 - d2^2/d1)
    th1_dd = -(d2 th2_dd + phi1) / d1

    Parameters
    ----------
    s : ndarray, shape (M, 4)
        (th1 [rad, 0 = hanging down], th1_dot [rad/s], th2 [rad, relative], th2_dot [rad/s]).
    u : ndarray, shape (M,)
        Torque at the second (actuated) joint [N m].

    Returns
    -------
    ndarray, shape (M, 4): ds/dt.
    """
    th1, dth1, th2, dth2 = s[:, 0], s[:, 1], s[:, 2], s[:, 3]
    sin2, cos2 = np.sin(th2), np.cos(th2)
    d1 = (_M1 * _LC1**2 + _M2 * (_L1**2 + _LC2**2) + _I1 + _I2) + 2.0 * _C * cos2
    d2 = _M22 + _C * cos2
    phi2 = (_M2 * _LC2 * _G) * np.sin(th1 + th2)  # = m2 lc2 g cos(th1 + th2 - pi/2)
    phi1 = -_C * sin2 * dth2 * (dth2 + 2.0 * dth1) + ((_M1 * _LC1 + _M2 * _L1) * _G) * np.sin(th1) + phi2
    r = d2 / d1
    ddth2 = (u + r * phi1 - _C * dth1 * dth1 * sin2 - phi2) / (_M22 - r * d2)
    ddth1 = -(d2 * ddth2 + phi1) / d1
    out = np.empty_like(s)
    out[:, 0] = dth1
    out[:, 1] = ddth1
    out[:, 2] = dth2
    out[:, 3] = ddth2
    return out


def acrobot_energy(s: np.ndarray) -> np.ndarray:
    """Mechanical energy [J]: 1/2 q_d^T M(q) q_d + V(q), the mass matrix of :func:`acrobot_deriv`.

    M = [[d1, d2], [d2, m2 lc2^2 + I2]],
    V = -(m1 lc1 + m2 l1) g cos th1 - m2 lc2 g cos(th1 + th2).

    Parameters
    ----------
    s : ndarray, shape (..., 4)

    Returns
    -------
    ndarray, shape (...)
    """
    th1, dth1, th2, dth2 = s[..., 0], s[..., 1], s[..., 2], s[..., 3]
    cos2 = np.cos(th2)
    d1 = _M1 * _LC1**2 + _M2 * (_L1**2 + _LC2**2 + 2 * _L1 * _LC2 * cos2) + _I1 + _I2
    d2 = _M2 * (_LC2**2 + _L1 * _LC2 * cos2) + _I2
    kinetic = 0.5 * (d1 * dth1**2 + 2 * d2 * dth1 * dth2 + _M22 * dth2**2)
    potential = -(_M1 * _LC1 + _M2 * _L1) * _G * np.cos(th1) - _M2 * _LC2 * _G * np.cos(th1 + th2)
    return kinetic + potential


def acrobot_height(s: np.ndarray) -> np.ndarray:
    """The paper's height -cos(th1) - cos(th1 + th2) (in link lengths of 1), shape (...)."""
    return -np.cos(s[..., 0]) - np.cos(s[..., 0] + s[..., 2])


def acrobot_failed(s: np.ndarray) -> np.ndarray:
    """Height below 0.5, not finite, or diverged (any |coordinate| > DIVERGED); (M, 4) -> bool (M,).

    Without torque or velocity limits an absurd policy can spin the links up to states
    of order 1e200 that are still finite; the height of such an angle is meaningless and
    the next torque overflows.  Such a state is a failure, like a non-finite one.
    """
    return ~(acrobot_height(s) >= HEIGHT_FAIL) | ~(np.abs(s) <= DIVERGED).all(axis=-1)


def acrobot_reward(s: np.ndarray) -> np.ndarray:
    """-(1 - height/2)^2 of a non-failed state; (M, 4) -> (M,)."""
    return -((1.0 - 0.5 * acrobot_height(s)) ** 2)


def acrobot_linearization() -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time (A, B) of the acrobot about the upright x* = [pi, 0, 0, 0].

    At x* the velocity terms vanish to first order, so M0 dq_dd + dG/dq dq = [0, u] with
    M0 = [[d1(0), d2(0)], [d2(0), m2 lc2^2 + I2]] and gravity torques
    G = [(m1 lc1 + m2 l1) g sin th1 + m2 lc2 g sin(th1 + th2), m2 lc2 g sin(th1 + th2)].

    Returns
    -------
    A : ndarray, shape (4, 4)
    B : ndarray, shape (4, 1)
        For the state order (th1, th1_dot, th2, th2_dot).
    """
    M0 = np.array([[_M1 * _LC1**2 + _M2 * (_L1**2 + _LC2**2 + 2 * _L1 * _LC2) + _I1 + _I2, _M22 + _C],
                   [_M22 + _C, _M22]])
    g2 = -_M2 * _LC2 * _G  # d/dth of m2 lc2 g sin(th1 + th2) at th1 + th2 = pi
    dG = np.array([[-(_M1 * _LC1 + _M2 * _L1) * _G + g2, g2], [g2, g2]])
    acc = -np.linalg.solve(M0, dG)  # d q_dd / d q
    b = np.linalg.solve(M0, np.array([0.0, 1.0]))  # d q_dd / d u
    A = np.zeros((4, 4))
    A[0, 1] = A[2, 3] = 1.0
    A[1, [0, 2]] = acc[0]
    A[3, [0, 2]] = acc[1]
    B = np.array([[0.0], [b[0]], [0.0], [b[1]]])
    return A, B


def discretize(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation: exp([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]."""
    n, m = B.shape
    E = np.zeros((n + m, n + m))
    E[:n, :n], E[:n, n:] = A, B
    F = linalg.expm(E * dt)
    return F[:n, :n], F[:n, n:]


@lru_cache(maxsize=None)
def _lqr_gain_cached(q: tuple, r: float, dt: float) -> np.ndarray:
    A, B = acrobot_linearization()
    Ad, Bd = discretize(A, B, dt)
    Q, R = np.diag(q), np.array([[r]])
    P = linalg.solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    return -K[0]


def acrobot_lqr_gain(Q: np.ndarray = LQR_Q, R: np.ndarray = LQR_R, dt: float = DT) -> np.ndarray:
    """The paper's L: discrete-time LQR gain of the linearisation about upright.

    u = L (x - x*) minimises sum_t (x_t - x*)^T Q (x_t - x*) + R u_t^2 for the
    zero-order-hold discretisation (step ``dt``) of :func:`acrobot_linearization`
    (``scipy.linalg.solve_discrete_are``).

    Parameters
    ----------
    Q : ndarray, shape (4, 4), diagonal
        State weight, default identity.
    R : ndarray, shape (1, 1)
        Torque weight, default 1.
    dt : float
        Control interval [s].

    Returns
    -------
    ndarray, shape (4,)
    """
    Q = np.asarray(Q, dtype=float)
    if not np.allclose(Q, np.diag(np.diag(Q))):
        raise ValueError("Q must be diagonal")
    return _lqr_gain_cached(tuple(np.diag(Q)), float(np.asarray(R).reshape(())), float(dt)).copy()


class AcrobotPolicy(FeatureGaussianPolicy):
    """u ~ N(L (x - x*) + K^T phi(x), sigma), theta = (K1, ..., K8, sigma).

    phi(x) = [(pi - th1) th2, th1_d th2_d, (pi - th1) th1_d, th2 th2_d,
              (pi - th1)|pi - th1|, th1_d|th1_d|, th2|th2|, th2_d|th2_d|]   (appendix (iv)).

    sigma is a standard deviation [N m]; the density uses sqrt(sigma^2 + 0.001^2).

    Parameters
    ----------
    L : ndarray, shape (4,)
        Fixed linear gain on x - x* (default: :func:`acrobot_lqr_gain`).
    """

    n_features = 8
    n_params = 9
    state_dim = 4
    param_names = ("K1", "K2", "K3", "K4", "K5", "K6", "K7", "K8", "sigma")

    def __init__(self, L: np.ndarray | None = None):
        self.L = acrobot_lqr_gain() if L is None else np.asarray(L, dtype=float)

    def offset(self, states):
        return (states - UPRIGHT) @ self.L

    def features(self, states):
        p = np.pi - states[..., 0]
        dth1, th2, dth2 = states[..., 1], states[..., 2], states[..., 3]
        return np.stack(
            [p * th2, dth1 * dth2, p * dth1, th2 * dth2,
             p * np.abs(p), dth1 * np.abs(dth1), th2 * np.abs(th2), dth2 * np.abs(dth2)],
            axis=-1,
        )


class AcrobotTestbed(Testbed):
    """Keep a two-link acrobot balanced upright (appendix (iv)).

    Description
    -----------
    Sutton & Barto's acrobot ("book" equations, as in Gymnasium) with the paper's
    constants m1 = m2 = 1 kg, l1 = 1 m, l2 = 2 m, lc1 = 0.5 m, lc2 = 1 m,
    I1 = 0.0833 kg m^2, I2 = 0.33 kg m^2, g = 9.81 m/s^2, torque at the second joint,
    integrated by one RK4 step per 0.02 s.  The policy adds learned nonlinear
    features to a fixed LQR controller: u ~ N(L (x - x*) + K^T phi(x), sigma).

    Action Space
    ------------
    Torque ``u`` [N m] at the elbow, shape (1,), unbounded.

    Observation Space
    -----------------
    =====  ==========  =====  =====================
    index  name        unit   range
    =====  ==========  =====  =====================
    0      theta1      rad    near pi (0 = hanging)
    1      theta1_dot  rad/s  unbounded
    2      theta2      rad    near 0 (relative)
    3      theta2_dot  rad/s  unbounded
    =====  ==========  =====  =====================

    The paper's order (th1, th1_dot, th2, th2_dot), not Gymnasium's.  Angles are not
    wrapped: staying above the failure height keeps th1 near pi and th2 near 0.

    Rewards
    -------
    Each of the H = 400 steps is scored on the state s_{t+1} it reaches:
    -(1 - h/2)^2 with h = -cos th1 - cos(th1 + th2) if not failed, else -2.
    Returns lie in [-800, 0].

    Starting State
    --------------
    [pi, 0, 0, 0] + U(-0.1, 0.1) in each coordinate (Gymnasium's noise).

    Episode End
    -----------
    Failure (h < 0.5) ends the actions; every remaining step earns -2.  Otherwise
    400 actions.

    Arguments
    ---------
    horizon : int, default 400
        Steps per episode.
    Q : ndarray (4, 4), default identity; R : ndarray (1, 1), default 1
        Weights of the LQR design of L.

    References
    ----------
    Tang & Abbeel (2010), appendix (iv); R. S. Sutton & A. G. Barto, "Reinforcement
    Learning: An Introduction" (1998), acrobot (the paper's [25]); M. W. Spong, "The
    swing up control problem for the acrobot", IEEE CSM 1995; Gymnasium
    ``classic_control/acrobot.py``.

    Readings of the paper
    ---------------------
    * Dynamics: the appendix's equations are garbled (d2 th2_dot for d2 th2_dd,
      "- sin(th2)" for a product with sin th2, phi_1_dot for phi1, "m2 + lc2 g" for
      m2 lc2 g) and its th2_dd omits -m2 l1 lc2 th1_d^2 sin th2 (the 1996 NIPS form).
      We use the book form, which is the exact Lagrangian model: it conserves energy.
    * L (x): L acts on the deviation x - x*, x* = [pi, 0, 0, 0]; L is the discrete LQR
      gain (Q = I, R = 1, zero-order hold at 0.02 s) of the linearisation about x*.
    * N(., sigma): sigma is a standard deviation; the density uses
      sqrt(sigma^2 + 0.001^2).
    * "close to [pi, 0, 0, 0]": + U(-0.1, 0.1) per coordinate, as Gymnasium's reset.
    * Height and reward use the paper's unit-length formula (not l2 = 2).  The reward is
      on the reached state; the failing step is the first -2 step, so the worst return
      is exactly -2 H = -800.
    * No torque or velocity limits (the paper gives none).  Undiscounted (gamma = 1).
    """

    name = "acrobot"
    return_upper_bound = 0.0  # every reward is <= 0
    step_reward_lower_bound = FAIL_REWARD  # a balanced step earns -(1 - h/2)^2 >= -0.5625 (h >= 0.5)
    state_names = ("theta1", "theta1_dot", "theta2", "theta2_dot")
    action_names = ("u",)

    def __init__(self, horizon: int = HORIZON, Q: np.ndarray = LQR_Q, R: np.ndarray = LQR_R):
        self.horizon = int(horizon)
        self.policy = AcrobotPolicy(acrobot_lqr_gain(Q, R, DT))
        self.worst_return = FAIL_REWARD * self.horizon

    def initial_state(self, M: int, rng: np.random.Generator) -> np.ndarray:
        """s_0 of M trials, shape (M, 4)."""
        return UPRIGHT + rng.uniform(-INIT_HALF_WIDTH, INIT_HALF_WIDTH, size=(M, 4))

    def rollout(self, theta: np.ndarray, n_trials: int, rng: np.random.Generator) -> Rollout:
        """Run ``n_trials`` episodes at ``theta`` (shape (9,)); one loop over time."""
        M = check_n_trials(n_trials)
        return rollout_with_failure(
            self.policy.sampler(theta),
            self.initial_state(M, rng),
            acrobot_deriv,
            DT,
            acrobot_failed,
            acrobot_reward,
            self.horizon,
            rng,
            FAIL_REWARD,
        )
