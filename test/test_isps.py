"""The product's learner ``isps`` and the ``bo`` comparator (issue 11), on tiny problems with known answers.

* the lower confidence bound's standard error against brute force and its invariances;
* the KL trust region: D(theta) is the Monte-Carlo KL of the policy class, and the radius
  shrinks after an over-optimistic prediction and grows after a kept one;
* the GP surrogate recovers a known function and its EI maximum lies near the optimum;
* isps improves LQR under a fixed seed, never ends below its start there, records
  its calibration and takes its trust-region state back on resume;
* bo is a deterministic function of the memory and improves LQR.
"""
import dataclasses

import numpy as np
import pytest

from isps_ros.estimators import EstimatorConfig, ReturnEstimator
from isps_ros.learners import make_config, make_learner
from isps_ros.learners import isps as isps_module
from isps_ros.learners.isps import PessimisticSearch, TrustRegionISPSLearner, incumbent_index
from isps_ros.runner import run_in_process
from isps_ros.session import calibration
from isps_ros.surrogate import PolicyGP, search_box
from isps_ros.testbeds import make
from isps_ros.testbeds.lqr import lqr_expected_return, lqr_theta
from isps_ros.testbeds.pool import initial_policy_pool
from isps_ros.trial import TrialMemory
from toy import POLICY, memory_from

TB = make("lqr")
THETA0 = lqr_theta(-0.1, 0.5)


def _memory(testbed, thetas, n, seed=0):
    tb = make(testbed)
    rng = np.random.default_rng(seed)
    mem = TrialMemory(testbed, tb.policy.n_params)
    for k, th in enumerate(thetas):
        ro = tb.rollout(np.asarray(th, float), n, rng)
        mem.extend(ro.to_trials(np.asarray(th, float), testbed, f"p{k}", [f"p{k}/{i}" for i in range(n)]))
    return mem


def _lqr_memory(thetas, n=10, seed=0):
    return _memory("lqr", thetas, n, seed)


# -- the standard error of the lower confidence bound -------------------------------------------


def test_standard_error_is_the_larger_of_the_delta_method_one_and_the_noise_floor():
    mem = memory_from([(0.0, 0.0), (1.0, -0.5)], 30, np.random.default_rng(1))
    est = ReturnEstimator(POLICY, mem, EstimatorConfig(estimate="trajectory", baseline_depth=0))
    theta = np.array([0.5, -0.2])
    e = est.evaluate(theta)
    log_w = est.log_weights(theta)
    w = np.exp(log_w - log_w.max())
    w = w / w.mean()
    R = mem.returns()
    N = R.size
    delta = np.sqrt(np.sum(w**2 * (R - np.mean(w * R)) ** 2)) / N
    idx = mem.arrays().policy_index
    d2 = np.zeros(N)
    for j in np.unique(idx):
        r = R[idx == j]
        d2[idx == j] = r.size / (r.size - 1) * (r - r.mean()) ** 2
    noise = np.sqrt(np.mean(w * d2) / (w.sum() ** 2 / np.sum(w**2)))
    assert e.se[0] == pytest.approx(max(delta, noise), rel=1e-10)


@pytest.mark.parametrize("df0", [0.0, 4.0, 9.0])
def test_noise_floor_with_moderated_within_variances_against_brute_force(df0):
    """se_noise_prior_df: the noise floor's s(theta)^2 is the weighted mean of each trial's policy's moderated
    within variance, (d s0^2 + (n_j - 1) s_j^2) / (d + n_j - 1) with s0^2 the median s_j^2, spread over the
    policy's trials in proportion to their squared deviations; a batch whose trials agree exactly gets the
    moderated value on every trial.  d = 0 is the plain floor."""
    src = memory_from([(0.0, 0.0), (1.0, -0.5), (0.5, 0.5)], 12, np.random.default_rng(2))
    idx = src.arrays().policy_index
    R = np.where(idx == 2, -1.0, src.returns())  # the third batch's trials agree: s_2^2 = 0
    mem = TrialMemory(testbed="bandit", n_params=2)  # one reward step: the return is the reward
    for t, r in zip(src.trials, R):
        mem.add(dataclasses.replace(t, rewards=np.array([r])))
    cfg = EstimatorConfig(estimate="trajectory", baseline_depth=0, se_noise_prior_df=df0)
    est = ReturnEstimator(POLICY, mem, cfg)
    var = np.array([np.var(R[idx == j], ddof=1) for j in range(3)])
    n = np.bincount(idx).astype(float)
    mod = (df0 * np.median(var) + (n - 1) * var) / (df0 + n - 1)
    d2 = np.zeros(R.size)
    for j in range(3):
        r = R[idx == j]
        dev = r.size / (r.size - 1) * (r - r.mean()) ** 2
        d2[idx == j] = dev * mod[j] / var[j] if var[j] > 0 else mod[j]
    theta = np.array([0.8, 0.1])
    log_w = est.log_weights(theta)
    w = np.exp(log_w - log_w.max())
    w = w / w.mean()
    noise = np.sqrt(np.mean(w * d2) / (w.sum() ** 2 / np.sum(w**2)))
    delta = np.sqrt(np.sum(w**2 * (R - np.mean(w * R)) ** 2)) / R.size
    assert est.evaluate(theta).se[0] == pytest.approx(max(delta, noise), rel=1e-10)
    if df0:
        assert mod[2] > 0 and noise > 0
    with pytest.raises(ValueError, match="se_noise_prior_df"):
        EstimatorConfig(se_noise_prior_df=-1.0)


def test_standard_error_covers_the_spread_of_the_estimate_over_seeds():
    # the spread of U_hat over independent memories is about the standard error it reports
    theta = np.array([0.5, -0.2])
    cfg = EstimatorConfig(estimate="trajectory", baseline_depth=0)
    us, ses = [], []
    for s in range(80):
        mem = memory_from([(0.0, 0.0), (1.0, -0.5)], 30, np.random.default_rng(s))
        e = ReturnEstimator(POLICY, mem, cfg).evaluate(theta)
        us.append(e.u_hat[0])
        ses.append(e.se[0])
    ratio = np.std(us) / np.mean(ses)
    assert 0.6 < ratio < 1.5, ratio


@pytest.mark.parametrize("se_form", ReturnEstimator.SE_FORMS)
def test_standard_error_moves_with_the_rewards_scale_not_their_shift(se_form):
    mem = _lqr_memory([THETA0, THETA0 + 0.3])
    shifted, scaled = TrialMemory("lqr", 2), TrialMemory("lqr", 2)
    for t in mem.trials:
        shifted.add(dataclasses.replace(t, rewards=np.asarray(t.rewards) + 5.0))
        scaled.add(dataclasses.replace(t, rewards=3.0 * np.asarray(t.rewards)))
    theta = THETA0 + 0.1
    se = [ReturnEstimator(TB.policy, m, se_form=se_form).evaluate(theta).se[0] for m in (mem, shifted, scaled)]
    assert se[1] == pytest.approx(se[0], rel=1e-9)
    assert se[2] == pytest.approx(3 * se[0], rel=1e-9)


def test_per_decision_standard_error_is_the_trajectory_one_at_the_only_policy():
    # every prefix weight is 1 there, so the per-decision ESS is N and e_i = R_i - U
    mem = _lqr_memory([THETA0], n=25)
    se = [ReturnEstimator(TB.policy, mem, se_form=f).evaluate(THETA0).se[0] for f in ReturnEstimator.SE_FORMS]
    assert se[0] > 0
    assert se[1] == pytest.approx(se[0], rel=1e-9)


def test_per_decision_standard_error_against_brute_force():
    mem = _lqr_memory([THETA0, THETA0 + np.array([0.4, -0.3]), THETA0 + np.array([-0.2, 0.5])], n=8, seed=3)
    est = ReturnEstimator(TB.policy, mem, se_form="per_decision")
    theta = THETA0 + np.array([0.1, 0.2])
    lw = est.log_weights(theta, prefix=True)  # (N, T)
    W = np.exp(lw - lw.max(axis=0))
    W = W / W.mean(axis=0)  # mean-1 per step
    H = est._step_rewards  # (N, T)
    N, T = H.shape
    mu = (W * H).mean(axis=0)
    delta = np.sqrt(sum(np.sum(W[i] * (H[i] - mu)) ** 2 for i in range(N))) / N
    idx = mem.arrays().policy_index
    D, d2 = np.zeros((N, T)), np.zeros(N)
    R = mem.returns()
    for j in np.unique(idx):
        m = idx == j
        c = m.sum() / (m.sum() - 1)
        D[m] = np.sqrt(c) * (H[m] - H[m].mean(axis=0))
        d2[m] = c * (R[m] - R[m].mean()) ** 2
    C = D.T @ D  # the pooled covariance up to a factor, which cancels in ESS_pd
    ess_pd = N**2 * np.sum(C) / sum(W[i] @ C @ W[i] for i in range(N))
    noise = np.sqrt(np.mean(W[:, -1] * d2) / ess_pd)
    assert est.evaluate(theta).se[0] == pytest.approx(max(delta, noise), rel=1e-6)
    assert ess_pd > float(est.ess(theta))  # the horizon-aware ESS: prefixes are closer to the mixture


def test_per_decision_standard_error_is_tighter_than_the_trajectory_one_and_still_covers_the_spread():
    # LQR: a target narrower than the two policies in memory (the move that shrinks sigma);
    # over independent memories the per-decision estimate's spread stays below the reported
    # per-decision s.e., which stays below the trajectory one
    a, b, target = lqr_theta(-0.4, 0.3), lqr_theta(-0.5, 0.25), lqr_theta(-0.45, 0.2)
    cfg = EstimatorConfig(baseline_depth=0)
    us, se_pd, se_traj = [], [], []
    for s in range(60):
        est = ReturnEstimator(TB.policy, _lqr_memory([a, b], n=30, seed=s), cfg, se_form="per_decision")
        e = est.evaluate(target)
        us.append(e.u_hat[0])
        se_pd.append(e.se[0])
        est.se_form = "trajectory"
        se_traj.append(est.evaluate(target).se[0])
    assert np.std(us) < np.mean(se_pd) < 0.9 * np.mean(se_traj)


def test_per_decision_standard_error_survives_a_failing_divide_and_conquer_svd(monkeypatch):
    # LAPACK's gesdd does not converge on some finite matrices (the step rewards of 210 InvertedPendulum-v5
    # trials, bench/gym_learning.py); the noise basis then comes from gesvd, with the same standard error
    mem = _lqr_memory([THETA0, lqr_theta(-0.3, 0.4)], n=10, seed=3)
    theta = lqr_theta(-0.2, 0.45)
    want = ReturnEstimator(TB.policy, mem, se_form="per_decision").evaluate(theta).se[0]

    def gesdd_fails(*args, **kwargs):
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(np.linalg, "svd", gesdd_fails)
    got = ReturnEstimator(TB.policy, mem, se_form="per_decision").evaluate(theta).se[0]
    assert np.isfinite(got) and got == pytest.approx(want, rel=1e-9)


