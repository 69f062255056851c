"""The learner's side of a run as a pure state machine (no rclpy, no clocks).

:class:`LearnerSession` holds the trial memory and the learner and decides, trial
by trial, what the learner publishes next.  The ROS learner node
(:mod:`isps_ros.learner_node`) and the in-process runner (:mod:`isps_ros.runner`)
drive the same object, so a ROS run and an in-process run with one simulator
propose the same policies with the same ids.

Iterations
----------
Iteration 1 runs ``trials_per_iteration`` (M, a field of every learner config)
trials at the initial policy.  Every later iteration runs the learner's
proposals: after the trials a proposal asked for (``Proposal.n_trials``) are in,
the learner is asked again, until the policies proposed in the iteration have M
trials between them (one proposal for the search learners; M proposals of one
trial each for CMA-ES).  An iteration ends with a progress report.  After the
last iteration the learner proposes once more: that is the final policy, published
with ``trials_wanted = 0`` (simulators do not run it) and written to the final
JSON.  ``RunConfig.iterations`` counts every iteration of the run, including those
restored from replay bags.

Resume
------
:meth:`LearnerSession.restore` loads bags: every trial goes into the memory, every
recorded policy becomes known (late trials for it are still accepted), policy ids
and ``request_seq`` continue after the bag's, and the iteration count continues
from the last progress report.  Trials of an iteration the bag did not finish stay
in memory (warm start) but that iteration is run again from a fresh proposal.

This module never imports rclpy.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from isps_ros import wire
from isps_ros.learners import Proposal, make_config, make_learner
from isps_ros.run_config import RunConfig
from isps_ros.testbeds import make as make_testbed
from isps_ros.trial import Trial, TrialMemory

_PID_RE = re.compile(r"^p(\d+)$")


@dataclass
class IterationReport:
    """What one iteration ran and what the learner proposed after it.

    Attributes
    ----------
    iteration : int
        1-based.
    policy_ids : list of str
        Policies run in this iteration (one for the search learners).
    thetas : list of ndarray
        Their parameters; ``thetas[0]`` is *the* theta of the iteration for ``ours``.
    trials : list of Trial
        Trials of those policies accepted by the end of the iteration, in arrival order.
    mean_return : float
        Mean undiscounted return of ``trials``.
    total_trials : int
        Trials in memory at the end of the iteration (all policies).
    next_theta : ndarray
        The proposal made after the iteration.
    next_diagnostics : dict
        Its diagnostics (``u_hat``, ``ess``, ...).
    predicted : float
        See the attribute; ``mean_return`` is the realised value it is compared with.
    """

    iteration: int
    policy_ids: list[str]
    thetas: list[np.ndarray]
    trials: list[Trial]
    mean_return: float
    total_trials: int
    next_theta: np.ndarray
    next_diagnostics: dict[str, float]
    #: the return the learner predicted for this iteration's policy when it proposed it
    #: (``predicted``, else ``u_hat`` of that proposal; NaN for the initial policy and
    #: for learners that predict nothing)
    predicted: float = float("nan")

    @property
    def theta(self) -> np.ndarray:
        """The first policy run in the iteration."""
        return self.thetas[0]


@dataclass
class Outcome:
    """What the learner must do after a trial was accepted.

    Attributes
    ----------
    announcements : list of PolicyAnnouncement
        To publish (and record), in order.
    report : IterationReport or None
        Set when an iteration just ended.
    done : bool
        The last iteration ended; ``announcements[-1]`` is the final policy.
    """

    announcements: list[wire.PolicyAnnouncement] = field(default_factory=list)
    report: IterationReport | None = None
    done: bool = False


class LearnerSession:
    """Trial memory + learner + the policy/iteration bookkeeping of one run.

    Parameters
    ----------
    run : RunConfig
    config : dataclass or None
        The learner's configuration (default: ``make_config(run.algorithm)``).
    """

    def __init__(self, run: RunConfig, config=None):
        self.run = run
        self.testbed = make_testbed(run.testbed, **run.testbed_options())
        self.config = config if config is not None else make_config(run.algorithm)
        self.trials_per_iteration = int(self.config.trials_per_iteration)
        self.param_names = list(self.testbed.policy.param_names)
        self.learner = make_learner(run.algorithm, self.testbed.policy, np.random.default_rng(run.seed),
                                    config=self.config)
        self.memory = TrialMemory(run.testbed, len(self.param_names))
        #: policy id -> published theta (the validator reads it by reference)
        self.known: dict[str, np.ndarray] = {}
        self.validator = wire.TrialValidator(
            run.testbed, self.testbed.state_names, self.testbed.action_names,
            known_policies=self.known, policy=self.testbed.policy,
            limits=wire.WireLimits(max_message_bytes=int(run.max_trial_bytes)),
        )
        self.current: wire.PolicyAnnouncement | None = None
        self.iteration = 0
        self.iterations_restored = 0
        self.request_seq = 0
        self._next_pid = 0
        self._iter_policies: list[str] = []
        self.history: list[IterationReport] = []
        self.last_proposal: Proposal | None = None
        self.final: wire.PolicyAnnouncement | None = None
        self.done = False
        #: trials in memory when the final policy was proposed
        self._final_n = 0
        #: trials accepted after the final policy (in flight when the run ended)
        self.late_trials = 0
        #: policy id -> the return predicted for it when it was proposed (see IterationReport.predicted)
        self.predicted: dict[str, float] = {}
        #: what restore() loaded (policy ids renamed where needed), for a self-contained new bag
        self.restored_policies: list[wire.PolicyAnnouncement] = []
        self.restored_progress: list[dict[str, Any]] = []

    # ------------------------------------------------------------------ helpers
    @property
    def iterations(self) -> int:
        return self.run.iterations

    def initial_theta(self) -> np.ndarray:
        """``run.initial_theta``, or entry ``run.initial_policy`` of the Section-7 pool."""
        if self.run.initial_theta:
            return np.array(self.run.initial_theta, dtype=float)
        from isps_ros.testbeds.pool import initial_policy_pool

        pool = initial_policy_pool(self.run.testbed, testbed_options=self.run.testbed_options())
        return np.array(pool[self.run.initial_policy], dtype=float)

    def _announce(self, theta: np.ndarray, n_trials: int, iteration: int) -> wire.PolicyAnnouncement:
        pid = f"p{self._next_pid:04d}"
        self._next_pid += 1
        self.request_seq += 1
        theta = np.array(theta, dtype=float)
        self.known[pid] = theta
        return wire.PolicyAnnouncement(pid, theta, list(self.param_names), self.run.testbed, iteration,
                                       int(n_trials), 0, self.request_seq)

    def _republish(self, p: wire.PolicyAnnouncement) -> wire.PolicyAnnouncement:
        self.request_seq += 1
        p.trials_received = self.received(p.policy_id)
        p.request_seq = self.request_seq
        return wire.PolicyAnnouncement(**{**p.__dict__, "theta": p.theta.copy(), "param_names": list(p.param_names)})

    def received(self, policy_id: str) -> int:
        """Trials of ``policy_id`` in memory."""
        try:
            return self.memory.policies[self.memory.policy_index(policy_id)].n_trials
        except KeyError:
            return 0

    def _iteration_trials(self) -> list[Trial]:
        ids = set(self._iter_policies)
        return [t for t in self.memory.trials if t.policy_id in ids]

    # ------------------------------------------------------------------ restore
    def restore(self, contents) -> list[str]:
        """Load recorded bags (``bag.BagContents``, in order) before :meth:`start`.

        Returns one log line per bag.  A policy id that an earlier bag used for other
        parameters (two separate runs both start at ``p0000``) is renamed
        ``<id>.b<k>`` (k = bag index), together with its trial ids, so no trial is lost.

        Raises
        ------
        ValueError
            A bag of another testbed or with trials the memory refuses.
        """
        if self.current is not None:
            raise RuntimeError("restore() must come before start()")
        lines = []
        loaded: dict[str, Trial] = {}
        for b, c in enumerate(contents):
            if c.testbed is not None and c.testbed != self.run.testbed:
                raise ValueError(f"{c.path}: bag is for testbed {c.testbed!r}, this run is {self.run.testbed!r}")
            rename: dict[str, str] = {}
            for p in c.policies:
                pid = p.policy_id
                if pid in self.known and not np.array_equal(self.known[pid], p.theta) and pid not in rename:
                    rename[pid] = f"{pid}.b{b}"
                self.known.setdefault(rename.get(pid, pid), np.array(p.theta, dtype=float))
                self.request_seq = max(self.request_seq, p.request_seq)
                if pid in rename:
                    p = wire.PolicyAnnouncement(**{**p.__dict__, "policy_id": rename[pid]})
                self.restored_policies.append(p)
            added = dup = renamed_trials = 0
            for t in c.trials:
                pid = t.policy_id
                if pid in self.known and not np.array_equal(self.known[pid], t.theta) and pid not in rename:
                    rename[pid] = f"{pid}.b{b}"
                if pid in rename:
                    sender, k = t.trial_id.split("/", 1)[0], t.trial_id.rsplit("/", 1)[1]
                    t = Trial(f"{sender}/{rename[pid]}/{k}", rename[pid], t.theta, t.testbed, t.states,
                              t.actions, t.rewards, t.log_probs, t.seed)
                    pid = t.policy_id
                self.known.setdefault(pid, np.array(t.theta, dtype=float))
                prev = loaded.get(t.trial_id)
                if prev is not None and not (np.array_equal(prev.actions, t.actions)
                                             and np.array_equal(prev.rewards, t.rewards)):
                    # same id, different trial (another run's simulator of the same name)
                    sender, rest = t.trial_id.split("/", 1)
                    t = Trial(f"{sender}.b{b}/{rest}", t.policy_id, t.theta, t.testbed, t.states,
                              t.actions, t.rewards, t.log_probs, t.seed)
                    renamed_trials += 1
                loaded.setdefault(t.trial_id, t)
                try:
                    if self.memory.add(t):
                        added += 1
                    else:
                        dup += 1
                except ValueError as exc:
                    raise ValueError(f"{c.path}: {exc}") from None
            self.restored_progress += list(c.progress)
            its = [int(r["iteration"]) for r in c.progress if isinstance(r.get("iteration"), int)]
            self.iterations_restored = max([self.iterations_restored] + its)
            line = (f"replay {c.message}; {added} trials added to memory"
                    + (f", {dup} already there" if dup else "")
                    + (f", policy ids renamed {rename}" if rename else "")
                    + (f", {renamed_trials} trial ids renamed (sender suffix .b{b})" if renamed_trials else "")
                    + f"; iterations done so far: {self.iterations_restored}")
            lines.append(line)
        nums = [int(m.group(1)) for pid in self.known if (m := _PID_RE.match(pid))]
        self._next_pid = max(nums) + 1 if nums else len(self.known)
        # A learner killed after the trial that completed an iteration was recorded but
        # before that iteration's progress report: the iteration is done all the same.
        nxt = self.iterations_restored + 1
        pids = {p.policy_id for p in self.restored_policies if p.iteration == nxt and p.trials_wanted > 0}
        n_nxt = sum(1 for t in self.memory.trials if t.policy_id in pids)
        if pids and n_nxt >= self.trials_per_iteration:
            self.iterations_restored = nxt
            lines.append(f"replay: iteration {nxt} has all its {n_nxt} trials but no progress report "
                         f"(the learner stopped before writing it); counted as done; iterations done so far: {nxt}")
        self.iteration = self.iterations_restored
        if self.restored_progress:  # a learner with state between proposals takes it back (isps)
            self.learner.restore(self.restored_progress[-1])
        return lines

    # ------------------------------------------------------------------ flow
    def start(self) -> Outcome:
        """The first announcement (initial policy, or a proposal from the restored memory)."""
        if self.current is not None:
            raise RuntimeError("start() was already called")
        if self.iteration >= self.iterations:
            return self._finish()
        self.iteration += 1
        self._iter_policies = []
        if self.memory.n_trials == 0:
            self.current = self._announce(self.initial_theta(), self.trials_per_iteration, self.iteration)
        else:
            self.current = self._propose()
        self._iter_policies.append(self.current.policy_id)
        return Outcome([self.current])

    def _propose(self) -> wire.PolicyAnnouncement:
        prop = self.learner.propose(self.memory)
        self.last_proposal = prop
        ann = self._announce(prop.theta, max(1, int(prop.n_trials)), self.iteration)
        self.predicted[ann.policy_id] = prediction_of(prop.diagnostics)
        return ann

    def _finish(self) -> Outcome:
        prop = self.learner.recommend(self.memory)
        self.last_proposal = prop
        self.final = self._announce(prop.theta, 0, self.iteration + 1)
        self.current = self.final
        self.done = True
        self._final_n = self.memory.n_trials
        return Outcome([self.final], done=True)

    def refinish(self) -> Outcome:
        """Propose the final policy again if late trials arrived after it (protocol.md, step 5).

        Trials in flight when the last iteration ended (other simulators' episodes) are
        still accepted while the learner drains; so that the final policy is learned
        from every trial recorded, it is proposed again from the full memory (a new
        policy id, ``trials_wanted = 0``).  Returns an empty Outcome if none arrived.
        """
        if not self.done:
            raise RuntimeError("refinish() before the run is finished")
        if self.memory.n_trials == self._final_n:
            return Outcome(done=True)
        return self._finish()

    def check(self, trial: Trial) -> bool:
        """Raise the WireError :meth:`add` would raise, changing nothing (``wire.check_new``).

        Returns
        -------
        bool
            True for a new trial; False for a **resend**: a trial whose id is in memory
            with bitwise the same content (a simulator that got no acknowledgement sends
            it again).  A resend is already durable: acknowledge it, do not add or refuse it.

        Raises
        ------
        wire.WireError
            ``duplicate`` for a known id with other content, ``memory``.
        """
        try:
            wire.check_new(self.memory, trial)
        except wire.WireError as err:
            if err.kind == "duplicate" and self.is_resend(trial):
                return False
            raise
        return True

    def is_resend(self, trial: Trial) -> bool:
        """The memory holds a trial with this id and bitwise the same theta, table and seed."""
        if trial.trial_id not in self.memory:
            return False
        old = next(t for t in reversed(self.memory.trials) if t.trial_id == trial.trial_id)
        return same_trial(old, trial)

    def add(self, trial: Trial) -> Outcome:
        """Add a validated trial (``wire.decode_trial(raw, session.validator)``).

        Raises
        ------
        wire.WireError
            ``duplicate`` (memory unchanged) or ``memory``.
        """
        wire.add_trial(self.memory, trial)
        out = Outcome()
        cur = self.current
        if self.done:
            self.late_trials += 1
            return out  # in flight when the run ended: kept (see refinish)
        if cur is None or trial.policy_id != cur.policy_id:
            return out  # a late trial of an older policy: kept, nothing to announce
        out.announcements.append(self._republish(cur))
        if self.received(cur.policy_id) < cur.trials_wanted:
            return out
        trials = self._iteration_trials()
        if len(trials) < self.trials_per_iteration:
            self.current = self._propose()
            self._iter_policies.append(self.current.policy_id)
            out.announcements.append(self.current)
            return out
        # the iteration is complete
        finished_iteration = self.iteration
        pids = list(self._iter_policies)
        thetas = [self.known[p] for p in pids]
        if self.iteration >= self.iterations:
            fin = self._finish()
            out.announcements += fin.announcements
            out.done = True
        else:
            self.iteration += 1
            self._iter_policies = []
            self.current = self._propose()
            self._iter_policies.append(self.current.policy_id)
            out.announcements.append(self.current)
        prop = self.last_proposal
        report = IterationReport(
            finished_iteration, pids, thetas, trials, float(np.mean([t.discounted_return() for t in trials])), self.memory.n_trials,
            np.array(prop.theta, dtype=float), dict(prop.diagnostics), self.predicted.get(pids[0], float("nan")),
        )
        self.history.append(report)
        out.report = report
        return out

    def rerequest(self) -> wire.PolicyAnnouncement | None:
        """The current policy again with a new ``request_seq`` (after ``request_timeout``)."""
        if self.current is None or self.done:
            return None
        return self._republish(self.current)

    # ------------------------------------------------------------------ reports
    def progress_values(self, report: IterationReport) -> dict[str, Any]:
        """The key/values of the progress message of an iteration."""
        d = report.next_diagnostics
        values: dict[str, Any] = {
            "iteration": report.iteration,
            "iterations": self.iterations,
            "trials": report.total_trials,
            "iteration_trials": len(report.trials),
            "policy_id": self.current.policy_id if self.current is not None else "",
            "mean_return": report.mean_return,
            "predicted_return": report.predicted,
            "optimism": calibration([r.predicted for r in self.history], [r.mean_return for r in self.history])["optimism"],
            "u_hat": float(d.get("u_hat", float("nan"))),
            "ess": float(d.get("ess", float("nan"))),
        }
        values.update({f"theta_{n}": float(v) for n, v in zip(self.param_names, report.next_theta)})
        values.update({k: v for k, v in d.items() if k not in values and isinstance(v, (int, float, bool, str))})
        return values

    @staticmethod
    def progress_line(report: IterationReport, iterations: int) -> str:
        """One readable log line per iteration."""
        d = report.next_diagnostics
        u, e = d.get("u_hat"), d.get("ess")
        tail = "" if not np.isfinite(report.predicted) else f" (predicted {report.predicted:.4g})"
        if u is not None:
            tail += f"  next u_hat {u:.4g}"
        if e is not None:
            tail += f"  ess {e:.3g}"
        return (f"iter {report.iteration}/{iterations}  trials {report.total_trials}  "
                f"mean return {report.mean_return:.4g}{tail}")

    def final_result(self) -> dict[str, Any]:
        """The final policy as a JSON-ready dict."""
        if self.final is None:
            raise RuntimeError("the run is not finished")
        d = self.last_proposal.diagnostics if self.last_proposal is not None else {}
        return {
            "format": "isps_final/1",
            "testbed": self.run.testbed,
            "algorithm": self.run.algorithm,
            "seed": self.run.seed,
            "iterations": self.iterations,
            "iterations_restored": self.iterations_restored,
            "trials": self.memory.n_trials,
            "late_trials": self.late_trials,
            "policy_id": self.final.policy_id,
            "param_names": list(self.param_names),
            "theta": [float(v) for v in self.final.theta],
            "u_hat": float(d["u_hat"]) if "u_hat" in d else None,
            "ess": float(d["ess"]) if "ess" in d else None,
            "diagnostics": {k: float(v) for k, v in d.items() if isinstance(v, (int, float))},
            "mean_return_last_iteration": self.history[-1].mean_return if self.history else None,
            "calibration": calibration([r.predicted for r in self.history], [r.mean_return for r in self.history]),
            "config": {k: v for k, v in self.config.__dict__.items()},
        }


def prediction_of(diagnostics: dict) -> float:
    """The return a proposal predicts for its policy: ``predicted``, else ``u_hat``, else NaN."""
    for key in ("predicted", "u_hat"):
        v = diagnostics.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return float(v)
    return float("nan")


def calibration(predicted, realised) -> dict[str, Any]:
    """Predicted against realised mean returns of a run's iterations.

    Parameters
    ----------
    predicted, realised : sequences of float, same length
        Per iteration (NaN predictions -- the initial policy's, a learner without
        predictions -- are left out of the summary).

    Returns
    -------
    dict
        ``predicted`` and ``realised`` (lists, NaN as None), ``optimism`` (mean of
        predicted - realised over the iterations with a prediction), ``optimism_se``
        (its standard error) and ``n`` (that number of iterations); NaN when n = 0.
    """
    p = np.asarray(predicted, dtype=float)
    r = np.asarray(realised, dtype=float)
    gap = (p - r)[np.isfinite(p)]
    n = int(gap.size)
    return {
        "predicted": [float(v) if np.isfinite(v) else None for v in p],
        "realised": [float(v) for v in r],
        "optimism": float(np.mean(gap)) if n else float("nan"),
        "optimism_se": float(np.std(gap, ddof=1) / np.sqrt(n)) if n > 1 else float("nan"),
        "n": n,
    }


def same_trial(a: Trial, b: Trial) -> bool:
    """Same id, policy, testbed, seed and bitwise the same arrays."""
    return (a.trial_id == b.trial_id and a.policy_id == b.policy_id and a.testbed == b.testbed
            and a.seed == b.seed and all(
                getattr(a, n).shape == getattr(b, n).shape and getattr(a, n).tobytes() == getattr(b, n).tobytes()
                for n in ("theta", "states", "actions", "rewards", "log_probs")))


__all__ = ["LearnerSession", "IterationReport", "Outcome", "calibration", "prediction_of", "same_trial"]
