"""Any Gymnasium environment as a testbed: ``gym:<environment id>``, e.g. ``gym:InvertedPendulum-v5``.

The policy class is chosen from the spaces (or named by a Python entry point), the
state a policy sees is the flattened observation, and every episode is seeded through
``env.reset(seed=...)`` from the testbed's one injected generator.  See
:class:`GymTestbed` for the episode semantics and :class:`GymOptions` for the options
(ROS parameters ``gym_*`` of the learner and of ``gym_sim``, CLI flags ``--gym-*``).

Gymnasium is imported when a gym testbed is built, never at import time.  This module
never imports rclpy.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field

import numpy as np
from scipy.special import logsumexp

from isps_ros.policies import LOG_2PI, Policy, as_theta_batch
from isps_ros.testbeds.base import Rollout, Testbed
from isps_ros.testbeds.common import (
    FeatureMemo, RolloutBuffers, check_n_trials, d_positive_sigma, gaussian_log_prob, gaussian_score,
    positive_sigma,
)

#: prefix of the gym testbed names
PREFIX = "gym:"


@dataclass
class GymOptions:
    """Options of a ``gym:<id>`` testbed (ignored by, and refused for, the paper's testbeds).

    The learner and every ``gym_sim`` of a run must be given the same values (the learner
    refuses trials whose log-probabilities its own policy does not reproduce).
    """

    #: gym testbeds: steps per episode H, the fixed trial length L (0 = the environment's max_episode_steps)
    gym_horizon: int = 0
    #: gym testbeds: policy class, '' = chosen from the spaces (linear-Gaussian for Box actions, softmax for Discrete), or a Python entry point 'module:callable' called as callable(observation_space, action_space)
    gym_policy: str = ""
    #: gym testbeds, built-in policies: the policy sees observation / gym_obs_scale (one value for all components or one per component; empty = 1)
    gym_obs_scale: list = field(default_factory=list)
    #: gym testbeds: lower corner of the initial-policy pool box (one value for all parameters or one per parameter; empty = the policy's default box)
    gym_pool_low: list = field(default_factory=list)
    #: gym testbeds: upper corner of the initial-policy pool box (as gym_pool_low)
    gym_pool_high: list = field(default_factory=list)


#: names of the GymOptions fields
OPTION_NAMES: tuple[str, ...] = ("gym_horizon", "gym_policy", "gym_obs_scale", "gym_pool_low", "gym_pool_high")


def is_gym_name(name) -> bool:
    """True for a ``gym:<id>`` testbed name."""
    return isinstance(name, str) and name.startswith(PREFIX) and len(name) > len(PREFIX)


def constructor_kwargs(values) -> dict:
    """GymTestbed keyword arguments from option values (a GymOptions, a RunConfig or a dict)."""
    get = values.get if isinstance(values, dict) else (lambda k, d=None: getattr(values, k, d))
    return {"horizon": int(get("gym_horizon", 0) or 0), "policy": str(get("gym_policy", "") or ""),
            "obs_scale": [float(v) for v in get("gym_obs_scale", []) or []],
            "pool_low": [float(v) for v in get("gym_pool_low", []) or []],
            "pool_high": [float(v) for v in get("gym_pool_high", []) or []]}


# --------------------------------------------------------------------------- policies


def _broadcast(values, n: int, what: str) -> np.ndarray:
    """One value for all or one per entry -> shape (n,)."""
    v = np.asarray(values, dtype=float).ravel()
    if v.size == 1:
        v = np.full(n, v[0])
    if v.size != n:
        raise ValueError(f"{what} needs 1 or {n} values, got {v.size}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{what} must be finite, got {v.tolist()}")
    return v


class _LinearFeatures(FeatureMemo):
    """phi(s) = (s_1 / c_1, ..., s_ds / c_ds, 1): the scaled observation plus a bias feature."""

    def _init_features(self, state_dim: int, obs_scale) -> None:
        self.state_dim = int(state_dim)
        self.n_features = self.state_dim + 1
        scale = _broadcast(obs_scale if len(obs_scale) else [1.0], self.state_dim, "gym_obs_scale")
        if np.any(scale == 0):
            raise ValueError(f"gym_obs_scale must be non-zero, got {scale.tolist()}")
        self.inv_scale = 1.0 / scale

    def features(self, states: np.ndarray) -> np.ndarray:
        """phi(s): shape (..., ds) -> (..., ds + 1)."""
        out = np.ones(states.shape[:-1] + (self.n_features,))
        np.multiply(states, self.inv_scale, out=out[..., :-1])
        return out

    def _phi(self, states: np.ndarray) -> np.ndarray:
        return self._memoised(states, self.features)

    def _feature_names(self, rows) -> tuple[str, ...]:
        return tuple(n for i in rows for n in [f"K_a{i}_o{j}" for j in range(self.state_dim)] + [f"b_a{i}"])


class GymGaussianPolicy(_LinearFeatures, Policy):
    """u ~ N(K phi(s) + b, diag(sigma_eff^2)): linear-Gaussian on the scaled observation, for Box actions.

    theta, in order: for each action component i, ``K_a<i>_o<j>`` (j over the observation)
    and ``b_a<i>``; then ``sigma_a<i>`` for each i.  ``sigma_eff = sqrt(sigma^2 + 0.001^2)``
    (:func:`~isps_ros.testbeds.common.positive_sigma`) is the standard deviation of
    component i, in the action's units.

    Action bounds: the policy draws an unbounded u; the simulator sends
    ``clip(u, low, high)`` to the environment and records u itself with log pi(u | s).
    The clipping is a fixed function of u, part of the environment's dynamics, so the
    likelihood ratios of the paper (eq. 2.2, where the dynamics cancel) stay exact.

    Parameters
    ----------
    state_dim : int
        ds, the flattened observation's size.
    action_dim : int
        du, the flattened action's size.
    obs_scale : sequence of float
        The policy sees ``s / obs_scale`` (1 or ds values; empty = 1).
    """

    def __init__(self, state_dim: int, action_dim: int = 1, obs_scale=()):
        self._init_features(state_dim, obs_scale)
        self.action_dim = int(action_dim)
        self.n_gain = self.action_dim * self.n_features
        self.n_params = self.n_gain + self.action_dim
        self.param_names = self._feature_names(range(self.action_dim)) + tuple(
            f"sigma_a{i}" for i in range(self.action_dim))

    def _split(self, theta):
        batch, single = as_theta_batch(theta, self.n_params)
        W = batch[:, : self.n_gain].reshape(-1, self.action_dim, self.n_features)
        return W, batch[:, self.n_gain :], single

    def _mean(self, W: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """K phi + b for K thetas: W (K, du, nf), phi (..., nf) -> (K, ..., du), one BLAS product."""
        flat = phi.reshape(-1, self.n_features) @ W.reshape(-1, self.n_features).T  # (N, K*du)
        return np.moveaxis(flat.reshape(phi.shape[:-1] + (W.shape[0], self.action_dim)), -2, 0)

    def log_prob(self, theta, states, actions):
        W, sigma_p, single = self._split(theta)
        mean = self._mean(W, self._phi(states))
        sigma = positive_sigma(sigma_p).reshape((W.shape[0],) + (1,) * (mean.ndim - 2) + (self.action_dim,))
        lp = gaussian_log_prob(actions[None] - mean, sigma).sum(axis=-1)
        return lp[0] if single else lp

    def grad_log_prob(self, theta, states, actions, out=None):
        W, sigma_p, _ = self._split(theta)
        phi = self._phi(states)
        sigma_p = sigma_p[0]
        d_mean, d_sigma = gaussian_score(actions - self._mean(W, phi)[0], positive_sigma(sigma_p))
        out = np.empty(phi.shape[:-1] + (self.n_params,)) if out is None else out
        gain = out[..., : self.n_gain].reshape(phi.shape[:-1] + (self.action_dim, self.n_features))
        np.multiply(d_mean[..., :, None], phi[..., None, :], out=gain)
        out[..., : self.n_gain] = gain.reshape(phi.shape[:-1] + (self.n_gain,))  # no-op when gain is a view
        np.multiply(d_sigma, d_positive_sigma(sigma_p), out=out[..., self.n_gain :])
        return out

    def sample(self, theta, states, rng):
        return self.sampler(theta)(states, rng)

    def sampler(self, theta):
        """``draw(states (M, ds), rng) -> (actions (M, du), log_prob (M,))`` with theta fixed."""
        W, sigma_p, _ = self._split(theta)
        Wt = W[0].T.copy()  # (nf, du)
        sigma = positive_sigma(sigma_p[0])
        const = float(-np.log(sigma).sum() - 0.5 * LOG_2PI * self.action_dim)
        features = self.features

        def draw(states, rng):
            e = rng.standard_normal((states.shape[0], self.action_dim))
            return features(states) @ Wt + sigma * e, const - 0.5 * np.einsum("md,md->m", e, e)

        return draw

    def pool_box(self, action_low=None, action_high=None) -> tuple[np.ndarray, np.ndarray]:
        """Default pool box: K and b in [-g, g], sigma in [0.1 g, 0.5 g], g = half the action range (1 if unbounded)."""
        g = np.ones(self.action_dim)
        if action_low is not None and action_high is not None:
            half = 0.5 * (np.asarray(action_high, float) - np.asarray(action_low, float)).ravel()
            g = np.where(np.isfinite(half) & (half > 0), half, 1.0)
        gains = np.repeat(g, self.n_features)
        return np.concatenate([-gains, 0.1 * g]), np.concatenate([gains, 0.5 * g])


class GymSoftmaxPolicy(_LinearFeatures, Policy):
    """P(u = k | s) = softmax_k(z), z_0 = 0, z_k = K_k phi(s) + b_k (k = 1..n-1): for Discrete(n) actions.

    Action 0's logit is fixed at 0 (the softmax is unchanged by adding one number to every
    logit, so this removes the one direction that changes nothing).  theta, in order: for
    k = 1..n-1, ``K_a<k>_o<j>`` and ``b_a<k>``.  The recorded action is the index k (as a
    float); the environment gets ``start + k``.

    Parameters
    ----------
    state_dim : int
    n_actions : int
        n >= 2.
    obs_scale : sequence of float
    """

    action_dim = 1

    def __init__(self, state_dim: int, n_actions: int, obs_scale=()):
        if n_actions < 2:
            raise ValueError(f"a softmax policy needs at least 2 actions, got {n_actions}")
        self._init_features(state_dim, obs_scale)
        self.n_actions = int(n_actions)
        self.n_params = (self.n_actions - 1) * self.n_features
        self.param_names = self._feature_names(range(1, self.n_actions))

    def _logits(self, theta_batch: np.ndarray, phi: np.ndarray) -> np.ndarray:
        """z for K thetas: (K, n_params), phi (..., nf) -> (K, ..., n)."""
        W = theta_batch.reshape(-1, self.n_features)  # (K*(n-1), nf)
        flat = phi.reshape(-1, self.n_features) @ W.T
        z = np.moveaxis(flat.reshape(phi.shape[:-1] + (theta_batch.shape[0], self.n_actions - 1)), -2, 0)
        return np.concatenate([np.zeros(z.shape[:-1] + (1,)), z], axis=-1)

    def _index(self, actions: np.ndarray) -> np.ndarray:
        a = actions[..., 0]
        k = np.rint(a).astype(int)
        if np.any(k != a) or np.any((k < 0) | (k >= self.n_actions)):
            raise ValueError(f"discrete actions must be integers 0..{self.n_actions - 1}")
        return k

    def log_prob(self, theta, states, actions):
        batch, single = as_theta_batch(theta, self.n_params)
        z = self._logits(batch, self._phi(states))
        k = self._index(actions)
        lp = np.take_along_axis(z, np.broadcast_to(k[None, ..., None], z.shape[:-1] + (1,)), axis=-1)[..., 0]
        lp = lp - logsumexp(z, axis=-1)
        return lp[0] if single else lp

    def grad_log_prob(self, theta, states, actions, out=None):
        batch, _ = as_theta_batch(theta, self.n_params)
        phi = self._phi(states)
        z = self._logits(batch, phi)[0]
        p = np.exp(z - logsumexp(z, axis=-1, keepdims=True))
        g = -p[..., 1:]
        k = self._index(actions)
        g += np.arange(1, self.n_actions) == k[..., None]  # one-hot(k) - p, for k = 1..n-1
        out = np.empty(phi.shape[:-1] + (self.n_params,)) if out is None else out
        out[...] = (g[..., :, None] * phi[..., None, :]).reshape(phi.shape[:-1] + (self.n_params,))
        return out

    def sample(self, theta, states, rng):
        return self.sampler(theta)(states, rng)

    def sampler(self, theta):
        """``draw(states (M, ds), rng) -> (actions (M, 1), log_prob (M,))``: inverse CDF, one uniform per state."""
        batch, _ = as_theta_batch(theta, self.n_params)
        Wt = batch[0].reshape(self.n_actions - 1, self.n_features).T.copy()
        features = self.features

        def draw(states, rng):
            u = rng.random(states.shape[0])
            z = np.concatenate([np.zeros((states.shape[0], 1)), features(states) @ Wt], axis=1)
            logp = z - logsumexp(z, axis=1, keepdims=True)
            k = np.minimum((np.cumsum(np.exp(logp), axis=1) < u[:, None]).sum(axis=1), self.n_actions - 1)
            return k[:, None].astype(float), logp[np.arange(states.shape[0]), k]

        return draw

    def pool_box(self, action_low=None, action_high=None) -> tuple[np.ndarray, np.ndarray]:
        """Default pool box: every parameter in [-1, 1]."""
        return -np.ones(self.n_params), np.ones(self.n_params)


def load_entry_point(text: str):
    """The object named by a Python entry point ``'module.sub:attr.attr'``.

    Raises
    ------
    ValueError
        Malformed text, a module that cannot be imported or a missing attribute.
    """
    module, sep, attr = str(text).partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"gym_policy {text!r} is not an entry point 'module:callable'")
    try:
        obj = importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"gym_policy {text!r}: cannot import {module!r} ({exc})") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"gym_policy {text!r}: {module!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise ValueError(f"gym_policy {text!r} is not callable")
    return obj


# --------------------------------------------------------------------------- the testbed


class GymTestbed(Testbed):
    """A Gymnasium environment as a testbed: episodes of H steps under a linear policy class.

    Description
    -----------
    ``gymnasium.make(env_id)`` (with ``max_episode_steps=H`` when ``horizon`` is given),
    one environment per testbed, episodes run one after another.  The state a policy sees
    is ``gymnasium.spaces.flatten(observation_space, obs)`` as float64.

    Action Space
    ------------
    Box: the policy's draw u (flattened, shape (du,)) is recorded; the environment gets
    ``clip(u, low, high)`` reshaped to the space.  Discrete(n): the index k is recorded
    as one float; the environment gets ``start + k``.  Other spaces need a user policy
    with an ``env_action(u)`` method.

    Observation Space
    -----------------
    Any space ``gymnasium.spaces.flatten`` handles (Box, Discrete as one-hot, Dict, ...);
    the state columns are ``o0 .. o<ds-1>``, the action columns ``a0 .. a<du-1>``.

    Rewards
    -------
    The environment's reward of each step.  After termination (``terminated``: an
    absorbing state of the task) no more actions are taken and every remaining step of
    the fixed horizon carries reward 0, so the return is the Gymnasium episode return.
    A truncation before H (the environment's own) is treated the same way.

    Starting State
    --------------
    ``env.reset(seed=k)`` with k drawn from the testbed's generator for each episode
    (``rng.integers(0, 2**31 - 1)``), so an episode is replayed from the generator alone.

    Episode End
    -----------
    ``terminated`` or ``truncated`` (Gymnasium semantics; the TimeLimit truncation is at
    H), or H actions.

    Arguments
    ---------
    env_id : str
        A registered Gymnasium id, e.g. ``Pendulum-v1``, ``CartPole-v1``, ``InvertedPendulum-v5``.
    horizon : int
        H (0 = ``env.spec.max_episode_steps``).
    policy : str
        '' (chosen from the spaces: :class:`GymGaussianPolicy` for Box actions,
        :class:`GymSoftmaxPolicy` for Discrete) or an entry point ``'module:callable'``
        called as ``callable(observation_space, action_space)`` returning a
        :class:`~isps_ros.policies.Policy`.
    obs_scale : sequence of float
        Observation scaling of the built-in policies.
    pool_low, pool_high : sequence of float
        Initial-policy pool box (default: the policy's ``pool_box``).

    References
    ----------
    Gymnasium (Farama Foundation), ``Env.step``/``reset`` semantics; Tang & Abbeel (2010),
    Section 7 for the initial-policy pool.

    Readings
    --------
    * The pool has no worst-return rejection here (``worst_return`` is None): a generic
      environment's worst return is unknown, so the 10 pool policies are 10 uniform draws
      from the pool box.
    """

    def __init__(self, env_id: str, horizon: int = 0, policy: str = "", obs_scale=(), pool_low=(), pool_high=()):
        try:
            import gymnasium
        except ImportError:
            raise ValueError("gym testbeds need gymnasium: pip install 'gymnasium[mujoco]'") from None
        if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 0:
            raise ValueError(f"gym_horizon must be an integer >= 0, got {horizon!r}")
        self.env_id = str(env_id)
        self.name = PREFIX + self.env_id
        kwargs = {"max_episode_steps": int(horizon)} if horizon else {}
        try:
            self.env = gymnasium.make(self.env_id, **kwargs)
        except Exception as exc:  # gymnasium.error.* / ImportError of an extra / bad id
            raise ValueError(f"testbed {self.name!r}: gymnasium.make({self.env_id!r}) failed: "
                             f"{type(exc).__name__}: {exc}") from None
        self.horizon = int(horizon) or int(self.env.spec.max_episode_steps or 0)
        if self.horizon < 1:
            raise ValueError(f"testbed {self.name!r} has no max_episode_steps; set gym_horizon")
        spaces = gymnasium.spaces
        self._spaces = spaces
        self.observation_space, self.action_space = self.env.observation_space, self.env.action_space
        ds = int(spaces.flatdim(self.observation_space))
        if policy:
            if len(obs_scale):
                raise ValueError("gym_obs_scale applies to the built-in policies only (gym_policy is set)")
            self.policy = load_entry_point(policy)(self.observation_space, self.action_space)
            if not isinstance(self.policy, Policy):
                raise ValueError(f"gym_policy {policy!r} returned {type(self.policy).__name__}, not an "
                                 "isps_ros.policies.Policy")
        elif isinstance(self.action_space, spaces.Box):
            self.policy = GymGaussianPolicy(ds, int(np.prod(self.action_space.shape)), obs_scale)
        elif isinstance(self.action_space, spaces.Discrete):
            self.policy = GymSoftmaxPolicy(ds, int(self.action_space.n), obs_scale)
        else:
            raise ValueError(f"testbed {self.name!r}: no built-in policy for a {type(self.action_space).__name__} "
                             "action space; name one with gym_policy")
        if getattr(self.policy, "state_dim", ds) != ds:
            raise ValueError(f"gym_policy: state_dim {self.policy.state_dim}, the flattened observation has {ds}")
        self.state_names = tuple(f"o{j}" for j in range(ds))
        self.action_names = tuple(f"a{i}" for i in range(int(self.policy.action_dim)))
        self.worst_return = None
        self._pool_low, self._pool_high = list(pool_low), list(pool_high)
        if isinstance(self.action_space, spaces.Box):
            self._low = self.action_space.low.astype(float).ravel()
            self._high = self.action_space.high.astype(float).ravel()

    # ------------------------------------------------------------------ helpers
    def pool_box(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of the initial-policy pool, each shape (n_params,)."""
        n = self.policy.n_params
        default = None
        if hasattr(self.policy, "pool_box"):
            box = self.policy.pool_box(*((self._low, self._high) if hasattr(self, "_low") else ()))
            default = tuple(np.asarray(b, dtype=float) for b in box)
        if default is None and not (self._pool_low and self._pool_high):
            raise ValueError(f"testbed {self.name!r}: the policy has no pool_box(); set gym_pool_low and gym_pool_high")
        low = _broadcast(self._pool_low, n, "gym_pool_low") if self._pool_low else default[0]
        high = _broadcast(self._pool_high, n, "gym_pool_high") if self._pool_high else default[1]
        if not np.all(low < high):
            raise ValueError(f"testbed {self.name!r}: the pool box needs low < high everywhere, got {low} / {high}")
        return low, high

    def observe(self, obs) -> np.ndarray:
        """The state the policy sees: the flattened observation, float64, shape (ds,)."""
        return np.asarray(self._spaces.flatten(self.observation_space, obs), dtype=float).ravel()

    def env_action(self, u: np.ndarray):
        """What ``env.step`` gets for the recorded action ``u`` (shape (du,))."""
        if hasattr(self.policy, "env_action"):
            return self.policy.env_action(u)
        space = self.action_space
        if isinstance(space, self._spaces.Discrete):
            return int(space.start) + int(u[0])
        return np.clip(u, self._low, self._high).reshape(space.shape).astype(space.dtype)

    def rollout(self, theta: np.ndarray, n_trials: int, rng: np.random.Generator) -> Rollout:
        """Run ``n_trials`` episodes at ``theta``, one after another (see the class docstring)."""
        M = check_n_trials(n_trials)
        pol = self.policy
        draw = pol.sampler(theta) if hasattr(pol, "sampler") else (lambda s, g: pol.sample(theta, s, g))
        buf = RolloutBuffers(M, self.horizon, len(self.state_names), len(self.action_names))
        env = self.env
        for m in range(M):
            obs, _ = env.reset(seed=int(rng.integers(0, 2**31 - 1)))
            for t in range(self.horizon):
                s = self.observe(obs)
                u, lp = draw(s[None], rng)
                buf.states[m, t], buf.actions[m, t], buf.log_probs[m, t] = s, u[0], lp[0]
                buf.mask[m, t] = True
                obs, r, terminated, truncated, _ = env.step(self.env_action(u[0]))
                buf.rewards[m, t] = float(r)
                if terminated or truncated:
                    break
        if not np.all(np.isfinite(buf.rewards)):
            raise ValueError(f"testbed {self.name!r}: the environment returned a non-finite reward")
        return buf.finish()


def make_gym(name: str, **options) -> GymTestbed:
    """``GymTestbed`` from a ``gym:<id>`` name and GymOptions values (``gym_horizon=...``)."""
    if not is_gym_name(name):
        raise ValueError(f"{name!r} is not a gym testbed name (gym:<environment id>)")
    unknown = set(options) - set(OPTION_NAMES)
    if unknown:
        raise ValueError(f"unknown gym testbed options {sorted(unknown)}; valid: {', '.join(OPTION_NAMES)}")
    return GymTestbed(name[len(PREFIX):], **constructor_kwargs(options))


__all__ = ["PREFIX", "GymOptions", "OPTION_NAMES", "GymGaussianPolicy", "GymSoftmaxPolicy", "GymTestbed",
           "constructor_kwargs", "is_gym_name", "load_entry_point", "make_gym"]