def test_se_form_is_validated():
    with pytest.raises(ValueError, match="se_form"):
        ReturnEstimator(TB.policy, _lqr_memory([THETA0], n=2), se_form="bootstrap")
    with pytest.raises(ValueError, match="se_form"):
        make_config("isps", se_form="bootstrap")
    with pytest.raises(ValueError, match="needs estimate 'per_decision'"):
        make_config("isps", se_form="per_decision", estimate="trajectory")
    assert make_config("isps", se_form="per_decision").se_form == "per_decision"
    with pytest.raises(ValueError, match="se_form_improved"):
        make_config("isps", se_form_improved="bootstrap")
    with pytest.raises(ValueError, match="state_baseline needs estimate 'per_decision'"):
        make_config("isps", estimate="trajectory")  # isps's default state_baseline is True
    with pytest.raises(ValueError, match="se_form_improved 'per_decision' needs estimate 'per_decision'"):
        make_config("isps", estimate="trajectory", state_baseline=False)  # the default se_form_improved is per_decision
    assert make_config("isps", estimate="trajectory", se_form_improved="trajectory",
                       state_baseline=False).estimate == "trajectory"


# -- the trust region ----------------------------------------------------------------------------


START = np.array([0.2, np.log(0.5)])  # the bandit policy N(0.2, 0.5^2)


def _bandit_search(n, seed, T=3, **overrides):
    """A PessimisticSearch over n T-step trials of START, centred there."""
    mem = memory_from([START], n, np.random.default_rng(seed), T=T)
    search = PessimisticSearch(POLICY, make_config("isps", **overrides))
    est = search.estimator(mem)
    search.centre_at(est, START)
    return search, est


def test_divergence_is_the_monte_carlo_kl_of_the_gaussian_policy():
    # bandit policy N(k, sigma^2), T steps: KL(P_start || P_theta) = T * KL of one step
    T = 3
    search, est = _bandit_search(4000, 0, T)
    theta = np.array([0.5, np.log(0.7)])
    s0, s1 = 0.5, 0.7
    kl = T * (np.log(s1 / s0) + (s0**2 + (0.2 - 0.5) ** 2) / (2 * s1**2) - 0.5)
    assert search.divergence(est, theta)[0] == pytest.approx(kl, rel=0.05)


def test_fisher_is_the_gaussian_policy_fisher_times_the_horizon():
    # N(k, sigma^2) with theta = (k, log sigma): per-step Fisher diag(1 / sigma^2, 2); T steps: T times that
    # (Monte-Carlo s.d. with 20,000 trials: 1.5% on the diagonal, 0.08 off it)
    T, n = 3, 20000
    search, est = _bandit_search(n, 0, T)
    F = est.fisher_information(START, np.arange(n))
    np.testing.assert_allclose(np.diag(F), T * np.array([1 / 0.5**2, 2.0]), rtol=0.05)
    assert abs(F[0, 1]) < 0.3


@pytest.mark.parametrize("radius", [0.01, 0.05])
def test_natural_first_step_lands_on_the_kl_boundary(radius):
    # the first trial step F^-1 g scaled to the quadratic KL radius: its Monte-Carlo KL is about the radius
    search, est = _bandit_search(4000, 1)
    search.radius = radius
    g = np.array([1.0, -3.0])
    d = search.precondition(g)
    assert d is not g
    a = search.first_step(g, d, float(g @ d))
    assert search.divergence(est, START + a * d)[0] == pytest.approx(radius, rel=0.15)
    # steepest ascent (tr_metric "gradient") keeps the parameter-unit first step of ours
    plain = PessimisticSearch(POLICY, make_config("isps", tr_metric="gradient"))
    assert plain.precondition(g) is g
    assert plain.first_step(g, g, float(g @ g)) == pytest.approx(1.0 / np.linalg.norm(g))


def test_improved_compares_the_best_policy_with_the_first_by_standard_errors():
    learner = TrustRegionISPSLearner(TB.policy, make_config("isps"), np.random.default_rng(0))
    start, better = THETA0, lqr_theta(-0.5, 0.3)
    assert lqr_expected_return(better) > lqr_expected_return(start) + 1
    assert learner.improved(_lqr_memory([start, better]))
    assert not learner.improved(_lqr_memory([start, start + 1e-9]))
    assert not learner.improved(_lqr_memory([better, start]))  # the first policy is the best


def test_with_improve_pooled_start_a_re_run_of_the_first_policy_is_not_an_improvement_on_it():
    default = TrustRegionISPSLearner(TB.policy, make_config("isps"), np.random.default_rng(0))
    start, other = np.array(THETA0, float), np.array(lqr_theta(-0.5, 0.3), float)
    default.policy_means = lambda m: (np.array([start, start]), np.array([-12.0, -2.0]), np.full(2, 0.5))
    assert default.improved(TrialMemory("lqr", 2))  # off (the default): a lucky re-run counts
    assert not make_config("isps").improve_pooled_start
    learner = TrustRegionISPSLearner(TB.policy, make_config("isps", improve_pooled_start=True),
                                     np.random.default_rng(0))
    empty = TrialMemory("lqr", 2)
    learner.policy_means = lambda m: (np.array([start, other]), np.array([-12.0, -2.0]), np.full(2, 0.5))
    assert learner.improved(empty)  # 10 above the first at s.e. 0.5 each side, 5% of the way to 0: improved
    learner.policy_means = lambda m: (np.array([start, start]), np.array([-12.0, -2.0]), np.full(2, 0.5))
    assert not learner.improved(empty)  # the same numbers from a re-run of the first policy: not
    # a later policy is judged against every trial at the first policy's theta (pooled: -7 +- 0.35)
    learner.policy_means = lambda m: (np.array([start, start, other]), np.array([-12.0, -2.0, -9.0]), np.full(3, 0.5))
    learner.theta_means = lambda m: (np.array([start, other]), np.array([-7.0, -9.0]), np.array([0.35, 0.5]))
    assert not learner.improved(empty)
    learner.theta_means = lambda m: (np.array([start, other]), np.array([-10.5, -9.0]), np.array([0.35, 0.5]))
    assert learner.improved(empty)  # 1.5 above the pooled -10.5 (2 hypot(0.5, 0.35) = 1.22), 14% of the way


@pytest.mark.parametrize("testbed, means, fraction, improved", [
    ("cartpole", [-380.0, -376.0], 0.0, True),    # 4 above the first at 1.4 s.e. each side: significant
    ("cartpole", [-380.0, -376.0], 0.05, False),  # ... but 1% of the way from -380 to the bound 0
    ("cartpole", [-380.0, -361.0], 0.05, True),   # 5% of the way: 19
    ("cartpole", [-380.0, -361.1], 0.05, False),
    (None, [-380.0, -376.0], 0.05, True),         # no known bound (a robot's memory): significance alone
    ("cartpole", [-380.0, -378.0], 0.0, False),   # 2 at s.e. 1.4 each side: not significant
])
def test_improved_needs_a_fraction_of_the_gap_to_the_return_bound(monkeypatch, testbed, means, fraction, improved):
    learner = TrustRegionISPSLearner(make("cartpole").policy, make_config("isps", improve_fraction=fraction),
                                     np.random.default_rng(0))
    monkeypatch.setattr(learner, "policy_means", lambda m: (np.arange(2.0)[:, None], np.array(means), np.ones(2)))
    assert learner.improved(TrialMemory(testbed, 5)) == improved


@pytest.mark.parametrize("J, gain, improved", [
    (2, 2.9, True),     # one later policy: no pick, z = tr_z = 2 (threshold 2 sqrt 2 = 2.83)
    (11, 3.9, False),   # the best of 10: z = 2.84, threshold 4.01
    (11, 4.1, True),
    (50, 4.6, False),   # the best of 49: z = 3.31, threshold 4.68
    (50, 4.8, True),
])
def test_improve_multiplicity_is_bonferronis_z_for_the_best_of_the_later_policies(monkeypatch, J, gain, improved):
    learner = TrustRegionISPSLearner(make("cartpole").policy,
                                     make_config("isps", improve_fraction=0.0, improve_multiplicity=True),
                                     np.random.default_rng(0))
    means = np.full(J, -380.0)
    means[-1] += gain
    thetas = np.arange(float(J))[:, None]  # J distinct policies
    monkeypatch.setattr(learner, "policy_means", lambda m: (thetas, means, np.ones(J)))
    assert learner.improved(TrialMemory("cartpole", 5)) == improved
    plain = TrustRegionISPSLearner(make("cartpole").policy, make_config("isps", improve_fraction=0.0),
                                   np.random.default_rng(0))
    monkeypatch.setattr(plain, "policy_means", lambda m: (thetas, means, np.ones(J)))
    assert plain.improved(TrialMemory("cartpole", 5))  # 2 sqrt 2 = 2.83 below every gain


def test_gp_safe_fraction_and_explore_ei_are_validated():
    for name in ("gp_safe_fraction", "explore_ei"):
        for bad in (-0.1, float("nan"), float("inf")):
            with pytest.raises(ValueError, match=name):
                make_config("isps", **{name: bad})
    with pytest.raises(ValueError, match="gp_safe_reference"):
        make_config("isps", gp_safe_reference="upper_bound")


def test_improve_fraction_is_validated():
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="improve_fraction"):
            make_config("isps", improve_fraction=bad)


@pytest.mark.parametrize("improved", [False, True])
def test_the_standard_error_is_the_per_decision_one_once_the_run_has_improved(improved):
    # before: the trajectory standard error (a failing start's stalled steps explore); after: the tighter
    # per-decision one (the local step keeps refining); both the objective's and the exploration test's
    start, better = THETA0, lqr_theta(-0.5, 0.3)
    mem = _lqr_memory([start, better] if improved else [start, lqr_theta(-0.1, 0.9)])  # (a worse second policy)
    learner = TrustRegionISPSLearner(TB.policy, make_config("isps"), np.random.default_rng(0))
    assert learner.improved(mem) == improved
    p = learner.propose(mem)
    form = "per_decision" if improved else "trajectory"
    assert p.diagnostics["se_per_decision"] == float(improved)
    start_theta = learner.last_result.path[0]
    cfg = make_config("isps").estimator_config()
    se = {f: ReturnEstimator(TB.policy, mem, cfg, se_form=f).evaluate(start_theta, baseline=False).se[0]
          for f in ReturnEstimator.SE_FORMS}
    assert abs(se["per_decision"] - se["trajectory"]) > 0.03 * se["trajectory"]  # the test can tell them apart
    assert p.diagnostics["start_se"] == pytest.approx(se[form], rel=1e-12)
    # the final policy is searched with the same standard error, also by a learner that never proposed
    fresh = TrustRegionISPSLearner(TB.policy, make_config("isps"), np.random.default_rng(0))
    assert fresh.recommend(mem).diagnostics["lcb"] == pytest.approx(learner.last_result.objective, rel=1e-12)


@pytest.mark.parametrize("gate, improved, ei, global_step", [
    ("improved", False, 1e-30, 1.0),  # not yet improved: every stalled local step becomes a GP step ...
    ("improved", False, 0.0, 0.0),    # ... unless the GP expects nothing at all (EI 0 in floating point)
    ("improved", True, 0.0, 0.0),   # improved, negligible EI: the local step
    ("improved", True, 1e3, 1.0),   # improved, large EI: the GP step
    ("always", False, 0.0, 0.0),
])
def test_global_step_gate(monkeypatch, gate, improved, ei, global_step):
    mem = _lqr_memory([THETA0])
    cfg = make_config("isps", explore_ei=0.01, explore_gate=gate, explore_below=1e9,  # the local step always stalls
                      gp_refine=False)  # (on, an improved LQR run only refines: the test below)
    learner = TrustRegionISPSLearner(TB.policy, cfg, np.random.default_rng(0))
    monkeypatch.setattr(learner, "_global_step", lambda m: (np.array(THETA0, float) + 0.1, -1.0, ei, None))
    monkeypatch.setattr(learner, "improved", lambda m: improved)
    p = learner.propose(mem)
    assert p.diagnostics["global_step"] == global_step
    assert p.diagnostics["improved"] == float(improved)


