"""In-process runs: the learner session and one simulator, no ROS, no threads.

>>> from isps_ros.runner import run_in_process
>>> reports = run_in_process("lqr", "ours", iterations=3, trials_per_iteration=5, seed=0, sim_seed=1)
>>> [r.theta for r in reports]                                  # doctest: +SKIP

The learner side is :class:`isps_ros.session.LearnerSession` and the simulator
side :class:`isps_ros.episodes.EpisodeSource` -- the very objects the ROS learner
and simulator nodes drive -- so with ``per_trial=True`` this consumes randomness
in exactly the order a single simulator node does and assigns the same policy and
trial ids (``p0000, p0001, ...``; ``<sim_name>/<policy_id>/<k>``):

* learner: ``np.random.default_rng(seed)`` handed to the learner at construction
  (unused by the deterministic search learners);
* simulator: one ``np.random.default_rng(sim_seed)``, one ``rollout(theta, 1, rng)``
  per episode, episodes in order.

``per_trial=False`` runs each request as one vectorised ``rollout(theta, M, rng)``:
faster, same learner, different random numbers than a node.

A learner proposing ``n_trials`` different from ``trials_per_iteration`` (CMA-ES
proposes one trial at a time) is asked again until the iteration has its M trials.

This module never imports rclpy.
"""
from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from isps_ros.episodes import EpisodeSource
from isps_ros.learners import make_config
from isps_ros.run_config import RunConfig
from isps_ros.session import IterationReport, LearnerSession


def run_in_process(
    testbed: str,
    algorithm: str = "ours",
    theta0: Sequence[float] | None = None,
    iterations: int = 10,
    trials_per_iteration: int | None = None,
    seed: int = 0,
    sim_seed: int = 0,
    config=None,
    per_trial: bool = True,
    sim_name: str = "sim",
    initial_policy: int = 0,
    replay: Sequence = (),
    on_iteration: Callable[[IterationReport], None] | None = None,
    session_out: list | None = None,
    testbed_options: dict | None = None,
) -> list[IterationReport]:
    """Run a learner against one in-process simulator.

    Parameters
    ----------
    testbed, algorithm : str
        Registry names.
    theta0 : sequence of float or None
        Initial policy (None: entry ``initial_policy`` of the Section-7 pool).
    iterations : int
        Iterations in total (iteration 1 runs theta0).
    trials_per_iteration : int or None
        M; overrides the config's field (None: the config's value).
    seed : int
        Learner seed.
    sim_seed : int
        Simulator seed.
    config : dataclass or None
        The learner's configuration (default ``make_config(algorithm)``).
    per_trial : bool
        One ``rollout(theta, 1, rng)`` per episode (a node's order) or one vectorised
        rollout per request.
    sim_name : str
        The simulator name in the trial ids (a node's ``name`` parameter).
    replay : sequence of bag paths or ``BagContents``
        Loaded into the memory first (resume).
    on_iteration : callable or None
        Called with each :class:`IterationReport` as it ends.
    session_out : list or None
        If given, the :class:`LearnerSession` is appended (to read the memory or final policy).
    testbed_options : dict or None
        ``gym_*`` options of a gym testbed (:class:`isps_ros.testbeds.gym.GymOptions` fields).

    Returns
    -------
    list of IterationReport
        One per iteration run here: ``.thetas`` (policies run), ``.trials``,
        ``.mean_return``, ``.total_trials``, ``.next_theta`` and ``.next_diagnostics``
        (``u_hat``, ``ess``, ...).  The final policy is ``reports[-1].next_theta``.
    """
    if config is None:
        config = make_config(algorithm, **({} if trials_per_iteration is None else
                                          {"trials_per_iteration": int(trials_per_iteration)}))
    elif trials_per_iteration is not None and config.trials_per_iteration != trials_per_iteration:
        raise ValueError(f"trials_per_iteration={trials_per_iteration} but config has {config.trials_per_iteration}")
    run = RunConfig(testbed=testbed, algorithm=algorithm, iterations=int(iterations), seed=int(seed),
                    initial_policy=int(initial_policy),
                    initial_theta=[] if theta0 is None else [float(v) for v in np.asarray(theta0, float)],
                    **dict(testbed_options or {}))
    session = LearnerSession(run, config)
    if session_out is not None:
        session_out.append(session)
    if replay:
        from isps_ros import bag

        session.restore([bag.read_bag(r) if not hasattr(r, "trials") else r for r in replay])
    sim = EpisodeSource(testbed, sim_name, sim_seed, testbed_options=run.testbed_options())
    reports: list[IterationReport] = []

    def deliver(out):
        for a in out.announcements:
            sim.on_policy(a)
        if out.report is not None:
            reports.append(out.report)
            if on_iteration is not None:
                on_iteration(out.report)

    deliver(session.start())
    while not session.done:
        n = sim.episodes_wanted()
        if n == 0:
            raise RuntimeError(f"simulator idle but the session is not done (policy {sim.latest})")
        for trial in sim.run_episodes(1 if per_trial else n, vectorised=not per_trial):
            deliver(session.add(trial))
    return reports


__all__ = ["run_in_process"]
