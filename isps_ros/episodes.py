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

import time
from dataclasses import dataclass
from typing import Any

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


@dataclass
class _Pending:
    trial_id: str
    msg: Any
    digest: str = ""
    last_sent: float | None = None
    sends: int = 0


class Outbox:
    """Trials a simulator has sent and the learner has not acknowledged yet (bounded).

    A trial joins the outbox when its episode ends and leaves it only when an
    ``/isps/ack`` verdict for its id arrives (``accepted`` or ``already_recorded``:
    durable in the learner's bag; ``refused:<kind>``: the learner will never take
    it).  Until then it is due again every ``ack_timeout`` seconds (and at once
    after :meth:`resend_all`, e.g. when a learner subscription reappears), so a
    trial in flight when the learner died is sent to the restarted learner.  The
    learner's duplicate check makes a resend harmless: a resent trial it already
    recorded is acknowledged as ``already_recorded``.

    When ``capacity`` trials are unacknowledged the outbox is **full**: the
    simulator starts no new episode (back-pressure) and keeps resending until
    acknowledgements make room.  No trial is ever dropped.

    Parameters
    ----------
    capacity : int
        Most unacknowledged trials (>= 1).
    ack_timeout : float
        Seconds after a send before the trial is due again (> 0).
    ledger : str or path or None
        Optional file; one line per event, flushed: ``sent <id>``, ``resent <id>``,
        ``ack <id> <verdict>`` (the simulator's ledger for post-mortems; independent
        of log levels).
    clock : callable
        Monotonic seconds (injected for tests).
    """

    #: longest wait between resends, in units of ack_timeout
    MAX_BACKOFF = 4

    def __init__(self, capacity: int = 100, ack_timeout: float = 5.0, ledger=None, clock=time.monotonic):
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
            raise ValueError(f"outbox capacity must be an integer >= 1, got {capacity!r}")
        if not ack_timeout > 0:
            raise ValueError(f"ack_timeout must be > 0 seconds, got {ack_timeout!r}")
        self.capacity = capacity
        self.ack_timeout = float(ack_timeout)
        self.clock = clock
        self._pending: dict[str, _Pending] = {}
        self._ledger = open(ledger, "a", buffering=1) if ledger else None
        #: trials acknowledged as durable / refused by the learner; resends made
        self.acked = 0
        self.refused = 0
        self.resends = 0

    def __len__(self) -> int:
        return len(self._pending)

    def __contains__(self, trial_id: str) -> bool:
        return trial_id in self._pending

    @property
    def full(self) -> bool:
        return len(self._pending) >= self.capacity

    @property
    def pending_ids(self) -> list[str]:
        return list(self._pending)

    def _log(self, line: str) -> None:
        if self._ledger is not None:
            self._ledger.write(line + "\n")

    def add(self, trial_id: str, msg, digest: str = "") -> None:
        """Keep a finished trial (its message, and :func:`wire.message_digest` of its content) until acknowledged.

        It is due at once.
        """
        if trial_id in self._pending:
            raise ValueError(f"trial {trial_id} is already in the outbox")
        self._pending[trial_id] = _Pending(trial_id, msg, digest)

    def due(self) -> list[tuple[str, Any, bool]]:
        """Trials to publish now, marked as sent: ``(trial_id, msg, first_send)``, oldest first."""
        now = self.clock()
        out = []
        for e in self._pending.values():
            if e.last_sent is None or now - e.last_sent >= self._interval(e):
                first = e.sends == 0
                e.last_sent = now
                e.sends += 1
                if not first:
                    self.resends += 1
                self._log(("sent " if first else "resent ") + e.trial_id)
                out.append((e.trial_id, e.msg, first))
        return out

    def next_due_in(self) -> float | None:
        """Seconds until the next trial is due (0 if one is due now), None if empty."""
        if not self._pending:
            return None
        now = self.clock()
        return max(0.0, min(0.0 if e.last_sent is None else e.last_sent + self._interval(e) - now
                            for e in self._pending.values()))

    def _interval(self, e: _Pending) -> float:
        # ack_timeout after the first send, then doubling up to 4 x ack_timeout: a dead learner
        # (still matched until its DDS lease expires) does not pile up copies for its successor
        return self.ack_timeout * min(2 ** max(0, e.sends - 1), self.MAX_BACKOFF)

    def resend_all(self) -> None:
        """Make every unacknowledged trial due now (a learner (re)appeared)."""
        for e in self._pending.values():
            if e.last_sent is not None:
                e.last_sent = -float("inf")

    def ack(self, trial_id: str, verdict: str, digest: str = "") -> bool:
        """Take the learner's verdict; returns True if the trial was pending here (then removed).

        A verdict whose ``digest`` is not that of the message kept here is about other
        bytes under this id (a forged or misconfigured sender): it is ignored and the
        trial stays pending (returns False).
        """
        e = self._pending.get(trial_id)
        if e is None or (digest and e.digest and digest != e.digest):
            return False
        del self._pending[trial_id]
        if wire.ack_verdict_ok(verdict):
            self.acked += 1
        else:
            self.refused += 1
        self._log(f"ack {trial_id} {verdict}")
        return True

    def close(self) -> None:
        if self._ledger is not None:
            for tid in self._pending:
                self._log(f"unacknowledged {tid}")
            self._ledger.close()
            self._ledger = None


class SilenceWatch:
    """Notices that the learner acknowledges other senders' trials but none of this simulator's.

    A live learner answers a trial within milliseconds, and resends come at least every
    ``Outbox.MAX_BACKOFF x ack_timeout``; so when verdicts about *other* senders' trials keep
    arriving for ``window`` seconds while this simulator's trials stay unanswered, its trials are
    not reaching the learner although the learner's messages reach it (docs/reliability.md, "Known
    limits": a restarted learner that never hears a simulator).  The simulator then logs one
    warning; a verdict about one of its own trials resets the watch.

    Parameters
    ----------
    window : float
        Seconds of verdicts for others only (with trials of ours pending) before :meth:`foreign`
        returns True (> 0).
    clock : callable
        Monotonic seconds (injected for tests).
    """

    def __init__(self, window: float, clock=time.monotonic):
        if not window > 0:
            raise ValueError(f"window must be > 0 seconds, got {window!r}")
        self.window = float(window)
        self.clock = clock
        self._since: float | None = None
        self._warned = False

    def own(self) -> None:
        """A verdict about one of this simulator's trials arrived: the learner hears it."""
        self._since = None
        self._warned = False

    def foreign(self, pending: int) -> float | None:
        """A verdict about another sender's trial arrived while ``pending`` trials of ours wait.

        Returns the seconds the learner has answered only others, once, when that reaches
        ``window`` (the moment to warn); otherwise None.
        """
        now = self.clock()
        if pending <= 0:
            self._since = None
            return None
        if self._since is None:
            self._since = now
            return None
        if not self._warned and now - self._since >= self.window:
            self._warned = True
            return now - self._since
        return None


def read_ledger(path) -> dict[str, list[str]]:
    """A simulator's ledger file as ``{"sent": [...], "resent": [...], "ack": [...], ...}`` (trial ids)."""
    out: dict[str, list[str]] = {"sent": [], "resent": [], "ack": [], "unacknowledged": []}
    with open(path) as f:
        for line in f:
            parts = line.split()
            if len(parts) >= 2:
                out.setdefault(parts[0], []).append(parts[1])
    return out


__all__ = ["EpisodeSource", "Outbox", "SilenceWatch", "read_ledger"]
