"""Small pure helpers shared by the testbeds: the RK4 step, the positive-sigma map,
Gaussian log-densities and the padded-rollout buffers.

This module never imports rclpy.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

from isps_ros.policies import LOG_2PI, Policy, as_theta_batch

#: Smallest standard deviation of the cartpole, mountain car and acrobot policies
#: (the LQR policy of the appendix uses the same 0.001 floor).
SIGMA_FLOOR = 1e-3


def rk4(
    deriv: Callable[[np.ndarray, np.ndarray], np.ndarray],
    s: np.ndarray,
    u: np.ndarray,
    dt: float,
) -> np.ndarray:
    """One classical fourth-order Runge-Kutta step with the input held constant.

    Parameters
    ----------
    deriv : callable
        ``deriv(s, u) -> ds/dt``, vectorised: ``s`` of shape (M, ds), ``u`` of
        shape (M,), result of shape (M, ds).
    s : ndarray, shape (M, ds)
        State at the start of the step.
    u : ndarray, shape (M,)
        Input, held constant over the step (zero-order hold).
    dt : float
        Step length in seconds.

    Returns
    -------
    ndarray, shape (M, ds)
        State after ``dt`` seconds.  Local error O(dt^5), global error O(dt^4).
    """
    half = 0.5 * dt
    k1 = deriv(s, u)
    k2 = deriv(s + half * k1, u)
    k3 = deriv(s + half * k2, u)
    k4 = deriv(s + dt * k3, u)
    return s + (dt / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)


def positive_sigma(sigma_param: np.ndarray, floor: float = SIGMA_FLOOR) -> np.ndarray:
    """Standard deviation actually used for the paper's parameter ``sigma``.

    ``sigma_eff = sqrt(sigma**2 + floor**2)``: smooth everywhere, even in ``sigma``,
    never below ``floor``, and equal to ``|sigma|`` to relative error
    ``floor**2 / (2 sigma**2)`` (5e-7 at sigma = 1) once ``|sigma| >> floor``, so theta
    stays in the paper's own parameterisation.

    Parameters
    ----------
    sigma_param : ndarray or float
        The paper's sigma (any real number).
    floor : float
        Lower bound on the standard deviation.

    Returns
    -------
    ndarray or float, same shape as ``sigma_param``.
    """
    return np.sqrt(np.square(sigma_param) + floor * floor)


def d_positive_sigma(sigma_param: np.ndarray, floor: float = SIGMA_FLOOR) -> np.ndarray:
    """Derivative d sigma_eff / d sigma = sigma / sigma_eff of :func:`positive_sigma`."""
    return sigma_param / positive_sigma(sigma_param, floor)


def gaussian_log_prob(resid: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """log N(resid; 0, sigma^2), elementwise (sigma a standard deviation)."""
    z = resid / sigma
    return -0.5 * z * z - np.log(sigma) - 0.5 * LOG_2PI


def gaussian_score(resid: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Derivatives of :func:`gaussian_log_prob` w.r.t. the mean and the standard deviation.

    Returns
    -------
    d_mean : ndarray
        ``resid / sigma**2``.
    d_sigma : ndarray
        ``resid**2 / sigma**3 - 1 / sigma``.
    """
    d_mean = resid / (sigma * sigma)
    d_sigma = (resid * resid / (sigma * sigma) - 1.0) / sigma
    return d_mean, d_sigma


class RolloutBuffers:
    """Preallocated padded arrays of one batch rollout (see :class:`~isps_ros.testbeds.base.Rollout`).

    Parameters
    ----------
    M, H, ds, du : int
        Trials, horizon, state and action dimensions.
    """

    def __init__(self, M: int, H: int, ds: int, du: int = 1):
        self.states = np.zeros((M, H, ds))
        self.actions = np.zeros((M, H, du))
        self.mask = np.zeros((M, H), dtype=bool)
        self.rewards = np.zeros((M, H))
        self.log_probs = np.zeros((M, H))

    def finish(self):
        """Zero states/actions/log_probs where no action was taken; return a Rollout."""
        from isps_ros.testbeds.base import Rollout

        off = ~self.mask
        self.states[off] = 0.0
        self.actions[off] = 0.0
        self.log_probs[off] = 0.0
        return Rollout(self.states, self.actions, self.mask, self.rewards, self.log_probs)


def check_n_trials(n_trials: int) -> int:
    """Validate a trial count (a positive integer)."""
    n = int(n_trials)
    if n != n_trials or n < 1:
        raise ValueError(f"n_trials must be a positive integer, got {n_trials!r}")
    return n


class FeatureMemo:
    """Memo of a policy's theta-free features of the stored states (a mixin).

    The estimators evaluate the same stored states under hundreds of thetas per
    search; the features do not depend on theta.  An array counts as immutable
    when it owns its data and is read-only (``ReturnEstimator`` makes its
    time-major copies so); any other array is recomputed every call.
    """

    #: how many immutable state arrays keep their features memoised
    memo_size = 2

    def _memoised(self, states: np.ndarray, compute: Callable[[np.ndarray], Any]) -> Any:
        """``compute(states)``, memoised when ``states`` is an immutable array."""
        frozen = states.base is None and not states.flags.writeable
        memo = self.__dict__.setdefault("_memo", [])
        if frozen:
            for ref, value in memo:
                if ref is states:
                    return value
        value = compute(states)
        if frozen:
            memo.insert(0, (states, value))
            del memo[self.memo_size :]
        return value

    def __getstate__(self):
        state = self.__dict__.copy()
        state.pop("_memo", None)  # a cache, not state: never pickled
        return state


