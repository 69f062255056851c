"""Initial-policy pools (Section 7): random policies that do not achieve the worst return.

"For each testbed we randomly generated a pool of initial policies until one is found
that does not achieve the worst case return."  A candidate theta is drawn from the
testbed's box :data:`POOL_BOXES` (uniform, paper's parameterisation) and rejected if
the mean return of ``n_eval_trials`` seeded trials equals ``Testbed.worst_return``,
i.e. every one of those trials was as bad as possible.

Seeding: candidate parameters come from ``np.random.default_rng(seed)``; candidate
number i (0-based, counting rejected ones) is evaluated with
``np.random.default_rng([seed, i])``, so every decision can be replayed alone.

This module never imports rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from isps_ros.testbeds import make
from isps_ros.testbeds.base import Testbed

#: Per testbed, the (low, high) box each parameter of a candidate is drawn uniformly from.
POOL_BOXES: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    # K1, K2: L in (-1.76, -0.24), sigma in (0.12, 0.88)
    "lqr": ((-2.0, -2.0), (2.0, 2.0)),
    # K1 [N/m], K2 [N s/m], K3 [N/rad], K4 [N s/rad], sigma [N]
    "cartpole": ((-5.0, -5.0, -50.0, -10.0, 0.1), (5.0, 5.0, 50.0, 10.0, 2.0)),
    # K1 [steps^2 / position], K2 [position], sigma [position]
    "mountain_car": ((-300.0, -0.7, 0.01), (300.0, 1.0, 0.5)),
    # K1..K8 [N m per feature unit] (corrections to the LQR gain, |L| ~ 40-210), sigma [N m]
    "acrobot": ((-1.0,) * 8 + (0.1,), (1.0,) * 8 + (2.0,)),
}

#: Trials per candidate in the rejection test.
N_EVAL_TRIALS = 5


@dataclass
class Pool:
    """Result of :func:`draw_pool`.

    Attributes
    ----------
    thetas : ndarray, shape (n, n_params)
        The accepted policies, in the paper's parameterisation.
    candidate_index : ndarray of int, shape (n,)
        Index i of each accepted candidate (its evaluation seed is ``[seed, i]``).
    n_candidates : int
        Candidates drawn in total (accepted + rejected).
    """

    thetas: np.ndarray
    candidate_index: np.ndarray
    n_candidates: int


def achieves_worst_return(testbed: Testbed, theta: np.ndarray, rng: np.random.Generator,
                          n_eval_trials: int = N_EVAL_TRIALS) -> bool:
    """True if the mean return of ``n_eval_trials`` trials at ``theta`` is the worst return."""
    returns = testbed.rollout(np.asarray(theta, dtype=float), n_eval_trials, rng).returns
    return bool(np.isclose(returns.mean(), testbed.worst_return, rtol=0.0, atol=1e-9))


def draw_pool(testbed_name: str, n: int = 10, seed: int = 0, n_eval_trials: int = N_EVAL_TRIALS,
              max_candidates: int = 100_000, testbed_options: dict | None = None) -> Pool:
    """Draw candidates until ``n`` do not achieve the worst return (see module docstring).

    A ``gym:<id>`` testbed (``testbed_options``: its ``gym_*`` options) draws from its
    ``pool_box()`` and, its worst return being unknown (``worst_return is None``),
    accepts every candidate without running it.

    Raises
    ------
    ValueError
        Unknown testbed name.
    RuntimeError
        If ``max_candidates`` are drawn before ``n`` are accepted.
    """
    tb = make(testbed_name, **(testbed_options or {}))
    box = POOL_BOXES[testbed_name] if testbed_name in POOL_BOXES else tb.pool_box()
    low, high = (np.array(b, dtype=float) for b in box)
    rng = np.random.default_rng(seed)
    accepted, index = [], []
    for i in range(max_candidates):
        theta = rng.uniform(low, high)
        if tb.worst_return is None or not achieves_worst_return(tb, theta, np.random.default_rng([seed, i]),
                                                                n_eval_trials):
            accepted.append(theta)
            index.append(i)
            if len(accepted) == n:
                return Pool(np.array(accepted), np.array(index), i + 1)
    raise RuntimeError(f"only {len(accepted)} of {n} {testbed_name} policies found in {max_candidates} candidates")


def initial_policy_pool(testbed_name: str, n: int = 10, seed: int = 0,
                        n_eval_trials: int = N_EVAL_TRIALS, testbed_options: dict | None = None) -> np.ndarray:
    """The Section-7 pool: ``n`` random initial policies that beat the worst return.

    Parameters
    ----------
    testbed_name : str
        One of ``TESTBEDS`` or ``gym:<id>``.
    n : int
        Pool size (the paper uses 10 initial policies).
    seed : int
        Deterministic: the same seed gives the same pool.
    n_eval_trials : int
        Trials of the rejection test per candidate.
    testbed_options : dict or None
        ``gym_*`` options of a gym testbed (:func:`draw_pool`).

    Returns
    -------
    ndarray, shape (n, n_params)
    """
    return draw_pool(testbed_name, n, seed, n_eval_trials, testbed_options=testbed_options).thetas