@pytest.mark.parametrize("refine, improved, escape_allowed, radius, global_step", [
    (True, True, False, 1.0, 0.0),   # improved with a good best (or no bound known): only the local step
    (True, True, False, 4.0, 0.0),   # ... also with a trust region grown beyond its initial radius
    (True, True, False, 0.5, 1.0),   # a trust region shrunk below it (local predictions failed): the GP step
    (True, True, True, 1.0, 1.0),    # improved, but the best still low in the return's range: the GP step
    (True, False, False, 1.0, 1.0),  # not yet improved: the GP step
    (False, True, False, 1.0, 1.0),  # off: the gate alone decides
])
def test_gp_refine_takes_only_local_steps_once_improved_with_a_good_best(monkeypatch, refine, improved,
                                                                        escape_allowed, radius, global_step):
    mem = _lqr_memory([THETA0])
    cfg = make_config("isps", explore_ei=0.01, explore_below=1e9, gp_escape=False, gp_refine=refine)
    learner = TrustRegionISPSLearner(TB.policy, cfg, np.random.default_rng(0))
    learner.radius = radius * cfg.tr_radius
    calls = []
    monkeypatch.setattr(learner, "_global_step", lambda m: calls.append(m) or (np.array(THETA0, float) + 0.1, -1.0,
                                                                              1e3, None))
    monkeypatch.setattr(learner, "improved", lambda m: improved)
    monkeypatch.setattr(learner, "escape_allowed", lambda m: escape_allowed)
    p = learner.propose(mem)
    assert p.diagnostics["global_step"] == global_step
    assert p.diagnostics["gp_refine"] == float(refine and improved and not escape_allowed and radius >= 1.0)
    assert len(calls) == int(global_step)  # a refining run does not even fit the GP
    if not global_step:
        np.testing.assert_array_equal(p.theta, learner.last_result.theta)


def test_gp_refine_follows_the_real_improved_and_escape_rules():
    """On LQR (no step-reward bound, so never an escape) a run refines once it has improved, while its trust
    region is at least as large as it started."""
    mem = _lqr_memory([THETA0])
    learner = TrustRegionISPSLearner(TB.policy, make_config("isps"), np.random.default_rng(0))
    assert learner.escape_allowed(mem) is False
    assert learner.refining(mem, improved=True) is True
    assert learner.refining(mem, improved=False) is False
    learner.radius = 0.5 * learner.config.tr_radius  # the trust region shrank: the GP step stays available
    assert learner.refining(mem, improved=True) is False


@pytest.mark.parametrize("gp_plugin, plugin", [(False, False), (False, True), (True, False)])
@pytest.mark.parametrize("escape, box_ei, global_step", [
    (True, 1e3, 1.0),    # the region's EI fails the gate, the whole box's passes it: the box's step
    (True, 1e-30, 0.0),  # neither passes: the local step
    (False, 1e3, 0.0),   # off: the region alone decides
])
def test_gp_escape_searches_the_whole_box_where_the_gate_refuses_the_region(monkeypatch, escape, box_ei, global_step,
                                                                             gp_plugin, plugin):
    mem = _lqr_memory([THETA0])
    cfg = make_config("isps", explore_ei=0.01, explore_below=1e9, gp_escape=escape, gp_escape_below=1.0,  # any best
                      gp_plugin=gp_plugin, gp_escape_plugin=plugin)
    learner = TrustRegionISPSLearner(TB.policy, cfg, np.random.default_rng(0))
    region_theta, box_theta = np.array(THETA0, float) + 0.1, np.array(THETA0, float) - 3.0
    calls = []

    def fake_global_step(m, region=None, plugin=None):
        calls.append((region, plugin))
        return (region_theta, -1.0, 0.0, None) if region is None else (box_theta, -2.0, box_ei, None)

    monkeypatch.setattr(learner, "_global_step", fake_global_step)
    monkeypatch.setattr(learner, "improved", lambda m: True)
    p = learner.propose(mem)
    # the region's step uses the configured EI (gp_plugin), the escape plug-in EI with either field
    assert calls == ([(None, None), (cfg.gp_region_max, gp_plugin or plugin)] if escape else [(None, None)])
    assert p.diagnostics["global_step"] == global_step
    assert p.diagnostics["gp_escape"] == global_step
    if global_step:
        np.testing.assert_array_equal(p.theta, box_theta)


@pytest.mark.parametrize("compare, region, region_ei, box_ei, searched, took_box", [
    ("never", 0.025, 5.0, 50.0, False, False),     # the gate passes the region: the box is not searched
    ("smallest", 0.1, 5.0, 50.0, False, False),    # the region is not at its smallest side
    ("smallest", 0.025, 5.0, 50.0, True, True),    # at its smallest side, the box expects more: the box's step
    ("smallest", 0.025, 5.0, 4.0, True, False),    # ... the box expects less: the region's step
    ("always", 0.1, 5.0, 50.0, True, True),
    ("always", 0.1, 1e-30, 1e-30, True, False),    # both fail the gate: the local step
])
def test_gp_escape_compare_takes_the_box_step_where_it_expects_more(monkeypatch, compare, region, region_ei, box_ei,
                                                                    searched, took_box):
    mem = _lqr_memory([THETA0])
    cfg = make_config("isps", explore_ei=0.01, explore_below=1e9, gp_escape=True, gp_escape_below=1.0,
                      gp_escape_compare=compare)
    learner = TrustRegionISPSLearner(TB.policy, cfg, np.random.default_rng(0))
    learner.region = region
    region_theta, box_theta = np.array(THETA0, float) + 0.1, np.array(THETA0, float) - 3.0
    calls = []

    def fake_global_step(m, region=None, plugin=None):
        calls.append(region)
        return (region_theta, -1.0, region_ei, None) if region is None else (box_theta, -2.0, box_ei, None)

    monkeypatch.setattr(learner, "_global_step", fake_global_step)
    monkeypatch.setattr(learner, "improved", lambda m: True)
    p = learner.propose(mem)
    assert calls == ([None, cfg.gp_region_max] if searched else [None])
    assert p.diagnostics["gp_escape"] == float(took_box)
    gate = region_ei >= cfg.explore_ei * p.diagnostics["start_se"]
    assert p.diagnostics["global_step"] == float(took_box or gate)
    if took_box or gate:
        np.testing.assert_array_equal(p.theta, box_theta if took_box else region_theta)
    else:  # the local step: neither GP step's theta
        assert not np.array_equal(p.theta, box_theta) and not np.array_equal(p.theta, region_theta)
    assert p.diagnostics["gp_ei"] == (box_ei if took_box else region_ei)


def test_gp_escape_compare_is_validated():
    with pytest.raises(ValueError, match="gp_escape_compare"):
        make_config("isps", gp_escape_compare="sometimes")


@pytest.mark.parametrize("upper", [0.0, 50.0])
@pytest.mark.parametrize("offset, allowed", [(+0.002, True), (-0.002, False)])
def test_gp_escape_below_escapes_only_while_the_best_mean_is_low_in_the_return_range(monkeypatch, upper, offset,
                                                                                      allowed):
    pool = initial_policy_pool("cartpole")
    mem = _memory("cartpole", [pool[0], pool[6], pool[3]], 10, seed=3)
    means = [mem.returns()[mem.arrays().policy_index == j].mean() for j in range(3)]
    best = max(means)
    assert best - max(means[0], means[-1]) > 5  # the best is neither the first nor the last policy
    monkeypatch.setattr(isps_module, "return_upper_bound", lambda name: upper)  # cartpole's is 0: also test U_max
    worst = -2.0 * 200  # cartpole: -2 a step at worst over 200 steps
    f = (best - worst) / (upper - worst) + offset  # the best mean sits 1 return unit below / above the threshold
    learner = TrustRegionISPSLearner(make("cartpole").policy, make_config("isps", gp_escape=True, gp_escape_below=f),
                                     np.random.default_rng(0))
    assert learner.worst_return(mem) == worst
    assert learner.escape_allowed(mem) is allowed


def test_gp_escape_below_never_escapes_where_no_bound_is_known(monkeypatch):
    mem = _lqr_memory([THETA0])
    for f, allowed in ((1.0, True), (0.999, False)):  # LQR declares no step reward bound
        cfg = make_config("isps", explore_ei=0.01, explore_below=1e9, gp_escape=True, gp_escape_below=f,
                          gp_refine=False)  # (on, the run refines where the escape is refused)
        learner = TrustRegionISPSLearner(TB.policy, cfg, np.random.default_rng(0))
        box_theta = np.array(THETA0, float) - 3.0
        monkeypatch.setattr(learner, "_global_step", lambda m, region=None, plugin=None: (
            (np.array(THETA0, float) + 0.1, -1.0, 0.0, None) if region is None else (box_theta, -2.0, 1e3, None)))
        monkeypatch.setattr(learner, "improved", lambda m: True)
        assert learner.escape_allowed(mem) is allowed
        assert learner.propose(mem).diagnostics["gp_escape"] == float(allowed)
    for bad in (1.5, -0.1, float("nan")):
        with pytest.raises(ValueError, match="gp_escape_below"):
            make_config("isps", gp_escape_below=bad)


@pytest.mark.parametrize("gp_plugin, plugin, expect", [(False, None, False), (True, None, True), (False, True, True),
                                                     (True, False, False)])
def test_global_step_fits_plugin_ei_as_asked(monkeypatch, gp_plugin, plugin, expect):
    # with plugin None the fit follows gp_plugin; a given plugin (the escape's) replaces it
    mem = _lqr_memory([THETA0, lqr_theta(-0.5, 0.3), lqr_theta(-0.3, 0.4)])
    learner = TrustRegionISPSLearner(TB.policy, make_config("isps", gp_plugin=gp_plugin), np.random.default_rng(0))
    seen, real_fit = [], PolicyGP.fit

    def spy(gp, *a, plugin=False, **kw):
        seen.append(plugin)
        return real_fit(gp, *a, plugin=plugin, **kw)

    monkeypatch.setattr(PolicyGP, "fit", spy)
    theta, predicted, ei, _ = learner._global_step(mem, region=1.0, plugin=plugin)
    assert seen == [expect]
    gp = real_fit(PolicyGP(*search_box(2.0, "lqr", THETA0)), *learner.policy_means(mem)[:3],
                  np.random.default_rng([learner.seed, 3]), plugin=expect)
    assert ei == pytest.approx(gp.sd * gp.expected_improvement(theta[None])[0], rel=1e-9)


