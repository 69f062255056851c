"""The one learner interface shared by the experiments and the ROS learner node.

A learner looks at the trial memory and proposes the next policy to try and how
many trials to run there.  It never runs trials itself.

This module never imports rclpy.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from isps_ros.policies import Policy
from isps_ros.trial import TrialMemory


@dataclass
class Proposal:
    """The next policy to run.

    Attributes
    ----------
    theta : ndarray, shape (n,)
        Parameters, in the paper's parameterisation.
    n_trials : int
        How many trials to run at ``theta``.
    diagnostics : dict
        Named numbers (``u_hat``, ``ess``, ``candidates_tried``, ``evaluations``...).
    """

    theta: np.ndarray
    n_trials: int
    diagnostics: dict[str, float] = field(default_factory=dict)


class Learner(ABC):
    """Base class: fill in :meth:`propose`.

    Parameters
    ----------
    policy : Policy
        The policy class of the testbed.
    config : dataclass
        The learner's one configuration object.
    rng : numpy.random.Generator
        The only source of randomness (unused by deterministic learners).
    """

    def __init__(self, policy: Policy, config, rng: np.random.Generator):
        self.policy = policy
        self.config = config
        self.rng = rng

    @abstractmethod
    def propose(self, memory: TrialMemory) -> Proposal:
        """The next theta to try, given every trial so far (memory is non-empty)."""

    def restore(self, values: dict) -> None:
        """Take back state kept between proposals from the last recorded progress values (resume).

        ``values`` is the progress message of the last iteration a bag recorded: the
        diagnostics of the proposal made after it, and its theta as ``theta_<name>``.
        Default: nothing (learners whose proposals are a function of the memory).
        """

    def recommend(self, memory: TrialMemory) -> Proposal:
        """The policy to hand over when the run ends (the final policy); default: :meth:`propose`."""
        return self.propose(memory)
