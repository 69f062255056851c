"""Policy search on U_hat within the ESS region (Section 5; Figure 1 reconstructed).

The reconstruction, step by step (docs/algorithm.md gives the reasoning):

1. Refresh the estimator with every trial in memory (incremental mixture update).
2. **Candidate list**: every policy that has generated trials (the memory) is a
   candidate.  Their ESS and baseline-free trajectory WIS estimate come almost
   free from the mixture cache (which already holds log P(tau_i; theta_j)); the
   candidates with ESS >= threshold are ranked by it, and the full U_hat (with
   the baseline) is computed for a candidate when an ascent starts from it.  (Ablation ``memory=False``: the only candidate is the most
   recently run policy, so the search cannot backtrack.)
3. From the best candidate, run gradient ascent on U_hat:
   the step direction is the finite-difference gradient of U_hat (or the analytic
   gradient), the step size comes from an Armijo line search on U_hat, and a step
   is accepted only if it increases U_hat sufficiently **and** its ESS is at or
   above the threshold.  The ascent stops when no step is accepted (a local
   optimum within the ESS region, or its boundary), when the gradient vanishes,
   when the improvement stalls, or at an iteration or evaluation budget.
4. **Backtracking**: if the ascent from a candidate made no progress over its own
   start, the next candidate in the ranking is tried, up to ``n_starts`` candidates.
   If no candidate reaches the ESS threshold, the search starts from the one with
   the highest ESS; as every accepted step must reach the threshold, it then
   returns that candidate itself (below the threshold, as its diagnostics say).
5. Return the best endpoint with its diagnostics.  No trial is used: every
   evaluation is an importance-sampled estimate from the memory.

This module never imports rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from isps_ros.estimators import Estimate, EstimatorConfig, ReturnEstimator
from isps_ros.policies import Policy
from isps_ros.trial import TrialMemory


@dataclass
class SearchConfig(EstimatorConfig):
    """Configuration of the ESS-bounded memory search (the paper's method, ``ours``)."""

    #: trials to run at each proposed policy (M in Sections 7 and 8)
    trials_per_iteration: int = 10
    #: ESS a proposal must reach; absolute, or a fraction of the memory size (see ess_threshold_mode)
    ess_threshold: float = 2.0
    #: "absolute" (ESS >= ess_threshold) or "fraction" (ESS >= ess_threshold * N)
    ess_threshold_mode: str = "absolute"
    #: restrict the search to the ESS region (False = ablation "-E" / Peshkin-Shelton)
    use_ess: bool = True
    #: search from the ranked list of all past policies (False = ablation "-M": from the last policy only)
    memory: bool = True
    #: how many ranked candidates the search may start from before giving up (backtracking depth)
    n_starts: int = 3
    #: "fd" (finite-difference gradient of U_hat, the paper's choice) or "analytic"
    step_direction: str = "fd"
    #: relative step of the finite differences
    fd_step: float = 1e-4
    #: "forward" (n evaluations per gradient) or "central" (2n, more accurate)
    fd_scheme: str = "forward"
    #: length (in parameter units) of the first trial step of each ascent
    initial_step: float = 1.0
    #: Armijo sufficient-increase constant c in U(theta + a d) >= U(theta) + c a g.d
    armijo_c: float = 1e-4
    #: Armijo backtracking factor for the step size
    armijo_beta: float = 0.5
    #: maximum step-size halvings per line search
    max_backtracks: int = 20
    #: maximum accepted steps per ascent
    max_inner_iterations: int = 20
    #: stop when the gradient norm falls below this
    grad_tol: float = 1e-8
    #: stop when an accepted step improves U_hat by less than this, relative to max(1, |U_hat|)
    ftol: float = 1e-3
    #: budget of theta evaluations per search call (0 = none)
    max_evaluations: int = 2000

    def __post_init__(self):
        super().__post_init__()
        if int(self.trials_per_iteration) != self.trials_per_iteration or self.trials_per_iteration < 1:
            raise ValueError(f"trials_per_iteration must be an integer >= 1, got {self.trials_per_iteration!r}")
        if self.ess_threshold_mode not in ("absolute", "fraction"):
            raise ValueError(f"ess_threshold_mode must be 'absolute' or 'fraction', got {self.ess_threshold_mode!r}")
        if not self.ess_threshold >= 0 or (self.ess_threshold_mode == "fraction" and self.ess_threshold > 1):
            raise ValueError(f"ess_threshold {self.ess_threshold!r} is out of range for mode {self.ess_threshold_mode}")
        if self.fd_scheme not in ("forward", "central"):
            raise ValueError(f"fd_scheme must be 'forward' or 'central', got {self.fd_scheme!r}")
        if self.step_direction not in ("fd", "analytic"):
            raise ValueError(f"step_direction must be 'fd' or 'analytic', got {self.step_direction!r}")
        if not 0 < self.armijo_beta < 1 or not 0 < self.armijo_c < 1:
            raise ValueError("armijo_beta and armijo_c must lie in (0, 1)")
        for name in ("n_starts", "max_backtracks", "max_inner_iterations"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if not self.initial_step > 0 or not self.fd_step > 0:
            raise ValueError("initial_step and fd_step must be > 0")

    def estimator_config(self) -> EstimatorConfig:
        """The estimator part of this configuration."""
        names = EstimatorConfig.__dataclass_fields__
        return EstimatorConfig(**{k: getattr(self, k) for k in names})

    def threshold(self, n_trials: int) -> float:
        """The ESS a theta needs with ``n_trials`` in memory (0 when ``use_ess`` is off)."""
        if not self.use_ess:
            return 0.0
        if self.ess_threshold_mode == "fraction":
            return self.ess_threshold * n_trials
        return min(self.ess_threshold, float(n_trials))


@dataclass
class SearchResult:
    """The next theta and how the search found it.

    Attributes
    ----------
    theta : ndarray, shape (n,)
    u_hat : float
        U_hat(theta).
    ess : float
        ESS(theta).
    start_u_hat : float
        U_hat of the candidate the winning ascent started from.
    candidates_tried : int
        Candidates the search started an ascent from.
    evaluations : int
        Thetas at which U_hat was evaluated (finite differences included).
    ess_checks : int
        Line-search points at which only the (cheap) ESS was computed.
    inner_iterations : int
        Accepted ascent steps, over all starts.
    stop_reason : str
        Why the winning ascent stopped.
    ess_rejections : int
        Line-search trial points refused for low ESS.
    threshold : float
        The ESS threshold in force.
    """

    theta: np.ndarray
    u_hat: float
    ess: float
    start_u_hat: float
    candidates_tried: int
    evaluations: int
    inner_iterations: int
    stop_reason: str
    ess_rejections: int
    threshold: float
    ess_checks: int = 0
    path: list = field(default_factory=list)
    #: the value of the search's objective at ``theta`` (U_hat itself for ``ours``)
    objective: float = float("nan")

    def diagnostics(self) -> dict[str, float]:
        """The numeric fields, for logs and progress messages."""
        return {
            "u_hat": self.u_hat,
            "ess": self.ess,
            "start_u_hat": self.start_u_hat,
            "candidates_tried": float(self.candidates_tried),
            "evaluations": float(self.evaluations),
            "inner_iterations": float(self.inner_iterations),
            "ess_rejections": float(self.ess_rejections),
            "ess_checks": float(self.ess_checks),
            "ess_threshold": self.threshold,
        }


class ESSSearch:
    """Searches U_hat for the next policy without running trials.

    Parameters
    ----------
    policy : Policy
    config : SearchConfig
    """

    def __init__(self, policy: Policy, config: SearchConfig | None = None):
        self.policy = policy
        self.config = config or SearchConfig()
        self._estimator: ReturnEstimator | None = None

    def estimator(self, memory: TrialMemory) -> ReturnEstimator:
        """The estimator over ``memory``, kept across calls so its mixture cache is incremental."""
        if self._estimator is None or self._estimator.memory is not memory:
            self._estimator = ReturnEstimator(self.policy, memory, self.config.estimator_config())
        else:
            self._estimator.refresh()
        return self._estimator

    def objective(self, e: Estimate) -> np.ndarray:
        """What the search maximises at the K thetas of an estimate, shape (K,); ours: U_hat itself."""
        return e.u_hat

    def prepare(self, est: ReturnEstimator) -> None:
        """Called once per search with the refreshed estimator (hook for subclasses)."""

    def admissible(self, est: ReturnEstimator, theta: np.ndarray, thr: float) -> bool:
        """May the ascent step to ``theta``?  Ours: ESS(theta) >= thr (the ESS search region)."""
        return thr <= 0 or float(est.ess(theta)) >= thr

    def precondition(self, g: np.ndarray) -> np.ndarray:
        """The step direction d from the gradient g (shape (n,)); ours: g itself (steepest ascent)."""
        return g

    def first_step(self, g: np.ndarray, d: np.ndarray, slope: float) -> float:
        """The first trial step size a (the step is a * d) of a line search; ours: ``initial_step`` parameter units."""
        return self.config.initial_step / float(np.linalg.norm(d))

    def stop_after_step(self) -> bool:
        """Called after each accepted step: end the ascent there?  Ours: no (only the stopping rules above)."""
        return False

    def candidates(self, memory: TrialMemory) -> np.ndarray:
        """Candidate starting points, shape (C, n): all past policies, or the last one."""
        thetas = memory.policy_thetas
        return thetas if self.config.memory else thetas[-1:]

    def search(self, memory: TrialMemory, threshold: float | None = None) -> SearchResult:
        """Find the next theta (Section 5).

        ``threshold`` (absolute ESS) replaces the configured one for this call.
        """
        cfg = self.config
        est = self.estimator(memory)
        self.prepare(est)
        evals0 = est.evaluations
        checks0 = est.ess_checks
        thr = cfg.threshold(memory.n_trials) if threshold is None else min(float(threshold), memory.n_trials)
        cands = self.candidates(memory)
        rank = est.rank_past_policies()
        if not cfg.memory:
            rank = est.evaluate(cands, baseline=False)
        order = np.argsort(-self.objective(rank), kind="stable")
        feasible = [int(i) for i in order if rank.ess[i] >= thr]
        if not feasible:  # nothing meets the threshold: start from the highest-ESS candidate
            feasible = [int(np.argmax(rank.ess))]
        best: tuple | None = None
        tried = 0
        total_inner = 0
        total_rej = 0
        for c in feasible[: cfg.n_starts]:
            tried += 1
            start = est.evaluate(cands[c])
            u0 = float(self.objective(start)[0])
            theta, u, ess, inner, reason, rej, path = self._ascend(est, cands[c], u0, start.ess[0], thr, evals0)
            total_inner += inner
            total_rej += rej
            if best is None or (np.isfinite(u) and not u <= best[1]):  # a NaN start never blocks others
                best = (theta, u, ess, u0, reason, path)
            # keep backtracking only while ascents make no progress over their start
            if u > u0 + cfg.ftol * max(1.0, abs(u0)):
                break
            if cfg.max_evaluations and est.evaluations - evals0 >= cfg.max_evaluations:
                break
        theta, u, ess, u0, reason, path = best
        objective_value = u
        if type(self).objective is not ESSSearch.objective:  # report U_hat itself, not the objective
            u = float(est.evaluate(theta).u_hat[0])
        return SearchResult(
            theta=np.array(theta),
            u_hat=float(u),
            objective=float(objective_value),
            ess=float(ess),
            start_u_hat=float(u0),
            candidates_tried=tried,
            evaluations=int(est.evaluations - evals0),
            inner_iterations=total_inner,
            stop_reason=reason,
            ess_rejections=total_rej,
            threshold=float(thr),
            ess_checks=int(est.ess_checks - checks0),
            path=path,
        )

    def _direction(self, est: ReturnEstimator, theta: np.ndarray, u: float) -> np.ndarray:
        if self.config.step_direction == "analytic":
            return est.grad_u_hat(theta)
        return est.fd_grad_u_hat(theta, self.config.fd_step, self.config.fd_scheme, u_center=u,
                                 objective=self.objective)[0]

    def _ascend(self, est, theta, u, ess, thr, evals0):
        """Gradient ascent with an Armijo line search, constrained to ESS >= thr."""
        cfg = self.config
        theta = np.array(theta, dtype=float)
        u, ess = float(u), float(ess)
        path = [theta.copy()]
        alpha = None
        rejections = 0
        reason = "max_inner_iterations"
        for it in range(cfg.max_inner_iterations):
            if cfg.max_evaluations and est.evaluations - evals0 >= cfg.max_evaluations:
                reason = "max_evaluations"
                return theta, u, ess, it, reason, rejections, path
            g = self._direction(est, theta, u)
            gnorm = float(np.linalg.norm(g))
            if not np.isfinite(gnorm):
                return theta, u, ess, it, "non_finite_gradient", rejections, path
            if gnorm <= cfg.grad_tol:
                return theta, u, ess, it, "gradient_tolerance", rejections, path
            d = self.precondition(g)
            slope = gnorm**2 if d is g else float(g @ d)  # the directional derivative g.d
            if not slope > 0:
                return theta, u, ess, it, "non_ascent_direction", rejections, path
            a0 = self.first_step(g, d, slope)
            a = a0 if alpha is None else alpha / cfg.armijo_beta
            a = min(a, a0 * 2**10)
            accepted = False
            for _ in range(cfg.max_backtracks):
                trial = theta + a * d
                if not self.admissible(est, trial, thr):  # cheap: no baseline
                    rejections += 1
                    a *= cfg.armijo_beta
                    continue
                e = est.evaluate(trial)
                u_new, ess_new = float(self.objective(e)[0]), float(e.ess[0])
                if np.isfinite(u_new) and u_new >= u + cfg.armijo_c * a * slope:
                    accepted = True
                    break
                a *= cfg.armijo_beta
            if not accepted:
                return theta, u, ess, it, "no_acceptable_step", rejections, path
            improvement = u_new - u
            theta, u, ess, alpha = trial, u_new, ess_new, a
            path.append(theta.copy())
            if improvement <= cfg.ftol * max(1.0, abs(u)):
                return theta, u, ess, it + 1, "ftol", rejections, path
            if self.stop_after_step():
                return theta, u, ess, it + 1, "region_boundary", rejections, path
        return theta, u, ess, cfg.max_inner_iterations, reason, rejections, path