@pytest.mark.parametrize("df0", [0.0, 9.0, 30.0])
def test_policy_means_moderate_each_batch_variance_towards_the_median(df0):
    pool = initial_policy_pool("cartpole")
    tb, rng = make("cartpole"), np.random.default_rng(3)
    mem = TrialMemory("cartpole", tb.policy.n_params)
    for k, (j, n) in enumerate([(0, 10), (6, 10), (3, 10), (6, 10), (8, 1)]):  # the last policy has one trial
        th = np.asarray(pool[j], float)
        mem.extend(tb.rollout(th, n, rng).to_trials(th, "cartpole", f"p{k}", [f"p{k}/{i}" for i in range(n)]))
    learner = TrustRegionISPSLearner(make("cartpole").policy, make_config("isps", batch_noise_prior_df=df0),
                                     np.random.default_rng(0))
    thetas, means, sems = learner.policy_means(mem)
    R, idx = mem.returns(), mem.arrays().policy_index
    groups = [R[idx == j] for j in range(5)]
    s2 = np.array([np.var(g, ddof=1) for g in groups[:4]])
    assert np.ptp(s2) > 0.5 * np.median(s2)  # the batches' variances differ: the test can see the shrinkage
    np.testing.assert_allclose(means, [g.mean() for g in groups], rtol=1e-12)
    if df0 == 0:  # each batch's own variance; the single trial gets the pooled one
        np.testing.assert_allclose(sems[:4], np.sqrt(s2 / 10), rtol=1e-12)
        np.testing.assert_allclose(sems[4], np.sqrt(np.mean(s2)), rtol=1e-12)
        return
    s0 = np.median(s2)
    np.testing.assert_allclose(sems[:4], np.sqrt((df0 * s0 + 9 * s2) / (df0 + 9) / 10), rtol=1e-12)
    np.testing.assert_allclose(sems[4], np.sqrt(s0), rtol=1e-12)
    with pytest.raises(ValueError, match="batch_noise_prior_df"):
        make_config("isps", batch_noise_prior_df=-1.0)


def test_plugin_ei_is_over_the_best_posterior_mean_not_the_best_noisy_mean():
    # ten policies on a flat return of -100, one of them measured at -60 +- 20: a lucky batch
    rng = np.random.default_rng(3)
    X = rng.uniform(-1.0, 1.0, size=(10, 2))
    means, sems = np.full(10, -100.0) + rng.normal(0.0, 1.0, 10), np.full(10, 1.0)
    means[4], sems[4] = -60.0, 20.0
    low, high = np.full(2, -1.0), np.full(2, 1.0)
    plain = PolicyGP(low, high).fit(X, means, sems, np.random.default_rng(0))
    plugin = PolicyGP(low, high).fit(X, means, sems, np.random.default_rng(0), plugin=True)
    assert plain.mu + plain.sd * plain.best == pytest.approx(-60.0)
    assert plugin.mu + plugin.sd * plugin.best == pytest.approx(np.max(plugin.predict(X)[0]), rel=1e-9)
    assert plugin.mu + plugin.sd * plugin.best < -70.0  # the GP discounts the noisy batch
    x = np.zeros((1, 2))
    assert plugin.expected_improvement(x)[0] > plain.expected_improvement(x)[0]


@pytest.mark.parametrize("extra, improved, counted, stops", [
    ({}, True, True, True),                                # the default (session 29): counted once improved
    ({}, False, False, False),                             # ... and not before
    ({"explore_harm": 0}, True, True, False),              # sessions 8-28: counted, never stops
    ({"explore_harm_improved": False}, False, True, True),  # up to session 8: counted from the start
])
def test_global_steps_stop_after_two_that_made_the_policy_worse_than_its_start(monkeypatch, extra, improved,
                                                                                counted, stops):
    start, unstable = THETA0, lqr_theta(-1.9, 0.5)  # |A + L| > 1: far worse than the start
    assert lqr_expected_return(unstable) < lqr_expected_return(start) - 10
    # the local step always stalls; no safe set, which would refuse the GP step next to unstable gains; no gate
    # or refinement, which would refuse it once improved
    cfg = make_config("isps", explore_below=1e9, gp_safe_fraction=0.0, explore_ei=0.0, gp_refine=False, **extra)
    learner = TrustRegionISPSLearner(TB.policy, cfg, np.random.default_rng(0))
    monkeypatch.setattr(learner, "improved", lambda m: improved)
    mem = _lqr_memory([start])
    for k in range(2):
        learner._last_global = (np.array(unstable, float), float(np.mean(mem.returns())), 0.0)
        mem = _lqr_memory([start] + [unstable] * (k + 1))
        p = learner.propose(mem)
        assert learner.harm == (k + 1 if counted else 0)
        assert p.diagnostics["gp_harm"] == learner.harm
        assert p.diagnostics["global_step"] == (0.0 if k == 1 and stops else 1.0)
    fresh = make_learner("isps", TB.policy, np.random.default_rng(0))
    fresh.restore({"gp_harm": 2.0, "gp_region": 0.1})
    assert fresh.harm == 2


@pytest.mark.parametrize("deficit, fraction, only_improved, improved, harmful", [
    (30.0, 0.0, False, False, True),    # 30 below a start of -200 +- 2: significant, so harmful (the default rule)
    (2.5, 0.0, False, False, False),    # within 2 s.e. of the difference (2.83): never harmful
    (15.0, 0.1, False, False, False),   # significant, but less than 10% of the start's distance 200 to the bound 0
    (25.0, 0.1, False, False, True),    # significant and more than 10% of it
    (25.0, 0.1, True, False, False),    # explore_harm_improved: not counted before the run has improved
    (25.0, 0.1, True, True, True),      # ... and counted after
])
def test_a_global_step_is_harmful_by_significance_and_optionally_by_size_and_once_improved(
        deficit, fraction, only_improved, improved, harmful):
    cfg = make_config("isps", explore_harm_fraction=fraction, explore_harm_improved=only_improved)
    learner = TrustRegionISPSLearner(make("cartpole").policy, cfg, np.random.default_rng(0))
    mem = TrialMemory(testbed="cartpole")  # return_upper_bound("cartpole") is 0
    assert learner.harmful(mem, -200.0 - deficit, 1.0, -200.0, 1.0, improved) is harmful
    robot = TrialMemory(testbed=None)  # a robot's memory, no bound known: the fraction is not judged
    want = bool(deficit > 2.0 * np.sqrt(2.0) and (improved or not only_improved))
    assert learner.harmful(robot, -200.0 - deficit, 1.0, -200.0, 1.0, improved) is want
    with pytest.raises(ValueError, match="explore_harm_fraction"):
        make_config("isps", explore_harm_fraction=1.0)


@pytest.mark.parametrize("improved, beat_by_se, region", [
    (True, 3.0, 0.2),    # improved, beat the best by 3 s.e.: a success, the region doubles
    (True, 1.0, 0.1),    # improved, beat it within the noise: neither success nor failure
    (False, 1.0, 0.2),   # not yet improved: any beat is a success (exploration stays broad)
    (True, -1.0, 0.1),   # did not beat it: a first failure (two halve the region)
])
def test_global_region_grows_only_after_a_significant_beat_once_improved(monkeypatch, improved, beat_by_se, region):
    theta = lqr_theta(-0.5, 0.3)
    mem = _lqr_memory([THETA0, theta])
    learner = TrustRegionISPSLearner(TB.policy, make_config("isps", gp_region=0.1, gp_grow_z=2.0),
                                     np.random.default_rng(0))
    monkeypatch.setattr(learner, "improved", lambda m: improved)
    _, means, sems = learner.policy_means(mem)
    best_se = 0.01
    best = float(means[1] - beat_by_se * np.hypot(sems[1], best_se))
    learner._last_global = (np.array(theta, float), best, best_se)
    learner._calibrate_region(mem)
    assert learner.region == pytest.approx(region)
    assert learner._failures == (1 if beat_by_se < 0 else 0)
    assert learner._last_global is None


def test_an_exhausted_region_re_runs_its_incumbent_once(monkeypatch):
    start, theta = THETA0, lqr_theta(-0.5, 0.3)
    cfg = make_config("isps", explore_below=1e9, gp_region=0.025, gp_region_min=0.025,  # local step stalls
                      gp_restart_unimproved=False)  # (with it, a run not improved restarts instead: below)
    learner = TrustRegionISPSLearner(TB.policy, cfg, np.random.default_rng(0))
    monkeypatch.setattr(learner, "improved", lambda m: False)
    mem = _lqr_memory([start, theta])
    _, means, _ = learner.policy_means(mem)
    learner._failures = 1
    learner._last_global = (np.array(theta, float), float(means.max()) + 1.0, 0.0)  # a second failure at the minimum
    p = learner.propose(mem)
    assert learner.region == pytest.approx(0.025) and p.diagnostics["gp_replicate"] == 1.0
    incumbent = theta if means[1] > means[0] else start
    np.testing.assert_array_equal(p.theta, incumbent)
    assert learner._last_global is None and not learner._replicate  # a re-run is not a step of the region's search
    again = _lqr_memory([start, theta, incumbent])  # once it has two batches it is not re-run again
    learner._replicate = True
    q = learner.propose(again)
    assert q.diagnostics["gp_replicate"] == 0.0 and q.diagnostics["global_step"] == 1.0
    assert not np.array_equal(q.theta, incumbent)
    assert q.diagnostics["gp_replicate_next"] == 1.0  # still pending: for the next incumbent with one batch
    fresh = make_learner("isps", TB.policy, np.random.default_rng(0))
    fresh.restore(q.diagnostics)
    assert fresh._replicate
    fresh.restore(p.diagnostics)
    assert not fresh._replicate


@pytest.mark.parametrize("improved, poor_option, poor", [(False, False, False), (True, False, True),
                                                           (True, True, True), (True, True, False)])
def test_an_exhausted_region_restarts_only_in_a_run_still_at_its_start(monkeypatch, improved, poor_option, poor):
    # TuRBO's restart (gp_restart_unimproved): where the smallest region would replicate; with gp_restart_poor
    # also in a run that has improved but whose best is still low in the return's range (escape_allowed)
    theta = lqr_theta(-0.5, 0.3)
    mem = _lqr_memory([THETA0, theta])
    cfg = make_config("isps", gp_region=0.025, gp_region_min=0.025, gp_restart_unimproved=True,
                      gp_restart_poor=poor_option)
    learner = TrustRegionISPSLearner(TB.policy, cfg, np.random.default_rng(0))
    monkeypatch.setattr(learner, "improved", lambda m: improved)
    monkeypatch.setattr(learner, "escape_allowed", lambda m: poor)
    _, means, _ = learner.policy_means(mem)
    learner._failures = 1
    learner._last_global = (np.array(theta, float), float(means.max()) + 1.0, 0.0)  # a second failure
    learner._calibrate_region(mem)
    assert learner._failures == 0
    if improved and not (poor_option and poor):  # replicates its incumbent, as without the option
        assert learner.region == pytest.approx(0.025) and learner._replicate
    else:
        assert learner.region == pytest.approx(cfg.gp_region_max) and not learner._replicate


@pytest.mark.parametrize("testbed, fraction, expect_safe, reference",
                         [("lqr", 0.5, True, "lower_bound"), ("lqr", 0.5, True, "mean"), ("lqr", 0.0, False, "mean"),
                          ("no-such-testbed", 0.5, False, "lower_bound")])