class FeatureGaussianPolicy(FeatureMemo, Policy):
    """u ~ N(offset(s) + K^T phi(s), sigma_eff^2), theta = (K_1, ..., K_nf, sigma).

    The Gaussian policy class of the cartpole and acrobot testbeds (appendix (ii), (iv)).
    ``sigma_eff = positive_sigma(sigma)`` (see :func:`positive_sigma`) is a standard
    deviation.  Subclasses define :meth:`features` and, optionally, :meth:`offset`.
    """

    action_dim = 1
    #: number of features nf (n_params = nf + 1)
    n_features: int

    def features(self, states: np.ndarray) -> np.ndarray:
        """phi(s): states of shape (..., ds) -> features of shape (..., nf)."""
        raise NotImplementedError

    def offset(self, states: np.ndarray) -> np.ndarray | float:
        """Fixed (parameter-free) part of the mean, shape (...) or a scalar."""
        return 0.0

    def _split(self, theta):
        batch, single = as_theta_batch(theta, self.n_params)
        return batch[:, :-1], batch[:, -1], single

    def _phi_offset(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray | float]:
        """phi(s) and offset(s), memoised for immutable arrays (:class:`FeatureMemo`)."""
        return self._memoised(states, lambda s: (self.features(s), self.offset(s)))

    def log_prob(self, theta, states, actions):
        K, sigma_p, single = self._split(theta)
        phi, off = self._phi_offset(states)
        mean = off + (K @ phi.reshape(-1, phi.shape[-1]).T).reshape(K.shape[:1] + phi.shape[:-1])  # BLAS
        sigma = positive_sigma(sigma_p)[:, None, None]
        lp = gaussian_log_prob(actions[None, ..., 0] - mean, sigma)
        return lp[0] if single else lp

    def grad_log_prob(self, theta, states, actions, out=None):
        K, sigma_p, _ = self._split(theta)
        K, sigma_p = K[0], sigma_p[0]
        phi, off = self._phi_offset(states)
        d_mean, d_sigma = gaussian_score(actions[..., 0] - (off + phi @ K), positive_sigma(sigma_p))
        out = np.empty(phi.shape[:-1] + (self.n_params,)) if out is None else out
        np.multiply(d_mean[..., None], phi, out=out[..., :-1])
        np.multiply(d_sigma, d_positive_sigma(sigma_p), out=out[..., -1])
        return out

    def sample(self, theta, states, rng):
        return self.sampler(theta)(states, rng)

    def sampler(self, theta: np.ndarray):
        """``sample`` with theta fixed: parameters are checked and split once per rollout.

        Returns
        -------
        callable
            ``draw(states (M, ds), rng) -> (actions (M, 1), log_prob (M,))``.
        """
        K, sigma_p, _ = self._split(theta)
        K = K[0]
        sigma = float(positive_sigma(sigma_p[0]))
        const = -np.log(sigma) - 0.5 * LOG_2PI
        features, offset = self.features, self.offset

        def draw(states, rng):
            e = rng.standard_normal(states.shape[0])
            mean = offset(states) + features(states) @ K
            return (mean + sigma * e)[:, None], const - 0.5 * e * e

        return draw


def rollout_with_failure(
    draw: Callable,
    s0: np.ndarray,
    deriv: Callable[[np.ndarray, np.ndarray], np.ndarray],
    dt: float,
    failed: Callable[[np.ndarray], np.ndarray],
    reward: Callable[[np.ndarray], np.ndarray],
    horizon: int,
    rng: np.random.Generator,
    fail_reward: float = -2.0,
):
    """Batch rollout of an RK4-integrated system that can fail (cartpole, acrobot).

    Step t acts at s_t, integrates one RK4 step of ``dt`` to s_{t+1}, and is scored on
    s_{t+1}: ``fail_reward`` if s_{t+1} (or an earlier state) failed, else
    ``reward(s_{t+1})``.  After the failing step the mask is False and every remaining
    step earns ``fail_reward``; failed trials are frozen (no more integration).  A state
    that is not finite (an overflowing step under a huge input) counts as failed.

    Parameters
    ----------
    draw : callable
        ``draw(states (M, ds), rng) -> (actions (M, 1), log_prob (M,))``.
    s0 : ndarray, shape (M, ds)
        Initial states.
    deriv : callable
        ``deriv(s (M, ds), u (M,)) -> ds/dt (M, ds)``.
    dt : float
        Control interval [s].
    failed : callable
        ``failed(s (M, ds)) -> bool (M,)``.
    reward : callable
        ``reward(s (M, ds)) -> (M,)``, the reward of reaching a non-failed state.
    horizon : int
        H, the number of task steps.
    rng : numpy.random.Generator
        The only source of randomness (used by ``draw``).
    fail_reward : float
        Reward of each step from the failing one on.

    Returns
    -------
    Rollout
    """
    M, ds = s0.shape
    buf = RolloutBuffers(M, horizon, ds)
    s = s0
    alive = np.ones(M, dtype=bool)
    with np.errstate(over="ignore", invalid="ignore"):  # a huge input may overflow a step
        for t in range(horizon):
            buf.states[:, t] = s
            buf.mask[:, t] = alive
            u, lp = draw(s, rng)
            buf.actions[:, t] = u
            buf.log_probs[:, t] = lp
            s_next = rk4(deriv, s, u[:, 0], dt)
            alive &= ~failed(s_next)
            buf.rewards[:, t] = np.where(alive, reward(s_next), fail_reward)
            if not alive.all():
                if not alive.any():
                    break
                s_next[~alive] = s[~alive]  # freeze failed trials
            s = s_next
    # every step after the failing one earns fail_reward (covers the early exit too)
    buf.rewards[~buf.mask] = fail_reward
    return buf.finish()
