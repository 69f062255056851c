"""Stochastic policies pi_theta(u | s): the interface every testbed policy implements.

A policy is a pure function of its parameters ``theta`` (shape ``(n,)``); it holds
no parameters itself, so the estimators can evaluate the same trials under many
thetas at once (the importance weights of eq. 2.2 and 5.1 need
``log P(tau; theta) = sum_t log pi_theta(u_t | s_t)``, the dynamics cancelling).

Shapes used throughout
----------------------
``K``  number of parameter vectors evaluated at once
``M``  number of trials
``T``  number of time steps (padded to the longest trial)
``n``  number of policy parameters
``ds`` state dimension, ``du`` action dimension

This module never imports rclpy.
"""
from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

LOG_2PI = float(np.log(2.0 * np.pi))


def as_theta_batch(theta: np.ndarray, n_params: int) -> tuple[np.ndarray, bool]:
    """Return ``theta`` as a ``(K, n)`` float array and whether it was a single vector.

    Raises
    ------
    ValueError
        If the last axis is not ``n_params`` long or any value is not finite.
    """
    theta = np.asarray(theta, dtype=float)
    single = theta.ndim == 1
    batch = theta[None, :] if single else theta
    if batch.ndim != 2 or batch.shape[1] != n_params:
        raise ValueError(f"theta must have shape (n,) or (K, n) with n={n_params}, got {theta.shape}")
    if not np.all(np.isfinite(batch)):
        raise ValueError("theta must be finite")
    return batch, single


def store(values: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    """``values``, copied into ``out`` when one is given (the ``out`` convention of the policies)."""
    if out is None:
        return values
    out[...] = values
    return out


class Policy(ABC):
    """A parameterised stochastic policy pi_theta(u | s).

    Subclasses implement :meth:`log_prob`, :meth:`grad_log_prob` and :meth:`sample`
    and set :attr:`n_params`, :attr:`state_dim`, :attr:`action_dim` and
    :attr:`param_names` (the paper's own names, e.g. ``("K1", "K2")``).
    """

    #: number of policy parameters n
    n_params: int
    #: dimension of the state the policy sees
    state_dim: int
    #: dimension of one action
    action_dim: int
    #: names of the parameters in the paper's parameterisation
    param_names: tuple[str, ...]

    @abstractmethod
    def log_prob(self, theta: np.ndarray, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Per-step log pi_theta(u_t | s_t).

        Parameters
        ----------
        theta : ndarray, shape (n,) or (K, n)
        states : ndarray, shape (M, T, ds)
        actions : ndarray, shape (M, T, du)

        Returns
        -------
        ndarray, shape (M, T) for a single theta, (K, M, T) for a batch.
        """

    @abstractmethod
    def grad_log_prob(
        self, theta: np.ndarray, states: np.ndarray, actions: np.ndarray, out: np.ndarray | None = None
    ) -> np.ndarray:
        """Analytic gradient d log pi_theta(u_t | s_t) / d theta.

        Parameters
        ----------
        theta : ndarray, shape (n,)
        states : ndarray, shape (M, T, ds)
        actions : ndarray, shape (M, T, du)
        out : ndarray, shape (M, T, n), optional
            Written in place and returned (the estimators reuse one buffer).

        Returns
        -------
        ndarray, shape (M, T, n)
        """

    @abstractmethod
    def sample(
        self, theta: np.ndarray, states: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """Draw one action per state.

        Parameters
        ----------
        theta : ndarray, shape (n,)
        states : ndarray, shape (M, ds)
        rng : numpy.random.Generator
            The only source of randomness.

        Returns
        -------
        actions : ndarray, shape (M, du)
        log_prob : ndarray, shape (M,)
            log pi_theta(actions | states), the behaviour log-probability.
        """

    def trajectory_log_prob(
        self, theta: np.ndarray, states: np.ndarray, actions: np.ndarray, mask: np.ndarray
    ) -> np.ndarray:
        """Per-step log-probabilities with padded steps set to exactly 0 (probability 1).

        Parameters
        ----------
        theta : ndarray, shape (n,) or (K, n)
        states : ndarray, shape (M, T, ds)
        actions : ndarray, shape (M, T, du)
        mask : ndarray of bool, shape (M, T)
            True where an action was taken.

        Returns
        -------
        ndarray, shape (M, T) or (K, M, T)
        """
        lp = self.log_prob(theta, states, actions)
        return np.where(mask, lp, 0.0)


class LinearGaussianPolicy(Policy):
    """u ~ N(k^T s, sigma^2) with theta = (k_1, ..., k_ds, log sigma).

    A small test double for the estimators (and the reference for the
    Gaussian-policy algebra): log sigma keeps sigma positive without clipping.

    Parameters
    ----------
    state_dim : int
        Dimension ds of the state; the policy has ``ds + 1`` parameters.
    """

    action_dim = 1

    def __init__(self, state_dim: int = 1):
        self.state_dim = int(state_dim)
        self.n_params = self.state_dim + 1
        self.param_names = tuple(f"k{i + 1}" for i in range(self.state_dim)) + ("log_sigma",)

    def _split(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        batch, single = as_theta_batch(theta, self.n_params)
        return batch[:, :-1], batch[:, -1], single

    def log_prob(self, theta, states, actions):
        k, log_sigma, single = self._split(theta)
        mean = np.einsum("kd,mtd->kmt", k, states)
        sigma = np.exp(log_sigma)[:, None, None]
        z = (actions[..., 0][None] - mean) / sigma
        lp = -0.5 * z**2 - np.log(sigma) - 0.5 * LOG_2PI
        return lp[0] if single else lp

    def grad_log_prob(self, theta, states, actions, out=None):
        k, log_sigma, _ = self._split(theta)
        k, log_sigma = k[0], log_sigma[0]
        sigma = np.exp(log_sigma)
        resid = actions[..., 0] - states @ k
        d_k = (resid / sigma**2)[..., None] * states
        d_log_sigma = (resid / sigma) ** 2 - 1.0
        return store(np.concatenate([d_k, d_log_sigma[..., None]], axis=-1), out)

    def sample(self, theta, states, rng):
        k, log_sigma, _ = self._split(theta)
        k, sigma = k[0], float(np.exp(log_sigma[0]))
        mean = states @ k
        noise = rng.standard_normal(mean.shape)
        actions = (mean + sigma * noise)[:, None]
        log_prob = -0.5 * noise**2 - np.log(sigma) - 0.5 * LOG_2PI
        return actions, log_prob