def test_global_step_searches_the_safe_set_relative_to_the_first_policy(monkeypatch, testbed, fraction, expect_safe,
                                                                        reference):
    # floor = GP mean (- tr_z sd with reference "lower_bound") at the first policy, minus the fraction of its
    # distance to the bound (0 on LQR)
    mem = _lqr_memory([THETA0, lqr_theta(-0.5, 0.3), lqr_theta(-0.3, 0.4)])
    mem.testbed = testbed
    cfg = make_config("isps", gp_safe_fraction=fraction, gp_safe_reference=reference)
    learner = TrustRegionISPSLearner(TB.policy, cfg, np.random.default_rng(0))
    seen = {}
    real_predict, real_max = PolicyGP.predict, PolicyGP.maximise_ei

    def spy(gp, rng, **kw):
        seen["safe"] = kw.get("safe")
        m0, s0 = real_predict(gp, THETA0)
        seen["floor"] = float(m0[0] - 2.0 * s0[0] * (reference == "lower_bound") - fraction * (0.0 - m0[0]))
        seen["sd0"] = float(s0[0])
        return real_max(gp, rng, **kw)

    monkeypatch.setattr(PolicyGP, "maximise_ei", spy)
    theta, predicted, ei, _ = learner._global_step(mem)
    if not expect_safe:
        assert seen["safe"] is None
        return
    floor, z = seen["safe"]
    assert z == cfg.tr_z and floor == pytest.approx(seen["floor"], rel=1e-12)
    assert seen["sd0"] > 1e-3  # the two references differ by 2 sd
    assert floor < float(np.mean(mem.returns()[:10]))  # below the first policy's own mean
    # with nothing safe there is no global step, not even a pending replication: the local step is taken
    monkeypatch.setattr(PolicyGP, "maximise_ei", lambda gp, rng, **kw: None)
    theta, predicted, ei, rep = learner._global_step(mem)
    assert theta is None and ei == 0.0 and rep is None
    stalled = TrustRegionISPSLearner(TB.policy, dataclasses.replace(cfg, explore_below=1e9, gp_refine=False),
                                     np.random.default_rng(0))  # (on, this improved LQR memory only refines)
    stalled._replicate = True
    p = stalled.propose(mem)
    assert p.diagnostics["gp_safe_empty"] == 1.0 and p.diagnostics["global_step"] == 0.0
    assert stalled._replicate  # it waits for the next global step


def test_safe_global_step_lies_in_the_safe_set():
    # a good first policy (-2.3) among worse ones: the free EI maximum is a gain the GP cannot vouch for
    thetas = [lqr_theta(-0.8, 0.2), lqr_theta(-0.5, 0.3), lqr_theta(-0.3, 0.4), THETA0]
    mem = _lqr_memory(thetas)

    def step_and_bound(fraction):
        cfg = make_config("isps", gp_safe_fraction=fraction, gp_region=1.0)
        learner = TrustRegionISPSLearner(TB.policy, cfg, np.random.default_rng(0))
        theta = learner._global_step(mem)[0]
        th, means, sems = learner.policy_means(mem)
        low, high = search_box(cfg.box_scale, "lqr", th[0])
        low, high = np.minimum(low, th.min(axis=0)), np.maximum(high, th.max(axis=0))
        gp = PolicyGP(low, high).fit(th, means, sems, np.random.default_rng([learner.seed, len(th)]))
        (m0,), (s0,) = gp.predict(th[0])
        (m,), (s,) = gp.predict(theta)
        return m - 2.0 * s, m0 - 0.5 * (0.0 - m0)  # the default floor: from the GP's mean at the first policy

    lcb, floor = step_and_bound(0.5)
    assert lcb >= floor
    lcb_free, floor_free = step_and_bound(0.0)
    assert floor_free == pytest.approx(floor) and lcb_free < floor  # without the safe set it would leave it


# -- the no-worse guard ---------------------------------------------------------------------------


def _guarded(monkeypatch, **overrides):
    """An isps learner with the guard on, on LQR with a return range of [-100, 0] (LQR declares none)."""
    cfg = make_config("isps", guard=True, **overrides)
    learner = TrustRegionISPSLearner(TB.policy, cfg, np.random.default_rng(0))
    monkeypatch.setattr(isps_module, "return_upper_bound", lambda name: 0.0)
    monkeypatch.setattr(learner, "worst_return", lambda memory: -100.0)
    return learner


BAD = [lqr_theta(-0.1, 0.9 + 0.01 * k) for k in range(6)]  # about -40 each, against the start's -12.4


def test_theta_means_pool_every_batch_of_a_theta_against_brute_force():
    other = lqr_theta(-0.5, 0.3)
    mem = _lqr_memory([THETA0, other, THETA0, THETA0], n=7)
    learner = TrustRegionISPSLearner(TB.policy, make_config("isps"), np.random.default_rng(0))
    thetas, means, sems = learner.theta_means(mem)
    np.testing.assert_array_equal(thetas, [THETA0, other])
    R, idx = mem.returns(), mem.arrays().policy_index
    for k, rows in enumerate([np.isin(idx, [0, 2, 3]), idx == 1]):
        assert means[k] == pytest.approx(R[rows].mean(), rel=1e-12)
        assert sems[k] == pytest.approx(R[rows].std(ddof=1) / np.sqrt(rows.sum()), rel=1e-12)
    assert learner.policy_means(mem)[1].size == 4  # per batch, as before


def test_guard_strikes_on_a_window_below_the_first_policy_and_re_runs_it(monkeypatch):
    learner = _guarded(monkeypatch)
    mem = _lqr_memory([THETA0] + BAD[:5])
    learner._window, learner._last_step = [1, 2, 3, 4], np.array(BAD[4], float)
    learner.guard_update(mem)
    assert (learner.strikes, learner.guard_wait, learner._window) == (1, 1, [1, 2, 3, 4, 5])
    p = learner.propose(mem)
    np.testing.assert_array_equal(p.theta, THETA0)  # the first policy, run again
    R0 = mem.returns()[mem.arrays().policy_index == 0]
    assert p.diagnostics["guard_fallback"] == 1.0 and p.diagnostics["guard_wait"] == 0.0
    assert p.diagnostics["predicted"] == pytest.approx(R0.mean())  # its own trials' mean
    assert learner._last_step is None and learner._last is None  # neither judged nor a trust-region step
    fresh = _guarded(monkeypatch)
    fresh.restore(p.diagnostics)
    assert (fresh.strikes, fresh.guard_wait, fresh._last_step) == (1, 0, None)
    again = _lqr_memory([THETA0] + BAD[:5] + [THETA0])
    q = learner.propose(again)  # the wait is over: a step again, and the guard will judge it
    assert q.diagnostics["guard_fallback"] == 0.0 and q.diagnostics["guard_strikes"] == 1.0
    np.testing.assert_array_equal(learner._last_step, q.theta)
    fresh.restore({**q.diagnostics, **{f"theta_{n}": v for n, v in zip(TB.policy.param_names, q.theta)}})
    np.testing.assert_array_equal(fresh._last_step, q.theta)


@pytest.mark.parametrize("strikes, max_wait, wait", [(0, 16, 1), (2, 16, 4), (4, 16, 16), (6, 16, 16), (3, 5, 5)])
def test_guard_waits_twice_as_long_after_each_strike_up_to_its_cap(monkeypatch, strikes, max_wait, wait):
    learner = _guarded(monkeypatch, guard_max_wait=max_wait)
    mem = _lqr_memory([THETA0] + BAD[:5])
    learner.strikes, learner._window, learner._last_step = strikes, [1, 2, 3, 4], np.array(BAD[4], float)
    learner.guard_update(mem)
    assert (learner.strikes, learner.guard_wait) == (strikes + 1, wait)


def test_guard_takes_a_strike_back_on_a_full_window_not_below_and_judges_no_window_that_is_not_full(monkeypatch):
    near = [lqr_theta(-0.1, 0.5 + 0.001 * k) for k in range(1, 6)]  # within the noise of the start
    learner = _guarded(monkeypatch)
    mem = _lqr_memory([THETA0] + near)
    learner.strikes, learner._window, learner._last_step = 2, [1, 2, 3, 4], np.array(near[4], float)
    learner.guard_update(mem)
    assert (learner.strikes, learner.guard_wait) == (1, 0)
    learner = _guarded(monkeypatch)
    bad = _lqr_memory([THETA0] + BAD[:4])
    learner._window, learner._last_step = [1, 2, 3], np.array(BAD[3], float)
    learner.guard_update(bad)  # 4 steps: not judged
    assert (learner.strikes, learner.guard_wait, len(learner._window)) == (0, 0, 4)
    learner._last_step = np.array(BAD[5], float)
    learner.guard_update(bad)  # its trials are not in yet: nothing happens, it is still to be judged
    assert len(learner._window) == 4 and learner._last_step is not None


def test_guard_best_judges_an_improved_run_by_its_best_policy_and_re_runs_that(monkeypatch):
    """guard_best: a bad first policy (about -40, below the guard's quarter), then a good one (THETA0, about -12),
    then a window of five bad steps: a strike against the best policy's mean, and the re-run is the best policy,
    predicted at its own trials' mean; resume takes the pending re-run back.  Off, the window is not judged."""
    mem = _lqr_memory([BAD[0], THETA0] + BAD[1:6])
    off = _guarded(monkeypatch)
    assert not off.guard_applies(mem) and off.improved(mem)
    off._window, off._last_step = [2, 3, 4, 5], np.array(BAD[5], float)
    off.guard_update(mem)
    assert (off.strikes, off.guard_wait) == (0, 0)
    learner = _guarded(monkeypatch, guard_best=True)
    learner.strikes, learner._window, learner._last_step = 1, [2, 3, 4, 5], np.array(BAD[5], float)
    assert learner.guard_reference(mem) == (1, True)
    learner.guard_update(mem)
    assert (learner.strikes, learner.guard_wait) == (2, 2)
    np.testing.assert_array_equal(learner._guard_theta, THETA0)
    p = learner.propose(mem)
    np.testing.assert_array_equal(p.theta, THETA0)  # the best policy, run again
    R1 = mem.returns()[mem.arrays().policy_index == 1]
    d = p.diagnostics
    assert (d["guard_fallback"], d["guard_reference"], d["guard_wait"]) == (1.0, 1.0, 1.0)
    assert d["predicted"] == pytest.approx(R1.mean())
    fresh = _guarded(monkeypatch, guard_best=True)
    fresh.restore({**d, **{f"theta_{n}": v for n, v in zip(TB.policy.param_names, p.theta)}})
    np.testing.assert_array_equal(fresh._guard_theta, THETA0)
    again = _lqr_memory([BAD[0], THETA0] + BAD[1:6] + [THETA0])
    for q in (learner.propose(again), fresh.propose(again)):  # the second and last re-run, then steps again
        np.testing.assert_array_equal(q.theta, THETA0)
        assert q.diagnostics["guard_wait"] == 0.0
    assert learner._guard_theta is None and fresh._guard_theta is None
    assert learner.propose(again).diagnostics["guard_fallback"] == 0.0
    judge = _guarded(monkeypatch, guard_best=True)
    judge._window = [1, 2, 3, 4, 5]
    assert judge.guard_reference(_lqr_memory(BAD[:6])) == (None, False)  # not improved: no judgement
    judge._window = [1, 2, 3, 4, 5]  # an improving run is not judged by its own latest step (THETA0, in the window)
    assert judge.guard_reference(_lqr_memory([BAD[0]] + BAD[1:5] + [THETA0])) == (0, True)


