"""The testbed interface: a vectorised simulator of one task plus its policy class.

Every testbed of the paper's appendix (LQR, cartpole, mountain car, acrobot)
subclasses :class:`Testbed`.  A rollout runs M trials at once in numpy and
returns a :class:`Rollout` of padded arrays, which :meth:`Rollout.to_trials`
turns into the core's :class:`~isps_ros.trial.Trial` form.

This module never imports rclpy.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from isps_ros.policies import Policy
from isps_ros.trial import Trial


@dataclass
class Rollout:
    """M trials run under one theta, as padded arrays.

    Attributes
    ----------
    states : ndarray, shape (M, H, ds)
    actions : ndarray, shape (M, H, du)
    mask : ndarray of bool, shape (M, H)
        True where an action was taken (False after termination).
    rewards : ndarray, shape (M, H)
        Reward of every task step, including the post-failure penalty steps.
    log_probs : ndarray, shape (M, H)
        Behaviour log pi_theta(u_t | s_t); 0 where ``mask`` is False.
    """

    states: np.ndarray
    actions: np.ndarray
    mask: np.ndarray
    rewards: np.ndarray
    log_probs: np.ndarray

    @property
    def returns(self) -> np.ndarray:
        """Undiscounted return of each trial, shape (M,)."""
        return self.rewards.sum(axis=1)

    @property
    def lengths(self) -> np.ndarray:
        """Number of actions taken in each trial, shape (M,)."""
        return self.mask.sum(axis=1)

    def to_trials(
        self,
        theta: np.ndarray,
        testbed: str,
        policy_id: str,
        trial_ids: list[str],
        seed: int | None = None,
    ) -> list[Trial]:
        """Split into :class:`Trial` objects (states/actions/log_probs cut at each length)."""
        if len(trial_ids) != self.states.shape[0]:
            raise ValueError("need one trial id per trial")
        out = []
        for i, tid in enumerate(trial_ids):
            n = int(self.mask[i].sum())
            out.append(
                Trial(
                    trial_id=tid,
                    policy_id=policy_id,
                    theta=np.asarray(theta, dtype=float),
                    testbed=testbed,
                    states=self.states[i, :n],
                    actions=self.actions[i, :n],
                    rewards=self.rewards[i],
                    log_probs=self.log_probs[i, :n],
                    seed=seed,
                )
            )
        return out


class Testbed(ABC):
    """A task of the paper's appendix with its policy parameterisation.

    Attributes
    ----------
    name : str
        Registry name (``"lqr"``, ``"cartpole"``, ``"mountain_car"``, ``"acrobot"``).
    horizon : int
        H, the number of task steps.
    policy : Policy
        The policy class; theta is in the paper's own parameterisation.
    state_names : tuple of str
        Column names of the state, e.g. ``("x", "x_dot", "theta", "theta_dot")``.
    action_names : tuple of str
    worst_return : float
        The worst possible return (used by the initial-policy pool, Section 7).
    return_upper_bound : float or None
        An upper bound on the return, None where none is known.  The four paper testbeds
        have rewards <= 0, so 0; ``isps`` uses it to tell a real improvement from a tiny
        one (:attr:`~isps_ros.learners.isps.ISPSConfig.improve_fraction`).
    step_reward_lower_bound : float or None
        A lower bound on every step's reward, None where none is known (LQR's quadratic
        cost is unbounded).  ``isps`` escapes to the whole box only while its best mean is low in
        the return's range this bound gives (:attr:`~isps_ros.learners.isps.ISPSConfig.gp_escape_below`),
        and can count the trajectories of a policy that the memory does not cover at it
        (:attr:`~isps_ros.learners.isps.ISPSConfig.recommend_coverage`).
    """

    name: str
    horizon: int
    policy: Policy
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    worst_return: float
    return_upper_bound: float | None = None
    step_reward_lower_bound: float | None = None

    @abstractmethod
    def rollout(self, theta: np.ndarray, n_trials: int, rng: np.random.Generator) -> Rollout:
        """Run ``n_trials`` episodes of the full horizon at ``theta`` (shape (n,))."""
