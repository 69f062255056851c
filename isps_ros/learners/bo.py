"""Bayesian optimisation (scikit-optimize) over theta, behind the learner interface: the ``bo`` comparator.

What a user with an off-the-shelf optimiser would run: scikit-optimize's
``gp_minimize`` recipe -- a Gaussian process with a Matern-5/2 kernel and Gaussian
noise (``cook_estimator("GP", noise="gaussian")``), expected improvement, the
acquisition maximised by L-BFGS from random starts, ``n_initial_points`` random
evaluations first -- through its ask/tell :class:`skopt.Optimizer`, which is what
``gp_minimize`` drives.  One *evaluation* is one batch of ``trials_per_iteration``
(M) trials at one theta, told as the negative mean return (skopt minimises).  The
initial policy's batch (iteration 1) is the first evaluation, as ``gp_minimize``'s
``x0``.  BO uses each trial once, through its batch mean; it does not look inside
trajectories.  The final policy (:meth:`BayesOptLearner.recommend`) is the evaluated theta
with the best batch mean, what ``gp_minimize`` returns.

Search box
----------
BO needs a box.  By default it is the testbed's Section-7 pool box
(:data:`isps_ros.testbeds.pool.POOL_BOXES`) widened ``box_scale`` times about its
centre (2: twice its width), so the pool's policies lie well inside it; for a testbed
without a pool box, ``theta0 +- box_scale * max(1, |theta0|)``.  An initial policy outside the box is clipped onto it
for the GP (its batch is still the one run at the real initial policy).

State and resume
----------------
The proposal is a deterministic function of the memory and the seed: every call builds
an optimiser seeded with ``seed + (number of evaluations)`` and tells it every complete
batch in memory (grouped by exact parameters, in memory order), then asks.  A run
resumed from a bag proposes what the uninterrupted run would have.

This module never imports rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from isps_ros.learners.base import Learner, Proposal
from isps_ros.policies import Policy
from isps_ros.surrogate import search_box
from isps_ros.trial import TrialMemory


@dataclass
class BOConfig:
    """Configuration of ``bo``: scikit-optimize's GP-EI on theta, one evaluation per M-trial batch."""

    #: trials per evaluation (one iteration) M
    trials_per_iteration: int = 10
    #: acquisition function (skopt: "EI", "PI", "LCB", "gp_hedge")
    acq_func: str = "EI"
    #: random evaluations before the GP drives the search (the initial policy's batch counts as one)
    n_initial_points: int = 10
    #: exploration margin xi of EI / PI
    xi: float = 0.01
    #: search box: the testbed's pool box widened this many times about its centre
    box_scale: float = 2.0
    #: discount gamma applied to the stored rewards (the testbeds use 1)
    gamma: float = 1.0

    def __post_init__(self):
        if int(self.trials_per_iteration) != self.trials_per_iteration or self.trials_per_iteration < 1:
            raise ValueError(f"trials_per_iteration must be an integer >= 1, got {self.trials_per_iteration!r}")
        if self.acq_func not in ("EI", "PI", "LCB", "gp_hedge"):
            raise ValueError(f"acq_func must be EI, PI, LCB or gp_hedge, got {self.acq_func!r}")
        if int(self.n_initial_points) != self.n_initial_points or self.n_initial_points < 1:
            raise ValueError(f"n_initial_points must be an integer >= 1, got {self.n_initial_points!r}")
        if not self.box_scale > 0:
            raise ValueError(f"box_scale must be > 0, got {self.box_scale!r}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma!r}")


class BayesOptLearner(Learner):
    """scikit-optimize GP-EI over theta (module docstring).

    Parameters
    ----------
    policy : Policy
    config : BOConfig
    rng : numpy.random.Generator
        One integer is drawn from it at construction: the optimiser's base seed.
    """

    config_class = BOConfig

    def __init__(self, policy: Policy, config: BOConfig, rng: np.random.Generator):
        _skopt()  # fail here, with the install hint, rather than mid-run
        super().__init__(policy, config, rng)
        self.seed = int(rng.integers(0, 2**31 - 1 - 10**6))

    def evaluations(self, memory: TrialMemory) -> tuple[list[np.ndarray], list[float]]:
        """Every complete batch in memory: its theta and mean return, in memory order."""
        M = self.config.trials_per_iteration
        R = memory.returns(self.config.gamma)
        idx = memory.arrays().policy_index
        xs, ys = [], []
        for j, p in enumerate(memory.policies):
            r = R[idx == j]
            if r.size >= M:
                xs.append(np.array(p.theta, dtype=float))
                ys.append(float(np.mean(r[:M])))
        return xs, ys

    def propose(self, memory: TrialMemory) -> Proposal:
        if memory.n_trials == 0:
            raise ValueError("the memory is empty: run trials at the initial policy first")
        skopt = _skopt()
        cfg = self.config
        xs, ys = self.evaluations(memory)
        low, high = search_box(cfg.box_scale, memory.testbed, memory.policies[0].theta)
        space = [skopt.space.Real(float(lo), float(hi)) for lo, hi in zip(low, high)]
        opt = skopt.Optimizer(
            space,
            base_estimator=skopt.utils.cook_estimator("GP", space=space, random_state=self.seed, noise="gaussian"),
            n_initial_points=cfg.n_initial_points,
            acq_func=cfg.acq_func,
            acq_optimizer="lbfgs",
            acq_func_kwargs={"xi": cfg.xi},
            random_state=self.seed + len(xs),
        )
        best = int(np.argmax(ys)) if ys else 0
        if xs:
            opt.tell([list(np.clip(x, low, high)) for x in xs], [-y for y in ys])
        theta = np.array(opt.ask(), dtype=float)
        diag = {
            "evaluations": float(len(xs)),
            "best_return": float(ys[best]) if ys else float("nan"),
        }
        for i, v in enumerate(xs[best] if xs else theta):
            diag[f"best_theta_{i}"] = float(v)
        return Proposal(theta, cfg.trials_per_iteration, diag)

    def recommend(self, memory: TrialMemory) -> Proposal:
        """The final policy: the evaluation with the best batch mean, as ``gp_minimize`` returns (``res.x``).

        Not :meth:`propose`, whose next expected-improvement point is an exploratory step.
        """
        xs, ys = self.evaluations(memory)
        if not xs:
            raise ValueError(f"no complete batch of {self.config.trials_per_iteration} trials in memory yet")
        best = int(np.argmax(ys))
        return Proposal(xs[best], self.config.trials_per_iteration,
                        {"evaluations": float(len(xs)), "best_return": float(ys[best])})


def _skopt():
    """scikit-optimize, imported on first use so that the other learners need no extra package."""
    try:
        import skopt
        import skopt.utils  # noqa: F401
    except ImportError as e:  # pragma: no cover - depends on the installation
        raise ImportError("the 'bo' learner needs scikit-optimize: pip install 'isps_ros[comparators]' "
                          "(or pip install scikit-optimize)") from e
    return skopt


__all__ = ["BOConfig", "BayesOptLearner"]