def test_guard_applies_only_to_a_good_first_policy_and_only_where_the_bounds_are_known(monkeypatch):
    mem = _lqr_memory([THETA0] + BAD[:5])  # the start's mean is about -12 in [-100, 0]
    m0 = float(mem.returns()[mem.arrays().policy_index == 0].mean())
    assert TrustRegionISPSLearner(TB.policy, make_config("isps", guard=True),
                                  np.random.default_rng(0)).guard_applies(mem) is False  # LQR: no bounds
    for above, applies in (((m0 + 100) / 100 - 0.01, True), ((m0 + 100) / 100 + 0.01, False)):
        learner = _guarded(monkeypatch, guard_above=above)
        assert learner.guard_applies(mem) is applies
        learner._window, learner._last_step = [1, 2, 3, 4], np.array(BAD[4], float)
        learner.guard_update(mem)
        assert learner.strikes == int(applies)
    assert make_config("isps").guard  # on by default (session 20)
    off = TrustRegionISPSLearner(TB.policy, make_config("isps", guard=False), np.random.default_rng(0))
    monkeypatch.setattr(off, "worst_return", lambda memory: -100.0)
    assert off.guard_applies(mem) is False


def test_guard_confirms_a_first_policy_that_may_be_good_with_one_more_batch_before_any_step(monkeypatch):
    one = _lqr_memory([THETA0])
    R0 = one.returns()
    m0, s0 = float(R0.mean()), float(R0.std(ddof=1) / np.sqrt(R0.size))
    assert TrustRegionISPSLearner(TB.policy, make_config("isps"),
                                  np.random.default_rng(0)).guard_confirms(one) is False  # LQR: no bounds
    for reach, confirms in ((m0 + 2.0 * s0 - 0.01, True), (m0 + 2.0 * s0 + 0.01, False)):
        # the quarter's threshold at `reach`
        learner = _guarded(monkeypatch, guard_above=(reach + 100.0) / 100.0, guard_confirm=1)
        assert learner.guard_confirms(one) is confirms
    # the threshold above the mean, below its upper bound
    learner = _guarded(monkeypatch, guard_above=(m0 + s0 + 100.0) / 100.0, guard_confirm=1)
    assert learner.guard_applies(one) is False and learner.guard_confirms(one) is True
    p = learner.propose(one)
    np.testing.assert_array_equal(p.theta, THETA0)  # the first policy again, before any step
    assert p.diagnostics["guard_fallback"] == 1.0 and p.diagnostics["guard_wait"] == 0.0
    assert p.diagnostics["predicted"] == pytest.approx(m0) and learner.guard_wait == 0
    assert learner._last_step is None and learner._last is None
    assert learner.guard_confirms(_lqr_memory([THETA0, THETA0])) is False  # confirmed: 2 batches
    assert learner.guard_confirms(_lqr_memory([THETA0, BAD[0]])) is False  # a step has been run
    two = _guarded(monkeypatch, guard_above=(m0 + s0 + 100.0) / 100.0, guard_confirm=2)
    assert two.guard_confirms(_lqr_memory([THETA0, THETA0])) is True
    assert _guarded(monkeypatch, guard_above=(m0 + s0 + 100.0) / 100.0, guard_confirm=0).guard_confirms(one) is False
    off = TrustRegionISPSLearner(TB.policy, make_config("isps", guard=False, guard_confirm=1,
                                                        guard_above=(m0 + s0 + 100.0) / 100.0),
                                 np.random.default_rng(0))
    monkeypatch.setattr(off, "worst_return", lambda memory: -100.0)
    assert off.guard_confirms(one) is False
    assert make_config("isps").guard_confirm == 0  # off: measured in session 21, not adopted
    assert _guarded(monkeypatch, guard_above=(m0 + s0 + 100.0) / 100.0).guard_confirms(one) is False


def test_guard_options_are_validated():
    for name, bad in (("guard_window", 0), ("guard_window", 2.5), ("guard_max_wait", 0), ("guard_above", 1.5),
                      ("guard_above", float("nan")), ("guard_confirm", -1), ("guard_confirm", 1.5)):
        with pytest.raises(ValueError, match=name):
            make_config("isps", **{name: bad})


def _learner_with_prediction(predicted, divergence):
    learner = TrustRegionISPSLearner(TB.policy, make_config("isps"), np.random.default_rng(0))
    learner._last = (np.array(THETA0, float), predicted, divergence)
    return learner


def test_radius_shrinks_after_an_over_optimistic_prediction_and_grows_after_a_kept_one():
    mem = _lqr_memory([THETA0])
    realised = float(np.mean(mem.returns()))
    se = float(np.std(mem.returns(), ddof=1) / np.sqrt(mem.n_trials))
    r0 = make_config("isps").tr_radius
    bad = _learner_with_prediction(realised + 5 * se, divergence=r0)
    bad._calibrate(mem)
    assert bad.radius == pytest.approx(r0 / 2)
    assert bad.last_calibration[1] == pytest.approx(-5.0)
    kept = _learner_with_prediction(realised, divergence=r0)
    kept._calibrate(mem)
    assert kept.radius == pytest.approx(2 * r0)
    inside = _learner_with_prediction(realised, divergence=0.1 * r0)  # not on the boundary: unchanged
    inside._calibrate(mem)
    assert inside.radius == pytest.approx(r0)


@pytest.mark.parametrize("refining", [False, True])
def test_a_refining_proposal_whose_prediction_held_grows_the_radius_by_tr_refine_factor(refining):
    mem = _lqr_memory([THETA0])
    realised = float(np.mean(mem.returns()))
    se = float(np.std(mem.returns(), ddof=1) / np.sqrt(mem.n_trials))
    cfg = make_config("isps")
    assert cfg.tr_refine_factor > cfg.tr_factor  # the default: a refining run's radius grows faster (session 26)
    kept = cfg.tr_refine_factor if refining else cfg.tr_factor
    for predicted, grown in ((realised, kept), (realised + 5 * se, 1 / cfg.tr_factor)):  # kept; failed
        learner = TrustRegionISPSLearner(TB.policy, cfg, np.random.default_rng(0))
        learner._last, learner._last_refining = (np.array(THETA0, float), predicted, cfg.tr_radius), refining
        learner._calibrate(mem)
        assert learner.radius == pytest.approx(grown * cfg.tr_radius)  # a failed prediction shrinks it either way


def test_propose_records_whether_its_local_step_was_refining_and_resume_takes_it_back(monkeypatch):
    mem = _lqr_memory([THETA0])
    for refine in (False, True):
        learner = TrustRegionISPSLearner(TB.policy, make_config("isps", explore_below=-1e9), np.random.default_rng(0))
        monkeypatch.setattr(learner, "refining", lambda m, improved, r=refine: r)
        p = learner.propose(mem)
        assert p.diagnostics["global_step"] == 0.0 and learner._last_refining is refine
        values = {**p.diagnostics, **{f"theta_{n}": float(v) for n, v in zip(TB.policy.param_names, p.theta)}}
        fresh = TrustRegionISPSLearner(TB.policy, make_config("isps"), np.random.default_rng(0))
        fresh.restore(values)
        assert fresh._last is not None and fresh._last_refining is refine
    with pytest.raises(ValueError, match="tr_refine_factor"):
        make_config("isps", tr_refine_factor=0.5)


# -- the GP surrogate ----------------------------------------------------------------------------


def test_policy_gp_recovers_a_quadratic_and_its_ei_maximum_is_near_the_optimum():
    rng = np.random.default_rng(0)
    low, high = np.array([-2.0, -2.0]), np.array([2.0, 2.0])
    X = rng.uniform(low, high, size=(25, 2))
    f = lambda x: -np.sum((x - np.array([0.7, -0.4])) ** 2, axis=-1)  # noqa: E731
    gp = PolicyGP(low, high).fit(X, f(X), np.full(25, 1e-3), rng)
    test = rng.uniform(low, high, size=(50, 2))
    mean, sd = gp.predict(test)
    assert np.max(np.abs(mean - f(test))) < 0.03 * np.ptp(f(test))  # 3% of the range of f
    assert np.all(sd > 0)
    x = gp.maximise_ei(rng)
    assert np.linalg.norm(x - np.array([0.7, -0.4])) < 0.3


def test_safe_ei_maximum_keeps_the_posterior_lower_bound_above_the_floor():
    # f peaks at 0.7 but is measured only on [-2, 0]: the unconstrained EI goes beyond the data,
    # the safe set (mean - 2 sd >= floor) stays where the GP is sure the return is high enough
    rng = np.random.default_rng(1)
    low, high = np.array([-2.0]), np.array([2.0])
    X = np.linspace(-2.0, 0.0, 12)[:, None]
    f = lambda x: -np.sum((x - 0.7) ** 2, axis=-1)  # noqa: E731
    gp = PolicyGP(low, high).fit(X, f(X), np.full(12, 1e-3), rng)
    free = gp.maximise_ei(np.random.default_rng(2))
    floor = -0.2  # above every measured return (the best, at 0, is -0.49): safe only just beyond the data
    safe = gp.maximise_ei(np.random.default_rng(2), safe=(floor, 2.0))
    m, s = gp.predict(safe[None])
    assert m[0] - 2.0 * s[0] >= floor
    m_free, s_free = gp.predict(free[None])
    assert m_free[0] - 2.0 * s_free[0] < floor  # the constraint binds: the free maximum is not safe
    assert 0.0 < safe[0] < free[0]  # the safe one still moves beyond the data, towards the optimum
    assert gp.maximise_ei(np.random.default_rng(2), safe=(1.0, 2.0)) is None  # nothing is that good: no step


def test_ei_with_an_upper_bound_is_that_of_the_clipped_return_by_monte_carlo():
    # gp_clip_to_bound: with a known bound U on the return, EI is E[(min(f, U) - best)^+], f the GP's posterior
    rng = np.random.default_rng(4)
    low, high = np.array([-2.0, -2.0]), np.array([2.0, 2.0])
    X = rng.uniform(low, high, size=(12, 2))
    y = -np.sum(X ** 2, axis=1)
    free = PolicyGP(low, high).fit(X, y, np.full(12, 0.1), np.random.default_rng(5))
    upper = float(y.max()) + 0.5
    gp = PolicyGP(low, high).fit(X, y, np.full(12, 0.1), np.random.default_rng(5), upper=upper)
    x = rng.uniform(low, high, size=(6, 2))
    m, s = gp.predict(x)
    best = gp.mu + gp.sd * gp.best
    f = m[:, None] + s[:, None] * np.random.default_rng(6).standard_normal((6, 400_000))
    mc = np.mean(np.maximum(np.minimum(f, upper) - best, 0.0), axis=1) / gp.sd  # standardised, as _ei
    np.testing.assert_allclose(gp.expected_improvement(x, xi=0.0), mc, rtol=0.02, atol=1e-4)
    assert np.all(gp.expected_improvement(x) <= free.expected_improvement(x) + 1e-15)
    assert np.all(gp.expected_improvement(x, xi=0.0) <= (upper - best) / gp.sd + 1e-12)  # never beyond the bound


