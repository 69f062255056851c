"""The mountain car testbed of the paper's appendix (iii), with its switching probit policy.

This module never imports rclpy.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.special import log_ndtr

from isps_ros.policies import LOG_2PI, Policy, as_theta_batch, store
from isps_ros.testbeds.base import Rollout, Testbed
from isps_ros.testbeds.common import RolloutBuffers, check_n_trials, d_positive_sigma, positive_sigma

FORCE = 0.001  # velocity change per step from the engine, f_t = +-1 (position units / step^2)
HILL = 0.0025  # gravity coefficient: x_dot += -HILL cos(3 (x - 0.5))
X_SHIFT = 0.5  # x(paper) = x(Sutton & Barto) + 0.5
X_MIN = -1.2 + X_SHIFT  # left wall (inelastic: velocity reset to 0), = -0.7
X_GOAL = 0.5 + X_SHIFT  # target: the episode ends once x >= X_GOAL, = 1.0
V_MAX = 0.07  # |x_dot| <= V_MAX (position units per step)
X0_LOW, X0_HIGH = -0.6 + X_SHIFT, -0.4 + X_SHIFT  # x(0) ~ U(-0.1, 0.1), x_dot(0) = 0, f_0 = +1
STEP_REWARD = -1.0  # reward of a step that does not reach the target
HORIZON = 200  # steps per episode


def mountain_car_step(x: np.ndarray, x_dot: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One step of Sutton & Barto's mountain car, shifted by +0.5 in x.

    x_dot' = bound(x_dot + 0.001 f - 0.0025 cos(3 (x - 0.5)), +-0.07)
    x'     = bound(x + x_dot', [-0.7, 1.0]); x_dot' = 0 at the left wall.

    Parameters
    ----------
    x, x_dot : ndarray, shape (M,)
        Position and velocity.
    f : ndarray, shape (M,)
        Engine direction f_t in {-1, +1} applied during the step.

    Returns
    -------
    x', x_dot' : ndarray, shape (M,)
    """
    v = np.clip(x_dot + FORCE * f - HILL * np.cos(3.0 * (x - X_SHIFT)), -V_MAX, V_MAX)
    x_new = x + v
    wall = x_new < X_MIN
    x_new = np.where(wall, X_MIN, np.minimum(x_new, X_GOAL))
    v = np.where(wall, 0.0, v)
    return x_new, v


class MountainCarPolicy(Policy):
    """Switching probit policy pi(u=1 | x, x_dot) = P(K1 sign(x_dot) x_dot^2 + K2 + eps < x).

    eps ~ N(0, sigma_eff), sigma_eff = sqrt(sigma^2 + 0.001^2) a standard deviation;
    theta = (K1, K2, sigma).  u = +1 keeps the engine direction, u = -1 reverses it
    (f_{t+1} = u_t f_t).  With z = (x - K1 sign(x_dot) x_dot^2 - K2) / sigma_eff,
    log pi(u | s) = log Phi(u z), evaluated with ``scipy.special.log_ndtr``.

    States are (x, x_dot, f); the policy reads only x and x_dot.
    """

    n_params = 3
    state_dim = 3
    action_dim = 1
    param_names = ("K1", "K2", "sigma")

    @staticmethod
    def _curve(states):
        v = states[..., 1]
        return np.sign(v) * v * v  # sign(x_dot) x_dot^2

    def log_prob(self, theta, states, actions):
        batch, single = as_theta_batch(theta, self.n_params)
        K1, K2 = batch[:, 0, None, None], batch[:, 1, None, None]
        sigma = positive_sigma(batch[:, 2])[:, None, None]
        z = (states[None, ..., 0] - K1 * self._curve(states)[None] - K2) / sigma
        lp = log_ndtr(actions[None, ..., 0] * z)
        return lp[0] if single else lp

    def grad_log_prob(self, theta, states, actions, out=None):
        batch, _ = as_theta_batch(theta, self.n_params)
        K1, K2, sigma_p = batch[0]
        sigma = positive_sigma(sigma_p)
        c = self._curve(states)
        u = actions[..., 0]
        z = (states[..., 0] - K1 * c - K2) / sigma
        w = u * z
        # d log Phi(w) / dw = phi(w) / Phi(w), in log space
        ratio = np.exp(-0.5 * w * w - 0.5 * LOG_2PI - log_ndtr(w))
        dz = u * ratio
        return store(np.stack(
            [dz * (-c / sigma), dz * (-1.0 / sigma), dz * (-z / sigma) * d_positive_sigma(sigma_p)], axis=-1
        ), out)

    def sample(self, theta, states, rng):
        return self.sampler(theta)(states, rng)

    def sampler(self, theta: np.ndarray):
        """``sample`` with theta fixed: ``draw(states (M, 3), rng) -> (actions (M, 1), log_prob (M,))``."""
        batch, _ = as_theta_batch(theta, self.n_params)
        K1, K2, sigma_p = batch[0]
        sigma = float(positive_sigma(sigma_p))

        def draw(states, rng):
            z = (states[:, 0] - K1 * self._curve(states) - K2) / sigma
            e = rng.standard_normal(states.shape[0])  # eps = sigma e; u = +1 iff eps/sigma < z
            u = np.where(e < z, 1.0, -1.0)
            return u[:, None], log_ndtr(u * z)

        return draw


