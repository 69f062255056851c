"""Importance-sampled estimates of the expected return U(theta) from all past trials.

Everything here works on log-likelihood ratios and never exponentiates a raw sum:
weights are shifted by their maximum and normalised with ``logsumexp``.

Notation (Sections 2, 3 and 5 of Tang and Abbeel 2010)
-----------------------------------------------------
``N``  trials in memory, ``J`` distinct generating policies with trial counts n_j,
``T``  padded number of action steps, ``L`` padded number of reward steps (L >= T),
``K``  parameter vectors evaluated at once, ``n`` policy parameters.

* Fused (mixture) sampling distribution, Section 2:
  ``Q(tau) = sum_j (n_j / N) P(tau; theta_j)``, and for prefixes (eq. 3.2)
  ``Q(tau_{1:t}) = sum_j (n_j / N) P(tau_{1:t}; theta_j)``.
* Likelihood ratio ``w_i(theta) = P(tau_i; theta) / Q(tau_i)``; the dynamics cancel,
  so only ``sum_t log pi_theta(u_t | s_t)`` is needed.
* Plain IS, eq. 2.2: ``U_hat = (1/N) sum_i w_i R_i``.
* Weighted IS with a baseline, eq. 5.1:
  ``U_hat = sum_i w_i (R_i - b^T grad log P(tau_i; theta)) / sum_i w_i``.
* Per-decision form, eq. 3.2: the reward at step t is weighted by the prefix ratio
  ``w_{i,t} = P(tau_{i,1:t}; theta) / Q(tau_{i,1:t})`` and (weighted form) normalised
  per step, ``U_hat = sum_t sum_i w_it (r_it - b_t^T g_it) / sum_i w_it``.
* ESS, Section 5: ``ESS = N / (1 + Var(w~))`` with ``w~ = w / mean(w)``, which equals
  Kish's ``(sum w)^2 / sum w^2``.

This module never imports rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg
from scipy.special import logsumexp

from isps_ros.baselines import baselined_mean
from isps_ros.policies import Policy, as_theta_batch
from isps_ros.trial import TrialArrays, TrialMemory


class MixtureCache:
    """Cached log Q of every trial prefix under the mixture of all past policies.

    Stores the unnormalised ``log S_it = log sum_j n_j P(tau_{i,1:t}; theta_j)`` of
    shape (N, T), so ``log Q(tau_{i,1:t}) = log S_it - log N``.  :meth:`update`
    absorbs what changed since the last call at the cost of
    O(new trials x all policies + old trials x policies whose count changed),
    never a full recompute: for a policy whose count rose by d, ``S`` gains
    ``d * P(tau; theta_j)`` (a ``logaddexp``).

    Parameters
    ----------
    policy : Policy
    memory : TrialMemory
    """

    def __init__(self, policy: Policy, memory: TrialMemory):
        self.policy = policy
        self.memory = memory
        self._log_s = np.zeros((0, 0))
        self._log_p = np.zeros((0, 0))
        self._counts = np.zeros(0)
        #: number of per-step log-density evaluations done so far (trials x policies x steps)
        self.evaluations = 0

    @property
    def n_trials(self) -> int:
        return self._log_s.shape[0]

    def _prefix_log_p(self, thetas: np.ndarray, arr: TrialArrays, rows: slice) -> np.ndarray:
        """Cumulative log P(tau_{i,1:t}; theta_j), shape (J, rows, T)."""
        lp = self.policy.trajectory_log_prob(thetas, arr.states[rows], arr.actions[rows], arr.mask[rows])
        self.evaluations += lp.size
        return np.cumsum(lp, axis=-1)

    def update(self) -> "MixtureCache":
        """Absorb new trials and new or grown policies (incremental)."""
        arr = self.memory.arrays()
        N, T = arr.mask.shape
        counts = self.memory.policy_counts
        thetas = self.memory.policy_thetas
        n_old = self.n_trials
        if n_old == N and np.array_equal(counts, self._counts):
            return self
        log_s = self._log_s
        if log_s.shape[1] < T:  # a longer trial arrived: padded steps keep the last prefix value
            pad = np.repeat(log_s[:, -1:] if log_s.shape[1] else np.zeros((n_old, 1)), T - log_s.shape[1], axis=1)
            log_s = np.concatenate([log_s, pad], axis=1) if log_s.shape[1] else pad
        old_counts = np.zeros_like(counts)
        old_counts[: self._counts.size] = self._counts
        grown = np.flatnonzero(counts > old_counts)
        J = counts.size
        log_p = np.zeros((J, N))
        log_p[: self._log_p.shape[0], :n_old] = self._log_p
        if n_old and grown.size:  # old trials: add the count increments of changed policies
            lp = self._prefix_log_p(thetas[grown], arr, slice(0, n_old))
            log_p[grown, :n_old] = lp[..., -1]
            incr = np.log(counts[grown] - old_counts[grown])[:, None, None] + lp
            log_s = np.logaddexp(log_s, logsumexp(incr, axis=0))
        if N > n_old:  # new trials: the full mixture with the current counts
            lp = self._prefix_log_p(thetas, arr, slice(n_old, N))
            log_p[:, n_old:] = lp[..., -1]
            new = logsumexp(np.log(counts)[:, None, None] + lp, axis=0)
            log_s = np.concatenate([log_s, new], axis=0) if n_old else new
        self._log_s = log_s
        self._log_p = log_p
        self._counts = counts.copy()
        return self

    def full_recompute(self) -> np.ndarray:
        """log S from scratch (all trials x all policies); for tests and benchmarks."""
        arr = self.memory.arrays()
        counts = self.memory.policy_counts
        lp = self._prefix_log_p(self.memory.policy_thetas, arr, slice(None))
        return logsumexp(np.log(counts)[:, None, None] + lp, axis=0)

    @property
    def log_p_policies(self) -> np.ndarray:
        """log P(tau_i; theta_j) of every trial under every past policy, shape (J, N).

        A by-product of the updates; it makes the ESS and the trajectory estimate at
        every past policy (the search's candidates) nearly free.
        """
        return self._log_p

    @property
    def log_q_prefix(self) -> np.ndarray:
        """log Q(tau_{i,1:t}), shape (N, T)."""
        return self._log_s - np.log(self.memory.n_trials)

    @property
    def log_q(self) -> np.ndarray:
        """log Q(tau_i) of whole trajectories, shape (N,)."""
        return self.log_q_prefix[:, -1]


def log_ess(log_w: np.ndarray, axis: int = -1) -> np.ndarray:
    """log ESS = 2 logsumexp(log w) - logsumexp(2 log w)  (= log N/(1 + Var(w~)))."""
    return log_ess_and_mean_weight(log_w, axis)[0]


def log_ess_and_mean_weight(log_w: np.ndarray, axis: int = -1) -> tuple[np.ndarray, np.ndarray]:
    """:func:`log_ess` and log((1/N) sum w), the log of the mean raw weight, from one logsumexp of log w."""
    lse = logsumexp(log_w, axis=axis)
    return 2.0 * lse - logsumexp(2.0 * log_w, axis=axis), lse - np.log(log_w.shape[axis])


def normalized_weights(log_w: np.ndarray, axis: int = -1) -> np.ndarray:
    """w~ = w / mean(w) computed stably from log weights (mean 1 along ``axis``)."""
    n = log_w.shape[axis]
    # logsumexp's own shift by the maximum, with one exp instead of two (this is hot)
    top = np.max(log_w, axis=axis, keepdims=True)
    top = np.where(np.isfinite(top), top, 0.0)
    e = np.exp(log_w - top)
    return e * (n / np.sum(e, axis=axis, keepdims=True))


@dataclass
class Estimate:
    """U_hat and its diagnostics at K parameter vectors.

    Attributes
    ----------
    u_hat : ndarray, shape (K,)
        The estimate of U(theta) (eq. 5.1, 2.2 or 3.2 as configured).
    ess : ndarray, shape (K,)
        Effective sample size of the whole-trajectory weights.
    u_hat_plain : ndarray, shape (K,)
        The same estimate without the baseline term.
    se : ndarray, shape (K,) or None
        A standard error of the weighted-IS estimate at theta.  With the estimator's
        ``se_form`` "trajectory" (the default) it is that of the trajectory estimate,
        the larger of

        * the delta-method one, sqrt(sum_i w~_i^2 (R_i - U_plain)^2) / N (w~ the
          mean-1 trajectory weights), and
        * s(theta) / sqrt(ESS), s(theta)^2 = sum_i w~_i d_i^2 / N with d_i the deviation
          of R_i from the mean return of its own policy's trials (with the
          n_j / (n_j - 1) correction): the per-trial noise at theta, which never
          compares R_i with the estimate, so a few agreeing lucky trials that carry
          all the weight cannot make it small (with ``se_noise_prior_df`` > 0 the
          d_i^2 of each policy are rescaled to its moderated within variance:
          :func:`moderated_variances`).

        With ``se_form`` "per_decision" it is that of the per-decision estimate
        (eq. 3.2), whose step-t reward carries only the prefix weight w~_it (mean-1 per
        step), the larger of

        * the delta-method one, sqrt(sum_i e_i^2) / N with
          e_i = sum_t w~_it (r_it - U_plain,t), and
        * s(theta) / sqrt(ESS_pd), the per-decision ESS

              ESS_pd = N^2 1^T C 1 / sum_i w~_i^T C w~_i      (w~_i = (w~_i1..w~_iT))

          with C (T, T) the covariance of the per-step rewards' deviations from their
          own policy's step means, pooled over the memory: a move that changes only
          late prefix weights costs ESS_pd only as much as the noise of the late
          rewards is worth.

        Both forms coincide when every prefix weight of a trial equals its trajectory
        weight (e.g. at the only policy in memory).
    coverage : ndarray, shape (K,) or None
        The mean raw trajectory weight (1/N) sum_i w_i(theta), w_i the ratio to the mixture
        of past policies (eq. 5.1), computed in log space (logsumexp): expectation 1, below 1
        where trajectories theta would produce are missing from the memory.
    """

    u_hat: np.ndarray
    ess: np.ndarray
    u_hat_plain: np.ndarray
    se: np.ndarray | None = None
    coverage: np.ndarray | None = None


@dataclass
class EstimatorConfig:
    """How U_hat is formed (the estimator part of :class:`~isps_ros.search.SearchConfig`)."""

    #: "wis" for weighted importance sampling (eq. 5.1) or "is" for plain (eq. 2.2)
    weighting: str = "wis"
    #: "per_decision" (eq. 3.2) or "trajectory" (eq. 2.1/5.1)
    estimate: str = "per_decision"
    #: 0: no baseline; 1: minimum-variance baseline (eq. 4.2/5.2: a vector for the
    #: trajectory estimate, a matrix -- one vector per time step -- for the
    #: per-decision estimate); >= 2: recursive baselines on the baselines' own
    #: expectations, to that depth
    baseline_depth: int = 1
    #: ridge added to the baseline's Fisher-like matrix, relative to its mean diagonal
    ridge: float = 1e-3
    #: data-matched extra ridge: + baseline_shrinkage * n / ESS2 of the regression weights (0 = off)
    baseline_shrinkage: float = 10.0
    #: weighted IS only: clip each baselined (per-step) estimate to the range of its sample
    #: values; without the baseline WIS is a convex combination of them, so a baselined value
    #: outside that hull is extrapolation (plain IS is never clipped: it is not a convex combination)
    clip_to_hull: bool = True
    #: data-splitting folds for the baseline (footnote 2); 1 means no splitting
    baseline_folds: int = 1
    #: discount gamma applied to the stored rewards (the testbeds use 1)
    gamma: float = 1.0
    #: per-decision only: subtract a state-value control variate V_t(s_t) (:func:`state_values`, a
    #: polynomial in the state fitted per step to the reward-to-go, its degree following the memory's
    #: size), whose expectation under every theta is zero, with the regression coefficient at the
    #: policy run last where it removes at least CV_MIN_SHARE of that estimate's variance, else not at
    #: all (docs/algorithm.md, "State-value control variate"); False is the paper's estimator
    state_baseline: bool = False
    #: the noise floor of the standard error (Estimate.se: s(theta)) moderates each policy's within variance
    #: s_j^2 towards the median s_0^2 of the policies' within variances with this many prior degrees of
    #: freedom, (d s_0^2 + (n_j - 1) s_j^2) / (d + n_j - 1) (Smyth 2004), so that a batch whose trials
    #: happened to agree is not read as noise-free; 0: each policy's own
    se_noise_prior_df: float = 0.0
    #: with clip_to_hull, weighted per-decision IS: also clip the whole U_hat, the state baseline's term
    #: included, to [sum_t min_i r_it, sum_t max_i r_it] of the recorded step rewards, the range the
    #: per-decision weighted mean of the rewards themselves lies in (without the state baseline the
    #: per-step clip already keeps U_hat there; with it, U_hat can leave the return's range: acrobot
    #: proposals predicted up to +296 for returns <= 0)
    clip_sum_to_hull: bool = False

    def __post_init__(self):
        if self.weighting not in ("wis", "is"):
            raise ValueError(f"weighting must be 'wis' or 'is', got {self.weighting!r}")
        if self.estimate not in ("per_decision", "trajectory"):
            raise ValueError(f"estimate must be 'per_decision' or 'trajectory', got {self.estimate!r}")
        if int(self.baseline_depth) != self.baseline_depth or self.baseline_depth < 0:
            raise ValueError(f"baseline_depth must be a non-negative integer, got {self.baseline_depth!r}")
        if not self.ridge >= 0:
            raise ValueError(f"ridge must be >= 0, got {self.ridge!r}")
        if not self.baseline_shrinkage >= 0:
            raise ValueError(f"baseline_shrinkage must be >= 0, got {self.baseline_shrinkage!r}")
        if int(self.baseline_folds) != self.baseline_folds or self.baseline_folds < 1:
            raise ValueError(f"baseline_folds must be an integer >= 1, got {self.baseline_folds!r}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma!r}")
        if not self.se_noise_prior_df >= 0:
            raise ValueError(f"se_noise_prior_df must be >= 0, got {self.se_noise_prior_df!r}")
        if self.state_baseline and self.estimate != "per_decision":
            raise ValueError("state_baseline needs estimate 'per_decision' (it weights V_t(s_t) by prefix ratios);"
                             " set state_baseline False for the trajectory estimate")


class ReturnEstimator:
    """U_hat(theta), ESS(theta) and grad U_hat(theta) from every trial in memory.

    Parameters
    ----------
    policy : Policy
    memory : TrialMemory
        Must be non-empty.  The estimator reads it when :meth:`refresh` is called.
    config : EstimatorConfig
    """

    #: the standard errors :attr:`Estimate.se` can take (see there)
    SE_FORMS = ("trajectory", "per_decision")

    def __init__(self, policy: Policy, memory: TrialMemory, config: EstimatorConfig | None = None,
                 se_form: str = "trajectory"):
        if se_form not in self.SE_FORMS:
            raise ValueError(f"se_form must be one of {self.SE_FORMS}, got {se_form!r}")
        self.policy = policy
        self.memory = memory
        self.config = config or EstimatorConfig()
        #: which standard error :meth:`evaluate` reports (:attr:`Estimate.se`)
        self.se_form = se_form
        self.mixture = MixtureCache(policy, memory)
        self._wis = self.config.weighting == "wis"
        self._clip = self.config.clip_to_hull and self._wis
        #: number of thetas at which U_hat was evaluated since construction
        self.evaluations = 0
        #: number of thetas at which only the (cheap) ESS was computed
        self.ess_checks = 0
        self._g_buf = None  # see _score_buffer
        self.refresh()

    def refresh(self) -> "ReturnEstimator":
        """Re-read the memory (incremental mixture update)."""
        if self.memory.n_trials == 0:
            raise ValueError("the memory is empty: run trials first")
        self.mixture.update()
        arr = self.memory.arrays()
        N, T = arr.mask.shape
        L = arr.rewards.shape[1]
        disc = self.config.gamma ** np.arange(L)
        rewards = arr.rewards * disc
        # reward at step t >= T (after the last possible action) is weighted by the full ratio
        self._returns = rewards.sum(axis=1)
        self._noise_basis = None  # per-decision ESS's noise covariance, derived on first use
        step_of_reward = np.minimum(np.arange(L), T - 1)
        # per-decision: sum rewards into their prefix step (rewards past T fold into step T-1)
        self._step_rewards = np.zeros((N, T))
        np.add.at(self._step_rewards, (slice(None), step_of_reward), rewards)
        #: the range of the per-decision weighted mean of the step rewards (clip_sum_to_hull)
        self._u_range = (float(self._step_rewards.min(axis=0).sum()), float(self._step_rewards.max(axis=0).sum()))
        #: the theta-independent term of U_hat: beta mean_i V_0(s_i0) with the state baseline, else 0
        self._u_offset = 0.0
        #: the polynomial degree of the state baseline fitted (0: off, or too few trials for one)
        self.state_baseline_degree = 0
        #: the coefficient of the state baseline in U_hat (0: the plain estimate; see control_variate_coefficient)
        self.state_baseline_beta = 0.0
        #: the share of the last policy's estimate variance the state baseline would remove (NaN: not fitted)
        self.state_baseline_share = float("nan")
        if self.config.state_baseline:
            # U_hat = beta mean_i V_0(s_i0) + sum_t WIS_t(r_t - beta (V_t(s_t) - V_{t+1}(s_{t+1}))), V_T = 0:
            # at beta = 1 the per-decision estimate of the temporal-difference residuals (docs/algorithm.md)
            # fitted where the search looks: the trials weighted for the policy run last, tempered
            # until there are FIT_ESS_PER_COEFFICIENT trials per coefficient
            # (the richest polynomial with that many trials: quadratic, else linear, else none)
            ds = arr.states.shape[-1]
            degree = next((d for d in (2, 1) if N >= FIT_ESS_PER_COEFFICIENT * state_value_coefficients(ds, d)), 0)
            if degree:
                last = int(arr.policy_index[-1])
                target = FIT_ESS_PER_COEFFICIENT * state_value_coefficients(ds, degree)
                fit_w = tempered_weights(self.mixture.log_p_policies[last] - self.mixture.log_q, target)
                values = state_values(arr.states, self._step_rewards, arr.mask, fit_w, degree=degree)
                c = values.copy()
                c[:, :-1] -= values[:, 1:]  # c_t = V_t - V_{t+1}: r_t - c_t is the residual
                # its coefficient: the regression one at the policy run last, used where it removes
                # at least CV_MIN_SHARE of that estimate's variance (a fit that explains less is noise)
                theta_last = self.memory.policy_thetas[last]
                log_p = np.cumsum(self.policy.trajectory_log_prob(theta_last, arr.states, arr.actions, arr.mask)
                                  .reshape(N, T), axis=1)
                beta, self.state_baseline_share = control_variate_coefficient(
                    self._step_rewards, c, log_p - self.mixture.log_q_prefix)
                if self.state_baseline_share < CV_MIN_SHARE:
                    beta = 0.0
                self._u_offset = beta * float(np.mean(values[:, 0]))
                self._step_rewards = self._step_rewards - beta * c
            self.state_baseline_degree = degree
            self.state_baseline_beta = beta if degree else 0.0
        #: the returns whose noise the standard errors measure, and which rank the search's starts:
        #: R_i - beta V_0(s_i0) with the state baseline (its residuals' sum over steps telescopes to that)
        self._se_returns = self._step_rewards.sum(axis=1) if self.config.state_baseline else self._returns
        self._within_sq = _within_policy_squared_deviations(self._se_returns, arr.policy_index,
                                                            self.config.se_noise_prior_df)
        self._log_q_prefix = self.mixture.log_q_prefix
        self._log_q_prefix_tm = np.ascontiguousarray(self._log_q_prefix.T)
        self._step_rewards_tm = np.ascontiguousarray(self._step_rewards.T)
        self._step_min = self._step_rewards.min(axis=0)
        self._step_max = self._step_rewards.max(axis=0)
        # time-major copies (T, N, .) so per-step batches need no transposes; read-only
        # and owning their data, so a policy may memoise what it derives from them
        self._states_tm = _frozen(arr.states.transpose(1, 0, 2))
        self._actions_tm = _frozen(arr.actions.transpose(1, 0, 2))
        self._mask_tm = np.ascontiguousarray(arr.mask.T)
        self._pad_tm = ~self._mask_tm
        self._any_pad = bool(self._pad_tm.any())
        return self

    # -- log weights ---------------------------------------------------------------------------
    def log_weights(self, theta: np.ndarray, prefix: bool = False) -> np.ndarray:
        """log w_i(theta) (shape (K, N)), or the prefix log ratios (shape (K, N, T)).

        Parameters
        ----------
        theta : ndarray, shape (n,) or (K, n)
        prefix : bool
            Return ``log P(tau_{1:t}; theta) - log Q(tau_{1:t})`` for every step.
        """
        batch, single = as_theta_batch(theta, self.policy.n_params)
        if prefix:
            out = self._log_w_tm(batch).transpose(0, 2, 1)
        else:
            out = self._step_log_prob_tm(batch).sum(axis=1) - self._log_q_prefix_tm[-1]
        return out[0] if single else out

    def _step_log_prob_tm(self, batch: np.ndarray) -> np.ndarray:
        """log pi_theta(u_it | s_it), time-major, 0 at padded steps; shape (K, T, N)."""
        lp = self.policy.log_prob(batch, self._states_tm, self._actions_tm)
        if self._any_pad:
            lp[:, self._pad_tm] = 0.0  # not a product: -inf * 0 would be nan
        return lp

    def _log_w_tm(self, batch: np.ndarray) -> np.ndarray:
        """Time-major prefix log ratios, shape (K, T, N)."""
        lp = _prefix_sum(self._step_log_prob_tm(batch), axis=1)
        lp -= self._log_q_prefix_tm
        return lp

    def rank_past_policies(self) -> Estimate:
        """ESS and the baseline-free trajectory WIS estimate at every past policy, shape (J,).

        Uses the cached log P(tau_i; theta_j), so it costs O(J N) and no policy
        evaluation.  ``u_hat`` here is always the trajectory WIS estimate (eq. 5.1
        without baseline), whatever the configured form: it ranks search starts.
        With ``state_baseline`` it is the trajectory estimate of the same control
        variate, beta mean_i V_0(s_i0) + WIS(R_i - beta V_0(s_i0)), the returns the standard error
        measures too: on the raw returns the initial state's noise, which U_hat and the
        standard error no longer carry, ranked LQR policies by their trials' luck
        (docs/results.md, session 24).
        """
        log_w = self.mixture.log_p_policies - self._log_q_prefix[:, -1]
        w = normalized_weights(log_w, axis=-1)
        u = np.mean(w * self._se_returns, axis=-1) + self._u_offset
        log_e, log_c = log_ess_and_mean_weight(log_w)
        return Estimate(u, np.exp(log_e), u, self._standard_error(w), np.exp(log_c))

    def ess(self, theta: np.ndarray) -> np.ndarray:
        """ESS(theta) = N / (1 + Var(w~)) (Section 5), shape (K,) or scalar."""
        self.ess_checks += 1 if np.ndim(theta) == 1 else len(theta)
        return np.exp(log_ess(self.log_weights(theta)))

    def _trajectory_scores(self, theta: np.ndarray) -> np.ndarray:
        """Whole-trajectory scores grad log P(tau_i; theta), shape (N, n)."""
        return self._step_scores_tm(theta).sum(axis=0)

    def _step_scores_tm(self, theta: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """grad log pi_theta(u_it | s_it), time-major, 0 at padded steps; shape (T, N, n)."""
        g = self.policy.grad_log_prob(theta, self._states_tm, self._actions_tm, out=out)
        if self._any_pad:
            g[self._pad_tm] = 0.0
        return g

    def fisher_information(self, theta: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Trajectory Fisher information at ``theta`` from the trials ``rows`` (index array), shape (n, n).

        ``F = mean_i sum_t g_it g_it^T`` with ``g_it = grad log pi_theta(u_it | s_it)``: for
        trials drawn from pi_theta, ``KL(P_theta || P_theta+delta) ~= delta^T F delta / 2``
        (the dynamics cancel; the cross-step terms vanish in expectation).  A ridge of 1e-6
        of its mean eigenvalue keeps it invertible.
        """
        g = self.policy.grad_log_prob(np.asarray(theta, dtype=float), self._states_tm[:, rows],
                                      self._actions_tm[:, rows])  # (T, r, n)
        if self._any_pad:
            g[self._pad_tm[:, rows]] = 0.0
        g = g.reshape(-1, g.shape[-1])
        F = g.T @ g / len(rows)
        return F + 1e-6 * max(float(np.trace(F)) / F.shape[0], 1e-300) * np.eye(F.shape[0])

    def _scores(self, theta: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Prefix scores grad log P(tau_{i,1:t}; theta), time-major, shape (T, N, n).

        The policy methods treat their first two axes alike, so they are called on
        the time-major arrays directly.
        """
        return _prefix_sum(self._step_scores_tm(theta, out=out), axis=0)

    # -- U_hat ---------------------------------------------------------------------------------
    #: thetas per internal batch: bounds the (chunk, T, N, n) score arrays
    chunk = 8

    def evaluate(self, theta: np.ndarray, baseline: bool = True) -> Estimate:
        """U_hat, ESS and the baseline-free U_hat at one or several thetas.

        Parameters
        ----------
        theta : ndarray, shape (n,) or (K, n)
        baseline : bool
            If False, skip the baseline term (``u_hat`` is then ``u_hat_plain``); this
            costs no scores and is several times cheaper.

        Returns
        -------
        Estimate with arrays of shape (K,) (K = 1 for a single theta).
        """
        batch, _ = as_theta_batch(theta, self.policy.n_params)
        self.evaluations += batch.shape[0]
        if batch.shape[0] > self.chunk:
            parts = [self._evaluate(batch[i : i + self.chunk], baseline) for i in range(0, batch.shape[0], self.chunk)]
            return Estimate(*(np.concatenate([getattr(p, f) for p in parts])
                              for f in ("u_hat", "ess", "u_hat_plain", "se", "coverage")))
        return self._evaluate(batch, baseline)

    def _evaluate(self, batch: np.ndarray, baseline: bool) -> Estimate:
        cfg = self.config
        log_w_prefix = self._log_w_tm(batch)  # (K, T, N)
        log_w = log_w_prefix[:, -1, :]
        log_e, log_c = log_ess_and_mean_weight(log_w)
        ess, cov = np.exp(log_e), np.exp(log_c)
        w_traj = normalized_weights(log_w, axis=-1)
        if self.se_form == "per_decision":
            se = self._standard_error_per_decision(w_traj, normalized_weights(log_w_prefix, axis=-1))
        else:
            se = self._standard_error(w_traj)
        N = log_w.shape[1]
        if cfg.estimate == "trajectory":
            w = _weights(log_w, cfg.weighting)  # (K, N)
            h = np.broadcast_to(self._returns, w.shape)
            plain = np.mean(w * h, axis=1)
            if cfg.baseline_depth == 0 or not baseline:
                return Estimate(plain, ess, plain, se, cov)
            g = np.stack([self._trajectory_scores(th) for th in batch])  # (K, N, n)
            u = baselined_mean(w, g, h[..., None], cfg.baseline_depth, cfg.ridge, cfg.baseline_folds,
                               shrinkage=cfg.baseline_shrinkage, centre=self._wis)[..., 0]
            if self._clip:
                u = np.clip(u, self._returns.min(), self._returns.max())
            return Estimate(u, ess, plain, se, cov)
        # per-decision: one weighted mean per step (axis N), summed over steps
        w = _weights(log_w_prefix, cfg.weighting)  # (K, T, N)
        h = np.broadcast_to(self._step_rewards_tm, w.shape)  # (K, T, N)
        plain = self._clip_sum(np.mean(w * h, axis=2).sum(axis=1) + self._u_offset)
        if cfg.baseline_depth == 0 or not baseline:
            return Estimate(plain, ess, plain, se, cov)
        K, T = w.shape[:2]
        g = self._score_buffer(K, T, N)
        for k, th in enumerate(batch):
            self._scores(th, out=g[k])
        w = w.reshape(K * T, N)
        u = baselined_mean(
            w,
            g.reshape(K * T, N, -1),
            h.reshape(K * T, N, 1),
            cfg.baseline_depth,
            cfg.ridge,
            cfg.baseline_folds,
            overwrite_g=True,
            shrinkage=cfg.baseline_shrinkage,
            centre=self._wis,
        ).reshape(K, T)
        if self._clip:
            u = np.clip(u, self._step_min, self._step_max)
        return Estimate(self._clip_sum(u.sum(axis=1) + self._u_offset), ess, plain, se, cov)

    def _clip_sum(self, u: np.ndarray) -> np.ndarray:
        """U_hat (K,) clipped to the range of the step rewards' per-decision mean (``clip_sum_to_hull``), else u."""
        if self._clip and self.config.clip_sum_to_hull:
            return np.clip(u, *self._u_range)
        return u

    def _standard_error(self, w: np.ndarray) -> np.ndarray:
        """:attr:`Estimate.se` for mean-1 trajectory weights w~ of shape (K, N); shape (K,)."""
        N = w.shape[-1]
        R = self._se_returns
        u = w @ R / N
        delta = np.sqrt(np.einsum("kn,kn->k", w * w, (R - u[:, None]) ** 2)) / N
        ess = np.sum(w, axis=-1) ** 2 / np.sum(w * w, axis=-1)
        noise = np.sqrt(np.maximum(w @ self._within_sq / N, 0.0) / ess)
        return np.maximum(delta, noise)

    def _standard_error_per_decision(self, w: np.ndarray, w_prefix: np.ndarray) -> np.ndarray:
        """:attr:`Estimate.se` of the per-decision form; w (K, N) trajectory, w_prefix (K, T, N) prefix weights (mean 1)."""
        N = w.shape[-1]
        h = self._step_rewards_tm  # (T, N)
        mu = np.einsum("ktn,tn->kt", w_prefix, h) / N
        e = np.einsum("ktn,tn->kn", w_prefix, h) - np.einsum("ktn,kt->kn", w_prefix, mu)
        delta = np.sqrt(np.einsum("kn,kn->k", e, e)) / N
        B, total = self._noise_covariance_factor()
        s2 = np.maximum(w @ self._within_sq / N, 0.0)
        if total <= 0.0:  # no within-policy noise (single-trial policies, noise-free returns): s2 is 0 too
            return delta
        Bw = np.einsum("rt,ktn->krn", B, w_prefix)
        ess_pd = N * N * total / np.maximum(np.einsum("krn,krn->k", Bw, Bw), 1e-300)
        return np.maximum(delta, np.sqrt(s2 / ess_pd))

    def _noise_covariance_factor(self) -> tuple[np.ndarray, float]:
        """B (r, T) with B^T B proportional to the within-policy step-reward covariance C, and 1^T C 1 in B's units.

        The deviations of the per-step rewards from their policy's step means (n_j / (n_j - 1)
        corrected), reduced by an SVD to the directions holding all but 1e-6 of their energy
        (at most 64): the per-decision ESS costs O(r T N) per theta instead of O(T^2 N).
        """
        if self._noise_basis is None:
            idx = self.memory.arrays().policy_index
            J = int(idx.max()) + 1
            n = np.bincount(idx, minlength=J).astype(float)
            h = self._step_rewards  # (N, T)
            means = np.zeros((J, h.shape[1]))
            np.add.at(means, idx, h)
            means /= np.maximum(n, 1.0)[:, None]
            scale = np.sqrt(np.where(n > 1, n / np.maximum(n - 1.0, 1.0), 0.0))[idx]
            D = (h - means[idx]) * scale[:, None]
            try:
                _, S, Vt = np.linalg.svd(D, full_matrices=False)
            except np.linalg.LinAlgError:
                # LAPACK's divide-and-conquer SVD (gesdd) fails to converge on some finite matrices, e.g. the
                # 0/1 step rewards of 210 InvertedPendulum-v5 trials; the QR-iteration one (gesvd) does not
                _, S, Vt = linalg.svd(D, full_matrices=False, lapack_driver="gesvd")
            energy = S**2
            if energy.size == 0 or energy.sum() <= 0.0:
                self._noise_basis = (np.zeros((0, h.shape[1])), 0.0)
            else:
                r = int(min(np.searchsorted(np.cumsum(energy), (1.0 - 1e-6) * energy.sum()) + 1, 64, S.size))
                B = S[:r, None] * Vt[:r]
                one = B.sum(axis=1)
                self._noise_basis = (B, float(one @ one))
        return self._noise_basis

    def _score_buffer(self, K: int, T: int, N: int) -> np.ndarray:
        """A (K, T, N, n) scratch array for prefix scores, kept between evaluations.

        One buffer of ``chunk`` thetas (130 MB for 500 acrobot trials of 400 steps)
        instead of a fresh one per evaluation: each fresh one is new pages to fault in.
        """
        shape = (max(K, self.chunk), T, N, self.policy.n_params)
        buf = self._g_buf
        if buf is None or buf.shape[1:] != shape[1:] or buf.shape[0] < K:
            buf = self._g_buf = np.empty(shape)
        return buf[:K]

    def u_hat(self, theta: np.ndarray) -> np.ndarray:
        """U_hat(theta), shape (K,) or scalar for a single theta."""
        est = self.evaluate(theta)
        return est.u_hat[0] if np.ndim(theta) == 1 else est.u_hat

    # -- gradients -----------------------------------------------------------------------------
    def grad_u_hat(self, theta: np.ndarray) -> np.ndarray:
        """Analytic gradient of the baseline-free U_hat at one theta, shape (n,).

        Plain IS (eq. 3.1): ``(1/N) sum_i w_i g_i R_i``; weighted IS:
        ``sum_i w_i g_i (R_i - U_hat) / sum_i w_i``; per-decision forms sum the same
        over steps with prefix weights and scores.  The baseline term is left out:
        for a fixed b its expectation is zero at every theta, so it only adds noise
        to the gradient (docs/algorithm.md).  With one sampling policy and plain IS,
        at that policy this is exactly the REINFORCE estimate.
        """
        theta = np.asarray(theta, dtype=float)
        cfg = self.config
        self.evaluations += 1
        log_w_prefix = self._log_w_tm(theta[None])[0]  # (T, N)
        scores = self._scores(theta)  # (T, N, n)
        if cfg.estimate == "trajectory":
            w = _weights(log_w_prefix[-1], cfg.weighting)
            R = self._returns
            centred = R - np.mean(w * R) if cfg.weighting == "wis" else R
            return np.mean((w * centred)[:, None] * scores[-1], axis=0)
        w = _weights(log_w_prefix, cfg.weighting)  # (T, N)
        r = self._step_rewards_tm
        centred = r - np.mean(w * r, axis=1, keepdims=True) if cfg.weighting == "wis" else r
        return np.einsum("tn,tnk->k", w * centred, scores) / w.shape[1]

    def fd_grad_u_hat(
        self, theta: np.ndarray, step: float = 1e-4, scheme: str = "central", u_center: float | None = None,
        objective=None,
    ) -> tuple[np.ndarray, float]:
        """Finite-difference gradient of the full U_hat (with its baseline), or of ``objective(U_hat, ESS)``.

        The perturbed thetas go through one batched evaluation: 2n of them for
        ``scheme="central"``, n for ``"forward"`` (plus theta itself unless
        ``u_center`` is given).

        ``objective``, if given, maps an :class:`Estimate` of K thetas to the values
        (shape (K,)) differentiated (``u_center`` is then that value at theta).

        Returns
        -------
        grad : ndarray, shape (n,)
        u_hat : float
            U_hat(theta) (the objective at theta when ``objective`` is given).
        """
        theta = np.asarray(theta, dtype=float)
        n = theta.size
        h = step * np.maximum(1.0, np.abs(theta))
        plus = theta + np.diag(h)
        if scheme == "central":
            pts = np.concatenate([plus, theta - np.diag(h)] + ([] if u_center is not None else [theta[None]]))
            u = self._values(pts, objective)
            centre = u_center if u_center is not None else float(u[2 * n])
            return (u[:n] - u[n : 2 * n]) / (2.0 * h), centre
        if scheme != "forward":
            raise ValueError(f"scheme must be 'central' or 'forward', got {scheme!r}")
        pts = plus if u_center is not None else np.concatenate([plus, theta[None]])
        u = self._values(pts, objective)
        centre = u_center if u_center is not None else float(u[n])
        return (u[:n] - centre) / h, centre

    def _values(self, pts: np.ndarray, objective) -> np.ndarray:
        e = self.evaluate(pts)
        return e.u_hat if objective is None else objective(e)


#: the state-value fit's weights are tempered until their ESS reaches this many trials per coefficient
FIT_ESS_PER_COEFFICIENT = 10.0
#: the state baseline enters U_hat only where it removes at least this share of the variance of the
#: estimate at the policy run last (control_variate_coefficient; docs/algorithm.md)
CV_MIN_SHARE = 0.5


def state_value_coefficients(ds: int, degree: int = 2) -> int:
    """Coefficients of :func:`state_values`' polynomial in a ds-dimensional state: 1 + ds (+ ds (ds + 1) / 2)."""
    return 1 + ds + (ds * (ds + 1) // 2 if degree == 2 else 0)


def control_variate_coefficient(h: np.ndarray, c: np.ndarray, log_w_prefix: np.ndarray) -> tuple[float, float]:
    """The coefficient beta of a control variate c in the per-decision estimate of h, and the variance it removes.

    The per-decision weighted estimate of ``h - beta c`` at one policy has the delta-method
    error ``sum_i e_i(beta)^2 / N^2`` (:attr:`Estimate.se`), with

        e_i(beta) = a_i - beta b_i,   a_i = sum_t w~_it (h_it - mu_t),   b_i = sum_t w~_it (c_it - nu_t),

    w~ the policy's prefix weights normalised per step (mean 1), mu_t and nu_t the weighted
    step means.  The least-squares beta = sum a b / sum b^2 (the regression estimator of a
    control variate's coefficient), clipped to [0, 1]: 0 is the estimate of h, 1 that of the
    residuals h - c.  Since c_t = V_t - V_{t+1} telescopes, beta = 1 is the full state
    baseline and beta in between the same mix of the two estimates.

    Parameters
    ----------
    h, c : ndarray, shape (N, T)
        Per-step rewards and the control variate.
    log_w_prefix : ndarray, shape (N, T)
        log w_it of the policy's prefixes (any constant offset per step).

    Returns
    -------
    beta : float
    share : float
        1 - sum e(beta)^2 / sum e(0)^2, the share of the variance removed (0 where h has none).
    """
    w = normalized_weights(np.asarray(log_w_prefix, dtype=float).T, axis=-1)  # (T, N), mean 1 per step
    h_tm, c_tm = np.asarray(h, dtype=float).T, np.asarray(c, dtype=float).T
    a = np.sum(w * (h_tm - np.mean(w * h_tm, axis=1, keepdims=True)), axis=0)
    b = np.sum(w * (c_tm - np.mean(w * c_tm, axis=1, keepdims=True)), axis=0)
    aa, bb = float(a @ a), float(b @ b)
    beta = float(np.clip(a @ b / bb, 0.0, 1.0)) if bb > 0 else 0.0
    e = a - beta * b
    share = 1.0 - float(e @ e) / aa if aa > 0 else 0.0
    return beta, share


def tempered_weights(log_w: np.ndarray, target: float) -> np.ndarray:
    """w^beta (mean 1) for the largest beta in 1, 1/2, 1/4, ..., 2^-11 whose ESS reaches ``target``; else uniform.

    Parameters
    ----------
    log_w : ndarray, shape (N,)
    target : float
        ESS wanted (capped at N).

    Returns
    -------
    ndarray, shape (N,)
    """
    log_target = np.log(min(target, log_w.size))
    for k in range(12):
        if log_ess(log_w / 2**k) >= log_target:
            return normalized_weights(log_w / 2**k)
    return np.ones(log_w.size)


def state_values(states: np.ndarray, step_rewards: np.ndarray, mask: np.ndarray, weights: np.ndarray | None = None,
                 ridge: float = 1e-6, degree: int = 2) -> np.ndarray:
    """A state-value control variate V_t(s_it): the reward-to-go regressed on a polynomial in s_t.

    For each step t, weighted least squares over the trials alive at t (``mask``) of
    ``G_it = sum_{t' >= t} r_it'`` on ``[1, z, z_a z_b (a <= b)]`` (``degree`` 1: ``[1, z]``), z the state standardised
    over those trials (a ridge of ``ridge`` times the features' mean square), and each
    trial's value is its leave-one-out prediction (the fit's leverage h_ii, capped at
    0.9, removes the trial's own G_it).  V does not depend on theta, so for every theta

        E_Q[ P(tau_{1:t}; theta) / Q(tau_{1:t}) V_t(s_t) ]
          = E_Q[ P(tau_{1:t-1}; theta) / Q(tau_{1:t-1}) V_t(s_t) ]

    (s_t is drawn before u_t) and the per-decision estimate of the residuals
    r_t - V_t(s_t) + V_{t+1}(s_{t+1}) plus mean_i V_0(s_i0) estimates U(theta) with V's
    bias only through the fit's dependence on the other trials.  A V close to the
    return's dependence on the state removes that noise from every difference of U_hat
    between thetas (on LQR the initial state's: docs/algorithm.md).

    Where a trial has terminated, no action is taken and its reward-to-go is fixed: V is
    G itself, and the residuals there are 0.  Non-finite states (a diverged acrobot) take
    the weighted mean of G_t, and every value is clipped to the range of G_t over the
    trials alive at t (a quadratic fitted where the weights are extrapolates without
    bound elsewhere).  The intercept makes V equivariant: G + c (L - t) moves every V_t
    by the same c (L - t), and a scale scales it.

    Parameters
    ----------
    states : ndarray, shape (N, T, ds)
    step_rewards : ndarray, shape (N, T)
        Rewards summed into their action step r_it (the estimator's per-decision rewards).
    mask : ndarray of bool, shape (N, T)
        True where an action was taken.
    weights : ndarray, shape (N,), optional
        Non-negative regression weights (default uniform).
    ridge : float
    degree : int
        2: ``[1, z, z_a z_b]``; 1: ``[1, z]``.

    Returns
    -------
    ndarray, shape (N, T)
    """
    if degree not in (1, 2):
        raise ValueError(f"degree must be 1 or 2, got {degree!r}")
    N, T, ds = states.shape
    G = np.cumsum(step_rewards[:, ::-1], axis=1)[:, ::-1].T  # (T, N) reward-to-go, time-major
    w_all = np.ones(N) if weights is None else np.asarray(weights, dtype=float)
    S = states.transpose(1, 0, 2)  # (T, N, ds)
    finite = np.all(np.isfinite(S), axis=2)
    alive = mask.T
    ok = finite & alive & (w_all > 0)[None, :]  # the rows of each step's fit
    W = np.where(ok, w_all[None, :], 0.0)
    W /= np.maximum(W.sum(axis=1, keepdims=True), 1e-300)  # (T, N), each step's weights sum to 1
    n_ok, n_alive = ok.sum(axis=1), alive.sum(axis=1)
    gm = np.where(n_ok > 0, np.einsum("tn,tn->t", W, G),
                  np.where(alive, G, 0.0).sum(axis=1) / np.maximum(n_alive, 1))  # (T,) weighted mean
    # after termination no action is taken: the reward-to-go is the state's exact value
    out = np.where(alive, gm[:, None], G)
    S0 = np.where(finite[:, :, None], S, 0.0)
    mu = np.einsum("tn,tnd->td", W, S0)
    sd = np.sqrt(np.einsum("tn,tnd->td", W, (S0 - mu[:, None, :]) ** 2))
    Z = (S0 - mu[:, None, :]) / np.where(sd > 0, sd, 1.0)[:, None, :]
    a, b = np.triu_indices(ds)
    F = np.concatenate([Z, Z[:, :, a] * Z[:, :, b]], axis=2) if degree == 2 else Z  # (T, N, p)
    F = F - np.einsum("tn,tnp->tp", W, F)[:, None, :]  # centred: the intercept is the weighted mean of G
    WF_T = (F * W[:, :, None]).transpose(0, 2, 1)  # (T, p, N)
    A = WF_T @ F
    p = F.shape[2]
    A += (ridge * np.maximum(np.trace(A, axis1=1, axis2=2) / p, 1e-300))[:, None, None] * np.eye(p)
    rhs = WF_T @ (G - gm[:, None])[:, :, None]  # (T, p, 1)
    fit = (n_ok >= 2) & np.isfinite(A).all(axis=(1, 2)) & np.isfinite(rhs).all(axis=(1, 2))
    A[~fit], rhs[~fit], F[~fit] = np.eye(p), 0.0, 0.0  # no usable fit: the weighted mean alone
    X = np.linalg.solve(A, np.concatenate([rhs, F.transpose(0, 2, 1)], axis=2))  # (T, p, 1 + N)
    v = gm[:, None] + (F @ X[:, :, :1])[:, :, 0]
    # leave-one-out: a trial's own reward-to-go never enters its V_t (h_ii its leverage)
    lev = np.minimum(W * (1.0 + np.einsum("tnp,tpn->tn", F, X[:, :, 1:])), 0.9)
    v = np.where(ok, v - lev * (G - v) / (1.0 - lev), v)
    # a quadratic extrapolates without bound: keep V_t within the reward-to-go seen at step t
    lo = np.where(alive, G, np.inf).min(axis=1, keepdims=True)
    hi = np.where(alive, G, -np.inf).max(axis=1, keepdims=True)
    set_v = finite & alive & (n_ok >= 2)[:, None]
    out = np.where(set_v, np.clip(v, lo, hi), out)
    return out.T


def _prefix_sum(a: np.ndarray, axis: int, out: np.ndarray | None = None) -> np.ndarray:
    """``np.cumsum(a, axis, out=out)`` (``out=None``: in place) as a loop over slabs.

    numpy's cumsum along a leading axis of a large array is about 3x slower than
    adding whole slabs (hot: scores and log ratios of every evaluation).
    """
    out = a if out is None else out
    src = np.moveaxis(a, axis, 0)
    dst = np.moveaxis(out, axis, 0)
    if out is not a:
        np.copyto(dst[0], src[0])
    for t in range(1, src.shape[0]):
        np.add(dst[t - 1], src[t], out=dst[t])
    return out


def moderated_variances(var: np.ndarray, n: np.ndarray, prior_df: float) -> np.ndarray:
    """(d s_0^2 + (n_j - 1) s_j^2) / (d + n_j - 1) per group j (Smyth 2004's moderated variances).

    ``var`` (J,) holds the groups' within variances s_j^2 (ignored where n_j <= 1), ``n`` (J,) their
    sizes, ``prior_df`` d > 0 the prior's degrees of freedom; s_0^2 is the median of s_j^2 over the
    groups with n_j > 1, at least one of which there must be.  A group with n_j <= 1 gets s_0^2.
    """
    dof = np.maximum(np.asarray(n, float) - 1.0, 0.0)
    s0 = float(np.median(var[dof > 0]))
    return (prior_df * s0 + dof * np.where(dof > 0, var, 0.0)) / (prior_df + dof)


def _within_policy_squared_deviations(R: np.ndarray, policy_index: np.ndarray, prior_df: float = 0.0) -> np.ndarray:
    """d_i^2 = n_j / (n_j - 1) (R_i - R_bar_j)^2 for trial i of policy j; 0 for single-trial policies.

    Their mean over policy j's trials is its within variance s_j^2.  With ``prior_df`` d > 0 they are
    rescaled so that it is the moderated one, (d s_0^2 + (n_j - 1) s_j^2) / (d + n_j - 1), s_0^2 the median
    of s_j^2 over the policies with n_j > 1 (a policy whose s_j^2 is 0, a single trial included, gets the
    moderated value on each of its trials).  Shapes: R (N,), policy_index (N,); returns (N,).
    """
    J = int(policy_index.max()) + 1
    n = np.bincount(policy_index, minlength=J).astype(float)
    mean = np.bincount(policy_index, weights=R, minlength=J) / np.maximum(n, 1.0)
    correction = np.where(n > 1, n / np.maximum(n - 1.0, 1.0), 0.0)
    d2 = correction[policy_index] * (R - mean[policy_index]) ** 2
    if not prior_df > 0 or not np.any(n > 1):
        return d2
    var = np.bincount(policy_index, weights=d2, minlength=J) / np.maximum(n, 1.0)  # (J,) s_j^2
    moderated = moderated_variances(var, n, prior_df)
    scale = np.divide(moderated, var, out=np.zeros(J), where=var > 0)
    return np.where(var[policy_index] > 0, d2 * scale[policy_index], moderated[policy_index])


def _frozen(a: np.ndarray) -> np.ndarray:
    """A read-only C-contiguous copy of ``a`` that owns its data."""
    out = np.array(a, dtype=float, order="C", copy=True)
    out.setflags(write=False)
    return out


def _weights(log_w: np.ndarray, weighting: str) -> np.ndarray:
    """Weights along the last axis: mean-1 normalised (WIS) or raw ratios (IS).

    For plain IS the ratios are exponentiated directly (they are the estimator);
    ``np.exp`` of a large log ratio overflows to inf there, which is what plain IS
    with such a ratio means.  WIS never overflows.
    """
    if weighting == "wis":
        return normalized_weights(log_w, axis=-1)
    with np.errstate(over="ignore"):
        return np.exp(log_w)