@pytest.mark.parametrize("clip", [False, True])
def test_gp_clip_to_bound_caps_the_global_steps_prediction_at_the_return_bound(monkeypatch, clip):
    mem = _lqr_memory([THETA0, lqr_theta(-0.5, 0.3), lqr_theta(-0.3, 0.4)])
    monkeypatch.setattr(isps_module, "return_upper_bound", lambda name: -30.0)  # below what the GP predicts near the best
    learner = TrustRegionISPSLearner(TB.policy, make_config("isps", gp_clip_to_bound=clip, gp_safe_fraction=0),
                                     np.random.default_rng(0))
    theta, predicted, ei, _ = learner._global_step(mem, region=1.0)
    gp = learner.fit_gp(mem)[0]
    assert (gp.upper is not None) == clip
    raw = float(gp.predict(theta)[0][0])
    assert predicted == (min(raw, -30.0) if clip else raw)
    if clip:
        assert predicted == -30.0 and raw > -30.0


def test_fit_gp_reuses_its_fit_for_the_same_policies_with_the_same_numbers():
    """The escape's box search after the region's, in one proposal, reuses the region's GP fit: the same GP and the
    generator in the state the fit left, so both steps give what two fits would.  A new batch, or the other EI
    incumbent (plugin), fits again."""
    thetas = [THETA0, lqr_theta(-0.5, 0.3), lqr_theta(-0.3, 0.4)]
    mem = _lqr_memory(thetas)
    cfg = make_config("isps", gp_safe_fraction=0)

    def fresh():
        return TrustRegionISPSLearner(TB.policy, cfg, np.random.default_rng(0))

    learner = fresh()
    gp, *_, rng = learner.fit_gp(mem)
    gp2, *_, rng2 = learner.fit_gp(mem)
    assert gp2 is gp and rng2.bit_generator.state == rng.bit_generator.state
    assert learner.fit_gp(mem, plugin=True)[0] is not gp  # the other incumbent: fitted again
    # the region's step, then the box's, from one learner (the box's fit reused) and from two fresh ones (fitted)
    cached = [learner._global_step(mem), learner._global_step(mem, region=1.0)]
    fitted = [fresh()._global_step(mem), fresh()._global_step(mem, region=1.0)]
    for a, b in zip(cached, fitted):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:3] == b[1:3]
    mem2 = _lqr_memory(thetas + [lqr_theta(-0.4, 0.35)])
    assert learner.fit_gp(mem2)[0] is not gp  # a new batch: fitted again
    np.testing.assert_array_equal(learner._global_step(mem2)[0], fresh()._global_step(mem2)[0])


def test_gp_fast_paths_give_the_scipy_wrappers_numbers_bit_for_bit():
    # the likelihood loop builds K from differences computed once, calls LAPACK directly, and EI skips
    # scipy.stats' overhead: the same numbers to the bit, or every isps run would change (bench/bench_gp.py)
    from scipy import linalg
    from scipy.stats import norm

    from isps_ros.surrogate import _cho_solve_lower, _cholesky_lower, _kernel_matrix, matern52

    rng = np.random.default_rng(3)
    X, lengths, extra = rng.uniform(size=(20, 9)), rng.uniform(0.05, 3.0, 9), rng.uniform(1e-8, 0.5, 20)
    K = _kernel_matrix(X[:, None, :] - X[None, :, :], lengths, 1.7, extra)
    assert K.tobytes() == (1.7 * matern52(X, X, lengths) + np.diag(extra)).tobytes()
    c_ref = linalg.cho_factor(K, lower=True)
    c = _cholesky_lower(K)
    assert c.tobytes() == np.asfortranarray(c_ref[0]).tobytes()  # the factor and the untouched upper triangle
    b = rng.normal(size=(20, 4))
    for rhs in (b, b[:, 0], np.asfortranarray(b), b[:, ::2]):
        assert _cho_solve_lower(c, rhs).tobytes() == linalg.cho_solve(c_ref, rhs).tobytes()
    assert _cholesky_lower(K - 100 * np.eye(20)) is None  # not positive definite: the likelihood's 1e25
    low, high = np.array([-2.0, -2.0]), np.array([2.0, 2.0])
    X = rng.uniform(low, high, size=(12, 2))
    gp = PolicyGP(low, high).fit(X, -np.sum(X ** 2, axis=1), np.full(12, 0.1), rng)
    m, s = gp.predict(rng.uniform(low, high, size=(40, 2)))
    m, s = np.r_[m, 0.0, 0.0, np.nan], np.r_[s, 0.0, np.inf, 1.0]  # at the end: z infinite, s infinite, m nan
    with np.errstate(divide="ignore", invalid="ignore"):
        zz = ((m - gp.mu) / gp.sd - gp.best - 0.01) / (s / gp.sd)
        ref = ((m - gp.mu) / gp.sd - gp.best - 0.01) * norm.cdf(zz) + s / gp.sd * norm.pdf(zz)
        ei = gp._ei(m, s, 0.01)
    assert ei[:-1].tobytes() == ref[:-1].tobytes() and np.isnan(ei[-1]) and np.isnan(ref[-1])  # nan's sign aside
    with pytest.raises(ValueError, match="not finite"):
        gp.predict(np.array([[0.0, np.nan]]))


def test_global_step_is_centred_on_the_best_gp_mean_capped_by_the_policys_own_data():
    # the LQR case of docs/results.md: a GP that smooths over a noisy unstable gain's batch
    predicted = np.array([-1.0, -0.13, -0.5])
    means = np.array([-1.1, -31.0, -0.6])
    sems = np.array([0.1, 8.5, 0.05])
    assert int(np.argmax(predicted)) == 1  # uncapped: the unstable gain
    assert incumbent_index(predicted, means, sems, 2.0) == 2  # -0.13 capped at -31 + 17 = -14
    # where the policy's own data cannot contradict the GP, the GP decides
    assert incumbent_index(predicted, means, np.array([0.1, 20.0, 0.05]), 2.0) == 1
    assert incumbent_index(predicted, predicted, np.zeros(3), 2.0) == 1


def test_search_box_is_the_pool_box_widened_about_its_centre():
    low, high = search_box(2.0, "cartpole", np.zeros(5))
    np.testing.assert_allclose(low, [-10, -10, -100, -20, -0.85])
    np.testing.assert_allclose(high, [10, 10, 100, 20, 2.95])
    low, high = search_box(2.0, "no-such-testbed", np.array([0.5, -3.0]))
    np.testing.assert_allclose(low, [-1.5, -9.0])
    np.testing.assert_allclose(high, [2.5, 3.0])


# -- isps end to end -----------------------------------------------------------------------------


def test_isps_improves_lqr_and_records_its_calibration():
    reports = run_in_process("lqr", "isps", theta0=THETA0, iterations=20, seed=0, sim_seed=3, per_trial=False)
    u0 = lqr_expected_return(THETA0)
    u = lqr_expected_return(reports[-1].next_theta)
    u_opt = TB.optimal_return()
    assert (u - u0) / (u_opt - u0) > 0.97, (u0, u, u_opt)
    assert np.isnan(reports[0].predicted)  # the initial policy was not predicted
    assert all(np.isfinite(r.predicted) for r in reports[1:])
    cal = calibration([r.predicted for r in reports], [r.mean_return for r in reports])
    assert cal["n"] == 19 and np.isfinite(cal["optimism"])


@pytest.mark.parametrize("p", [0, 2])
def test_isps_does_not_end_below_its_start_on_cartpole(p):
    reports = run_in_process("cartpole", "isps", initial_policy=p, iterations=15, seed=0, sim_seed=p,
                             per_trial=False)
    first, last = reports[0], reports[-5:]
    se = np.std([t.discounted_return() for t in first.trials], ddof=1) / np.sqrt(len(first.trials))
    assert np.mean([r.mean_return for r in last]) > first.mean_return - 2 * se


@pytest.mark.parametrize("improve_fraction", [0.0, 0.05])
def test_isps_leaves_a_failing_cartpole_start_once_a_few_steps_of_survival_are_no_improvement(improve_fraction):
    # the run from pool policy 0 with learner seed 2 (docs/results.md, session 11): every trial falls
    # (about -380); batches that fall a few steps later beat the first by 3.9 at 2.2 standard errors.
    # With significance alone that is "improved" at iteration 4, the EI gate then refuses the GP steps
    # and the run never leaves -371..-384; with the default fraction its GP steps find a balancing
    # policy (mean above -300): by iteration 10 on the machine of sessions 11-13, by iteration 13 on
    # session 14's (AMD EPYC, no AVX-512: numpy's SIMD loops round differently, and a run is chaotic
    # in its last bits), so the test allows 20 (without the fraction: still -374..-383 at 25 there)
    from isps_ros.experiment import run_metadata

    meta = run_metadata("cartpole", "isps", 0, 2, 50, 10)
    reports = run_in_process("cartpole", "isps", theta0=meta["theta0"], iterations=20, trials_per_iteration=10,
                             seed=2, sim_seed=meta["sim_seed"], per_trial=False,
                             config=make_config("isps", trials_per_iteration=10, improve_fraction=improve_fraction))
    best = max(r.mean_return for r in reports)
    assert (best > -300) == (improve_fraction > 0), [round(r.mean_return, 1) for r in reports]


@pytest.mark.parametrize("se_form_improved, gp_refine", [("trajectory", False), ("per_decision", False),
                                                          ("trajectory", True), ("per_decision", True)])
def test_isps_does_not_return_to_an_unstable_lqr_gain_once_it_has_improved(se_form_improved, gp_refine):
    # the grid's run from pool policy 8 with learner seed 5 (docs/results.md, out of sample):
    # before the incumbent's cap its GP steps went back to the unstable gain of iteration 11
    # (|A + L| > 1) at iterations 39, 41 and 43.  With the trajectory standard error throughout
    # (session 9's isps) and GP steps once improved (gp_refine off) the run still meets that gain at
    # iteration 11; with the per-decision one, or a run that only refines once improved, it meets none
    from isps_ros.experiment import run_metadata
    from isps_ros.testbeds.lqr import A_DYN, lqr_gain

    meta = run_metadata("lqr", "isps", 8, 5, 50, 10)
    reports = run_in_process("lqr", "isps", theta0=meta["theta0"], iterations=50, trials_per_iteration=10, seed=5,
                             sim_seed=meta["sim_seed"], per_trial=False,
                             config=make_config("isps", trials_per_iteration=10, se_form_improved=se_form_improved,
                                                gp_refine=gp_refine))
    unstable = np.abs(A_DYN + np.array([lqr_gain(r.theta[0]) for r in reports])) > 1
    assert np.flatnonzero(unstable).tolist() == ([10] if se_form_improved == "trajectory" and not gp_refine else [])

def test_isps_takes_its_trust_region_back_on_resume():
    sessions = []
    run_in_process("lqr", "isps", theta0=THETA0, iterations=6, seed=0, sim_seed=1, per_trial=False,
                   session_out=sessions)
    s = sessions[0]
    report = s.history[-2]  # as if killed during the last iteration: its progress is the last one recorded
    values = s.progress_values(report)
    fresh = make_learner("isps", TB.policy, np.random.default_rng(0))
    fresh.restore(values)
    assert fresh.radius == pytest.approx(values["tr_radius"])
    if values.get("global_step") == 1.0:
        assert fresh._last_global is not None
    else:
        np.testing.assert_allclose(fresh._last[0], report.next_theta)
        assert fresh._last[1] == pytest.approx(report.next_diagnostics["u_hat"])


