"""The simulator's side of a run as pure code (no rclpy): which policy to run, and the episodes.

:class:`EpisodeSource` is what a simulator node (:mod:`sim_nodes.simulator_node`)
and the in-process runner (:mod:`isps_ros.runner`) share.  It keeps the latest
policy announcement, numbers trials ``<name>/<policy_id>/<k>`` (k never restarts
for a policy id), and decides whether another episode is wanted.

Randomness: one ``np.random.default_rng(seed)``; each episode is
``testbed.rollout(theta, 1, rng)`` (one call per episode, in the order the
episodes run), so a run is replayable from the seed and the policy sequence.

When to run another episode at the latest policy P (``trials_wanted`` W,
``trials_received`` R as last announced)::

    in_flight = max(0, (sent_P - sent_base) - (R - received_base))
    run  iff  not enough  and  W - R > in_flight

``sent_P`` counts this simulator's trials of P.  ``sent_base``/``received_base`` are
0 for a new policy and are reset to the current counts when the learner
re-requests P (an announcement for P whose ``trials_received`` did not change
since the previous one: protocol.md, "No waiting forever"), so trials lost on the
way are run again.  With a single simulator this runs exactly W episodes per
policy, however late the acknowledgements arrive; with several, each stops when
the announcements say enough (overshoot is bounded by the episodes in flight).

This module never imports rclpy.
"""
from __future__ import annotations

import numpy as np

from isps_ros import wire
from isps_ros.testbeds import make as make_testbed
from isps_ros.trial import Trial


class EpisodeSource:
    """Episodes at the latest announced policy, for one simulator.

    Parameters
    ----------
    testbed : str
        Registry name.
    name : str
        The simulator's name: trial ids are ``<name>/<policy_id>/<k>`` (must be unique
        among the simulators of a run).
    seed : int
        Seed of the one random generator.
    incarnation : int
        0 for the first start of this simulator; a restarted simulator (same name,
        same seed) passes 1, 2, ...: its sender name becomes ``<name>.r<incarnation>``
        (so its trial ids, whose k restart at 0, cannot collide with those its
        previous life sent) and its generator is ``default_rng([seed, incarnation])``
        (so it does not replay the same random numbers).
    testbed_options : dict or None
        Keyword arguments of ``testbeds.make`` (the ``gym_*`` options of a gym testbed).
    """

    def __init__(self, testbed: str, name: str, seed: int, incarnation: int = 0,
                 testbed_options: dict | None = None):
        self.testbed = make_testbed(testbed, **(testbed_options or {}))
        self.incarnation = int(incarnation)
        if self.incarnation < 0:
            raise ValueError(f"incarnation must be >= 0, got {incarnation}")
        self.name = name if self.incarnation == 0 else f"{name}.r{self.incarnation}"
        wire.make_trial_id(self.name, "p0", 0)  # ValueError for a bad name
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed if self.incarnation == 0 else [self.seed, self.incarnation])
        self.latest: wire.PolicyAnnouncement | None = None
        self.sent: dict[str, int] = {}
        self._base: dict[str, tuple[int, int]] = {}
        self._last_received: dict[str, int] = {}

    @property
    def n_params(self) -> int:
        return len(self.testbed.policy.param_names)

    def on_policy(self, p: wire.PolicyAnnouncement) -> str:
        """Take an announcement; returns ``"new"``, ``"update"``, ``"rerequest"`` or ``"stale"``."""
        if self.latest is not None and p.request_seq <= self.latest.request_seq:
            return "stale"
        pid = p.policy_id
        if pid not in self._last_received:
            kind = "new"
            self._base[pid] = (self.sent.get(pid, 0), p.trials_received)
        elif p.trials_received == self._last_received[pid]:
            kind = "rerequest"
            self._base[pid] = (self.sent.get(pid, 0), p.trials_received)
        else:
            kind = "update"
        if self.latest is not None and self.latest.policy_id != pid and kind == "update":
            kind = "new"
        self._last_received[pid] = p.trials_received
        self.latest = p
        return kind

    def in_flight(self) -> int:
        """This simulator's trials of the latest policy not yet acknowledged (estimate)."""
        p = self.latest
        if p is None:
            return 0
        s0, r0 = self._base.get(p.policy_id, (0, 0))
        return max(0, (self.sent.get(p.policy_id, 0) - s0) - (p.trials_received - r0))

    def episodes_wanted(self) -> int:
        """How many more episodes to start at the latest policy now (0 = wait)."""
        p = self.latest
        if p is None or p.enough:
            return 0
        return max(0, p.trials_missing - self.in_flight())

    def want_episode(self) -> bool:
        return self.episodes_wanted() > 0

    def run_episodes(self, n: int = 1, vectorised: bool = False) -> list[Trial]:
        """Run ``n`` episodes at the latest policy.

        ``vectorised=False``: ``n`` calls ``rollout(theta, 1, rng)`` (the node's order);
        ``True``: one ``rollout(theta, n, rng)`` (faster, other random numbers).
        """
        p = self.latest
        if p is None:
            raise RuntimeError("no policy received yet")
        theta = np.array(p.theta, dtype=float)
        out: list[Trial] = []
        calls = [n] if vectorised else [1] * n
        for m in calls:
            k0 = self.sent.get(p.policy_id, 0)
            ids = [wire.make_trial_id(self.name, p.policy_id, k0 + i) for i in range(m)]
            self.sent[p.policy_id] = k0 + m
            roll = self.testbed.rollout(theta, m, self.rng)
            out += roll.to_trials(theta, self.testbed.name, p.policy_id, ids, self.seed)
        return out

    def to_msg(self, trial: Trial):
        """The trial as a ``/isps/trial`` message."""
        tb = self.testbed
        return wire.trial_to_msg(trial, self.name, tb.state_names, tb.action_names, tb.policy.param_names)


__all__ = ["EpisodeSource"]
