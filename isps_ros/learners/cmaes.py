"""CMA-ES (Hansen & Ostermeier 2001; pycma) on the policy parameters, behind the learner interface.

One *evaluation* of a candidate theta is the mean (discounted) return of
``trials_per_candidate`` trials run at it (default 1), and one CMA-ES generation
has ``popsize = trials_per_iteration / trials_per_candidate`` candidates, so with
the defaults one generation costs exactly the M = 10 trials of one iteration of the
other learners: the same trial budget per iteration.  pycma minimises, so it is
told the negative returns.

Proposals and trial accounting
------------------------------
:meth:`CMAESLearner.propose` returns ONE candidate at a time with
``n_trials = trials_per_candidate`` (fewer if some of its trials are already in
memory); the runner runs them, adds them to memory and calls ``propose`` again.
A generation is therefore ``popsize`` consecutive proposals; ``diagnostics``
carries ``generation``, ``candidate`` and ``trials_per_generation`` so a runner
counts trials, not calls.

State and resume
----------------
pycma's state (mean, step size sigma, covariance, evolution paths) cannot be read
off the memory directly, so it lives in the learner.  It is however a
deterministic function of the seed and the sequence of (candidates, fitnesses)
told, and every candidate's trials are in memory.  So the learner *replays*:
starting from ``x0 = memory.policies[0].theta`` (the initial policy) and the seed
drawn from the injected rng at construction, it asks a generation, looks up each
candidate's trials in memory by its exact parameters, tells the generation once
all its candidates are evaluated (on their first ``trials_per_candidate`` trials,
in memory order), and repeats until it reaches a candidate that still needs
trials.  pycma draws its normals from a private ``numpy.random.Generator`` seeded
with that seed (option ``randn``), never from numpy's global state.  A learner
built with the same rng seed on a memory restored from a bag therefore proposes
exactly what the uninterrupted run would have.  Within one run the replay is
incremental (only new trials are looked at); a different memory object, or one
with fewer trials, triggers a replay from scratch.

The initial policy's own trials are not a CMA-ES evaluation (x0 is the mean, not a
sampled candidate); trials of parameters that are not candidates are ignored.  The final
policy (:meth:`CMAESLearner.recommend`) is the mean, not a candidate.

This module never imports rclpy.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from isps_ros.learners.base import Learner, Proposal
from isps_ros.policies import Policy
from isps_ros.trial import TrialMemory


@dataclass
class CMAESConfig:
    """Configuration of ``cmaes``: pycma's CMA-ES on theta, one generation per iteration."""

    #: trials per iteration M; one generation has trials_per_iteration / trials_per_candidate candidates
    trials_per_iteration: int = 10
    #: trials run at each candidate; its evaluation is their mean return
    trials_per_candidate: int = 1
    #: initial CMA-ES step size sigma0, in parameter units
    sigma0: float = 1.0
    #: discount gamma applied to the stored rewards (the testbeds use 1)
    gamma: float = 1.0

    def __post_init__(self):
        for name in ("trials_per_iteration", "trials_per_candidate"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.trials_per_iteration % self.trials_per_candidate:
            raise ValueError(
                f"trials_per_iteration ({self.trials_per_iteration}) must be a multiple of "
                f"trials_per_candidate ({self.trials_per_candidate})"
            )
        if self.popsize < 2:
            raise ValueError(f"CMA-ES needs at least 2 candidates per generation, got popsize {self.popsize}")
        if not (np.isfinite(self.sigma0) and self.sigma0 > 0):
            raise ValueError(f"sigma0 must be finite and > 0, got {self.sigma0!r}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma!r}")

    @property
    def popsize(self) -> int:
        """lambda, candidates per generation."""
        return int(self.trials_per_iteration // self.trials_per_candidate)


class CMAESLearner(Learner):
    """CMA-ES over theta with one-candidate-at-a-time proposals (see the module docstring).

    Parameters
    ----------
    policy : Policy
    config : CMAESConfig
    rng : numpy.random.Generator
        One integer is drawn from it at construction: pycma's seed.  Resume needs a
        learner built from an rng with the same seed.
    """

    config_class = CMAESConfig

    def __init__(self, policy: Policy, config: CMAESConfig, rng: np.random.Generator):
        _cma()  # fail here, with the install hint, rather than mid-run
        super().__init__(policy, config, rng)
        #: seed of pycma's private normal generator
        self.seed = int(rng.integers(1, 2**31 - 1))
        self._reset()

    def _reset(self) -> None:
        self.es = None  # cma.CMAEvolutionStrategy once started
        self._memory: TrialMemory | None = None
        self._seen = 0  # trials of the memory already grouped
        self._returns: dict[bytes, list[float]] = {}
        self._population: list[np.ndarray] = []
        self.generation = 0
        self.best_return = -math.inf

    def _start(self, x0: np.ndarray) -> None:
        gen = np.random.Generator(np.random.PCG64(self.seed))
        opts = {
            "popsize": self.config.popsize,
            "seed": np.nan,  # never touch numpy's global seed ...
            "randn": lambda *shape: gen.standard_normal(shape),  # ... draw from our own generator
            "verbose": -9,
            "verb_disp": 0,
            "verb_log": 0,
            "verb_filenameprefix": "",
            # a fixed trial budget ends the run, not pycma's termination tests
            "tolfun": 0,
            "tolfunhist": 0,
            "tolx": 0,
            "tolflatfitness": 10**9,
            "tolstagnation": 10**9,
            "maxiter": math.inf,
        }
        self.es = _cma().CMAEvolutionStrategy(np.array(x0, dtype=float), self.config.sigma0, opts)
        self._population = [np.array(x, dtype=float) for x in self.es.ask()]

    def _absorb(self, memory: TrialMemory) -> None:
        """Group the returns of trials not seen yet by their exact parameters."""
        if memory is not self._memory or memory.n_trials < self._seen:
            self._reset()
            self._memory = memory
        gamma = self.config.gamma
        for tr in memory.trials[self._seen :]:
            self._returns.setdefault(np.asarray(tr.theta, dtype=float).tobytes(), []).append(tr.discounted_return(gamma))
        self._seen = memory.n_trials

    def _advance(self) -> tuple[int, int]:
        """Tell every complete generation; return (pending candidate index, its trial count)."""
        k = self.config.trials_per_candidate
        while True:
            fitness = []
            for c, x in enumerate(self._population):
                rets = self._returns.get(x.tobytes(), [])
                if len(rets) < k:
                    return c, len(rets)
                fitness.append(-float(np.mean(rets[:k])))
            self.best_return = max(self.best_return, -min(fitness))
            self.es.tell(self._population, fitness)
            self.generation += 1
            self._population = [np.array(x, dtype=float) for x in self.es.ask()]

    def propose(self, memory: TrialMemory) -> Proposal:
        if memory.n_trials == 0:
            raise ValueError("the memory is empty: run trials at the initial policy first")
        self._absorb(memory)
        if self.es is None:
            self._start(memory.policies[0].theta)
        c, have = self._advance()
        theta = self._population[c].copy()
        if not np.all(np.isfinite(theta)):
            raise ValueError(f"CMA-ES produced a non-finite candidate {theta}")
        diag = {
            "generation": float(self.generation),
            "candidate": float(c),
            "popsize": float(self.config.popsize),
            "trials_per_generation": float(self.config.trials_per_iteration),
            "sigma": float(self.es.sigma),
            "best_return": float(self.best_return),
        }
        return Proposal(theta, int(self.config.trials_per_candidate - have), diag)

    def recommend(self, memory: TrialMemory) -> Proposal:
        """The final policy: CMA-ES's mean after every complete generation in memory (pycma's ``xfavorite``).

        Not :meth:`propose`, whose next candidate is a sample around the mean.
        """
        self.propose(memory)  # absorb the memory and tell every complete generation
        diag = {"generation": float(self.generation), "sigma": float(self.es.sigma),
                "best_return": float(self.best_return)}
        return Proposal(self.mean, self.config.trials_per_candidate, diag)

    @property
    def mean(self) -> np.ndarray:
        """CMA-ES's current mean (its estimate of the best theta), shape (n,)."""
        return np.array(self.es.mean, dtype=float)


__all__ = ["CMAESConfig", "CMAESLearner"]


def _cma():
    """pycma, imported on first use so that the other learners need no extra package."""
    try:
        import cma
    except ImportError as e:  # pragma: no cover - depends on the installation
        raise ImportError("the 'cmaes' learner needs pycma: pip install 'isps_ros[comparators]' (or pip install cma)") from e
    return cma