class MountainCarTestbed(Testbed):
    """Drive an underpowered car out of a valley to the right hilltop (appendix (iii)).

    Description
    -----------
    Sutton & Barto's mountain car in the paper's coordinates (x shifted by +0.5, so
    the hill term is cos(3 (x - 0.5)) and the target x = 1.0).  The engine direction
    f_t in {-1, +1} starts at f_0 = +1 and the action u_t in {-1, +1} switches it:
    f_{t+1} = u_t f_t.  Policy: the switching probit
    pi(u=1 | x, x_dot) = P(K1 sign(x_dot) x_dot^2 + K2 + eps < x), eps ~ N(0, sigma).

    Action Space
    ------------
    ``u`` in {-1, +1}, shape (1,): +1 keeps the engine direction, -1 reverses it.

    Observation Space
    -----------------
    =====  =====  ====================  ======  =====
    index  name   unit                  min     max
    =====  =====  ====================  ======  =====
    0      x      position              -0.7    1.0
    1      x_dot  position per step     -0.07   0.07
    2      f      engine direction f_t  -1      +1
    =====  =====  ====================  ======  =====

    Rewards
    -------
    Each step t is scored on the position it reaches: 0 if x_{t+1} >= 1.0 (target),
    -1 otherwise; 0 for every step after the target.  Returns lie in [-200, 0].

    Starting State
    --------------
    x ~ U(-0.1, 0.1) (Sutton & Barto's U(-0.6, -0.4) shifted), x_dot = 0, f_0 = +1.

    Episode End
    -----------
    Reaching x >= 1.0 ends the actions (mask False from the next step, reward 0 there);
    otherwise 200 actions.

    Arguments
    ---------
    horizon : int, default 200
        Steps per episode.

    References
    ----------
    Tang & Abbeel (2010), appendix (iii); R. S. Sutton & A. G. Barto, "Reinforcement
    Learning: An Introduction" (1998), mountain car (the paper's [25]); Gymnasium
    ``classic_control/mountain_car.py``.

    Readings of the paper
    ---------------------
    * Coordinates: the appendix's cos(3 (x - 0.5)) and target x = 1.0 are Sutton &
      Barto's with x shifted by +0.5, so start, wall and goal are shifted too:
      x(0) ~ U(-0.1, 0.1), inelastic left wall at -0.7, |x_dot| <= 0.07.
    * Position update: the appendix writes x_{t+1} = x_t + x_dot_t; we read it as Sutton
      & Barto's x_{t+1} = x_t + x_dot_{t+1} (the model the paper cites).
    * Acceleration timing, literally: step t applies f_t (f_0 = +1) and u_t sets
      f_{t+1} = u_t f_t, so the state is (x, x_dot, f) to stay Markov; the policy reads
      (x, x_dot) only.
    * N(0, sigma): sigma is a standard deviation; the density uses
      sqrt(sigma^2 + 0.001^2) (smooth, positive, = |sigma| for |sigma| >> 0.001).
    * "0 if the car is at its target": the step reaching x >= 1.0 earns 0, as do all
      later (terminated) steps; so the worst return is -200 (never reaching it).
    * Undiscounted (gamma = 1).
    """

    name = "mountain_car"
    return_upper_bound = 0.0  # every reward is <= 0
    step_reward_lower_bound = STEP_REWARD  # 0 once the target is reached
    state_names = ("x", "x_dot", "f")
    action_names = ("u",)

    def __init__(self, horizon: int = HORIZON):
        self.horizon = int(horizon)
        self.policy = MountainCarPolicy()
        self.worst_return = STEP_REWARD * self.horizon

    def rollout(self, theta: np.ndarray, n_trials: int, rng: np.random.Generator) -> Rollout:
        """Run ``n_trials`` episodes at ``theta`` (shape (3,)); one loop over time."""
        return self.rollout_controller(self.policy.sampler(theta), n_trials, rng)

    def rollout_controller(
        self,
        draw: Callable[[np.ndarray, np.random.Generator], tuple[np.ndarray, np.ndarray]],
        n_trials: int,
        rng: np.random.Generator,
    ) -> Rollout:
        """Run episodes under any controller ``draw(states (M, 3), rng) -> (u (M, 1), log_prob (M,))``."""
        M, H = check_n_trials(n_trials), self.horizon
        buf = RolloutBuffers(M, H, 3)
        x = rng.uniform(X0_LOW, X0_HIGH, size=M)
        v = np.zeros(M)
        f = np.ones(M)
        s = np.empty((M, 3))
        running = np.ones(M, dtype=bool)
        for t in range(H):
            s[:, 0], s[:, 1], s[:, 2] = x, v, f
            buf.states[:, t] = s
            buf.mask[:, t] = running
            u, lp = draw(s, rng)
            buf.actions[:, t] = u
            buf.log_probs[:, t] = lp
            x, v = mountain_car_step(x, v, f)
            f = u[:, 0] * f
            at_goal = x >= X_GOAL
            buf.rewards[:, t] = np.where(running & ~at_goal, STEP_REWARD, 0.0)
            running &= ~at_goal
            if not running.any():
                break
        return buf.finish()