def test_isps_takes_a_pending_global_step_back_on_resume_with_its_reference():
    values = {"global_step": 1.0, "theta_K1": 0.5, "theta_K2": -1.0, "gp_best_before": -3.0,
              "gp_best_before_se": 0.25, "gp_region": 0.4, "gp_failures": 1.0}
    fresh = make_learner("isps", TB.policy, np.random.default_rng(0))
    fresh.restore(values)
    theta, best, best_se = fresh._last_global
    np.testing.assert_array_equal(theta, [0.5, -1.0])
    assert (best, best_se, fresh.region, fresh._failures) == (-3.0, 0.25, 0.4, 1)
    del values["gp_best_before_se"]  # a bag recorded before gp_grow_z: the best's s.e. is taken as 0
    older = make_learner("isps", TB.policy, np.random.default_rng(0))
    older.restore(values)
    assert older._last_global[2] == 0.0


def test_isps_final_policy_is_never_an_exploratory_step():
    sessions = []
    run_in_process("cartpole", "isps", initial_policy=0, iterations=8, seed=0, sim_seed=0, per_trial=False,
                   session_out=sessions)
    final = sessions[0].final_result()
    assert final["diagnostics"]["global_step"] == 0.0
    assert final["calibration"]["n"] == 7


def _cartpole_memory(thetas, n=8, seed=0):
    return _memory("cartpole", thetas, n, seed)


def test_covered_bound_is_u_hat_where_the_memory_covers_the_policy_and_counts_the_rest_at_the_worst_return():
    theta0 = np.array([1.0, 2.0, 25.0, 4.0, 2.0])
    mem = _cartpole_memory([theta0])
    learner = TrustRegionISPSLearner(make("cartpole").policy, make_config("isps"), np.random.default_rng(0))
    learner._prepare_search(mem)
    far = theta0 + np.array([0.5, 0.5, 3.0, 0.5, -0.5])
    u_cov, se, coverage, u_hat = learner.covered_bound(mem, np.vstack([theta0, far]))
    assert coverage[0] == pytest.approx(1.0, rel=1e-12)  # the only policy: every weight is 1
    assert u_cov[0] == pytest.approx(u_hat[0], rel=1e-12)
    # brute force at the far theta: the mean of the raw weights, and the mix with the worst return -2 L
    log_w = learner.search.estimator(mem).log_weights(far)
    c = float(np.mean(np.exp(log_w)))
    assert 0.0 < c < 1.0
    assert coverage[1] == pytest.approx(c, rel=1e-9)
    L = mem.arrays().rewards.shape[1]
    assert u_cov[1] == pytest.approx(c * u_hat[1] + (1.0 - c) * (-2.0 * L), rel=1e-9)
    assert u_cov[1] < u_hat[1]


@pytest.mark.parametrize("on", [False, True])
def test_objective_coverage_bounds_u_cov_and_predicts_it(on):
    # the local search's objective is U_cov - lcb_lambda se (covered_bound's U_cov), and the proposal predicts U_cov
    theta0 = np.array([1.0, 2.0, 25.0, 4.0, 2.0])
    mem = _cartpole_memory([theta0, theta0 + np.array([0.2, 0.2, 1.0, 0.2, -0.3])])
    cfg = make_config("isps", objective_coverage=on, explore_below=-1e9)
    learner = TrustRegionISPSLearner(make("cartpole").policy, cfg, np.random.default_rng(0))
    learner._prepare_search(mem)
    assert (learner.search.fill is not None) == on
    far = theta0 + np.array([0.5, 0.5, 3.0, 0.5, -0.5])
    est = learner.search.estimator(mem)
    e = est.evaluate(np.vstack([theta0, far]))
    u_cov, se, coverage, u_hat = learner.covered_bound(mem, np.vstack([theta0, far]))
    np.testing.assert_allclose(e.coverage, coverage, rtol=1e-12)
    want = (u_cov if on else u_hat) - learner.config.lcb_lambda * se
    np.testing.assert_allclose(learner.search.objective(e), want, rtol=1e-9)
    p = learner.propose(mem)  # (explore_below -1e9: the local step)
    assert p.diagnostics["global_step"] == 0.0
    u_cov_p, _, _, u_hat_p = learner.covered_bound(mem, p.theta[None])
    assert p.diagnostics["predicted"] == pytest.approx((u_cov_p if on else u_hat_p)[0], rel=1e-9)
    assert learner._last[1] == p.diagnostics["predicted"]  # the trust region is calibrated on the same value


def test_coverage_fill_last_counts_the_uncovered_trajectories_at_the_last_policys_mean():
    theta0 = np.array([1.0, 2.0, 25.0, 4.0, 2.0])
    theta1 = theta0 + np.array([0.2, 0.2, 1.0, 0.2, -0.3])
    mem = _cartpole_memory([theta0, theta1])
    cfg = make_config("isps", objective_coverage=True, coverage_fill="last", explore_below=-1e9)
    learner = TrustRegionISPSLearner(make("cartpole").policy, cfg, np.random.default_rng(0))
    learner._prepare_search(mem)
    R = mem.returns(cfg.gamma)
    idx = mem.arrays().policy_index
    last = float(np.mean(R[idx == 1]))  # the second policy's trials, by brute force
    assert learner.search.fill == pytest.approx(last, rel=1e-12)
    assert last != pytest.approx(float(np.mean(R[idx == 0])))  # the first policy's mean would be another answer
    far = theta0 + np.array([0.5, 0.5, 3.0, 0.5, -0.5])
    e = learner.search.estimator(mem).evaluate(np.vstack([theta1, far]))
    c = np.minimum(e.coverage, 1.0)
    assert c[1] < 1.0
    np.testing.assert_allclose(learner.search.value(e), c * e.u_hat + (1.0 - c) * last, rtol=1e-12)
    # needs no reward bound: on LQR the fill is the last policy's mean too
    lqr = _lqr_memory([THETA0, THETA0 + 0.05])
    lq = TrustRegionISPSLearner(TB.policy, make_config("isps", objective_coverage=True, coverage_fill="last"),
                                np.random.default_rng(0))
    lq._prepare_search(lqr)
    R, idx = lqr.returns(lq.config.gamma), lqr.arrays().policy_index
    assert lq.search.fill == pytest.approx(float(np.mean(R[idx == idx[-1]])), rel=1e-12)
    with pytest.raises(ValueError, match="coverage_fill"):
        make_config("isps", coverage_fill="best")


def test_recommend_coverage_changes_nothing_where_no_reward_bound_is_known():
    mem = _lqr_memory([THETA0, THETA0 + 0.05, THETA0 - 0.05])
    plain = TrustRegionISPSLearner(TB.policy, make_config("isps"), np.random.default_rng(0))
    covered = TrustRegionISPSLearner(TB.policy, make_config("isps", recommend_coverage=True), np.random.default_rng(0))
    p = covered.recommend(mem)
    np.testing.assert_array_equal(p.theta, plain.recommend(mem).theta)  # LQR: U_cov = U_hat, the local answer wins
    assert p.diagnostics["recommend_past_policy"] == 0.0


@pytest.mark.parametrize("coverage_local, expect_past", [(0.3, True), (1.0, False)])
def test_recommend_coverage_hands_over_the_best_covered_policy(monkeypatch, coverage_local, expect_past):
    thetas = [np.array([1.0, 2.0, 25.0, 4.0, 2.0]), np.array([1.2, 2.2, 26.0, 4.2, 1.8])]
    mem = _cartpole_memory(thetas)
    learner = TrustRegionISPSLearner(make("cartpole").policy, make_config("isps", recommend_coverage=True),
                                     np.random.default_rng(0))
    worst = -2.0 * mem.arrays().rewards.shape[1]

    def fake(memory, cands):  # the local answer claims -10, the past policies -50 and -40, all with se 1
        u_hat, cov = np.array([-10.0, -50.0, -40.0]), np.array([coverage_local, 1.0, 1.0])
        c = np.minimum(cov, 1.0)
        assert cands.shape == (3, 5)
        np.testing.assert_array_equal(cands[1:], mem.policy_thetas)
        return c * u_hat + (1 - c) * worst, np.ones(3), cov, u_hat

    monkeypatch.setattr(learner, "covered_bound", fake)
    p = learner.recommend(mem)
    assert p.diagnostics["recommend_past_policy"] == float(expect_past)
    if expect_past:  # 0.3 * -10 + 0.7 * worst is far below -40: the second past policy
        np.testing.assert_array_equal(p.theta, thetas[1])
        assert p.diagnostics["predicted"] == -40.0 and p.diagnostics["coverage"] == 1.0
        assert p.diagnostics["lcb"] == -41.0  # the bound of the policy handed over: -40 - 1 s.e.
    else:
        assert p.diagnostics["predicted"] == -10.0


# -- bo ------------------------------------------------------------------------------------------


def test_bo_is_a_function_of_the_memory_and_improves_lqr():
    mem = _lqr_memory([THETA0, lqr_theta(-0.5, 0.3), lqr_theta(-0.3, 0.8)])
    a = make_learner("bo", TB.policy, np.random.default_rng(4)).propose(mem)
    b = make_learner("bo", TB.policy, np.random.default_rng(4)).propose(mem)
    np.testing.assert_array_equal(a.theta, b.theta)
    low, high = search_box(2.0, "lqr", THETA0)
    assert np.all(a.theta >= low) and np.all(a.theta <= high)
    reports = run_in_process("lqr", "bo", theta0=THETA0, iterations=15, seed=0, sim_seed=3, per_trial=False)
    best = max(lqr_expected_return(r.theta) for r in reports)
    assert best > lqr_expected_return(THETA0) + 0.5 * (TB.optimal_return() - lqr_expected_return(THETA0))


def test_bo_hands_over_its_best_batch_not_its_next_expected_improvement_point():
    thetas = [THETA0, lqr_theta(-0.5, 0.3), lqr_theta(-0.3, 0.8)]
    mem = _lqr_memory(thetas)
    learner = make_learner("bo", TB.policy, np.random.default_rng(4))
    means = [np.mean(mem.returns()[mem.arrays().policy_index == j]) for j in range(3)]
    assert int(np.argmax(means)) == 1  # the closed form agrees: the best policy has the best batch
    assert np.argmax([lqr_expected_return(t) for t in thetas]) == 1
    rec = learner.recommend(mem)
    np.testing.assert_array_equal(rec.theta, thetas[1])
    assert rec.diagnostics["best_return"] == means[1]
    assert not np.array_equal(learner.propose(mem).theta, rec.theta)
    # a session's final policy (the bag's final policy, final.json) is that recommendation
    sessions = []
    reports = run_in_process("lqr", "bo", theta0=THETA0, iterations=6, seed=0, sim_seed=3, per_trial=False,
                             session_out=sessions)
    best = reports[int(np.argmax([r.mean_return for r in reports]))].theta
    np.testing.assert_array_equal(sessions[0].final_result()["theta"], best)
    with pytest.raises(ValueError, match="no complete batch"):
        learner.recommend(_lqr_memory([THETA0], n=3))
