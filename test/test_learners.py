"""Every registered learner behind the one interface, on LQR with its closed-form return.

* each name improves a fixed LQR initial policy within 200 trials (closed-form U);
* each ablation switch changes behaviour and its component is really off;
* gradient and search learners step along the sign of the true gradient;
* GPOMDP / REINFORCE / IS-GPOMDP estimates match a brute-force true gradient, and
  the optimal baselines reduce their variance;
* same seed, same proposals; a fresh learner on a restored memory proposes the same.
"""
import dataclasses
import inspect
import warnings

import numpy as np
import pytest

from isps_ros.learners import ALGORITHMS, config_fields, make_config, make_learner, spec_for
from isps_ros.learners.gradient import (
    DEFAULT_STEP_SIZE,
    NonFiniteStepError,
    load_step_sizes,
    lr_gradient,
    optimal_baseline,
    prefix_scores,
    reinforce_gradient,
)
from isps_ros.testbeds import make
from isps_ros.testbeds.lqr import lqr_expected_return, lqr_theta
from isps_ros.trial import Trial, TrialMemory

TB = make("lqr")
POLICY = TB.policy
M = 10
THETA0 = lqr_theta(-0.1, 0.5)  # L = -0.1, sigma = 0.5: U = -12.4, optimum -0.13
U0 = lqr_expected_return(THETA0)
U_OPT = TB.optimal_return()
GRADIENT = ("gp", "isgp", "reinforce")
SEARCH = ("ours", "ours-vec", "ours-rec", "ours-b", "ours-m", "ours-e", "ps", "ps+m", "ps+b", "ps+e")


def add_trials(mem, theta, n, rng, k):
    ro = TB.rollout(theta, n, rng)
    start = sum(1 for t in mem.trials if t.policy_id == f"p{k}")
    mem.extend(ro.to_trials(theta, "lqr", f"p{k}", [f"p{k}/{start + i}" for i in range(n)]))


def run(name, seed=0, budget=200, theta0=THETA0, **overrides):
    """The in-process loop: M trials at theta0, then propose / run until ``budget`` trials."""
    rng = np.random.default_rng(seed)
    learner = make_learner(name, POLICY, np.random.default_rng(seed + 100), **overrides)
    mem = TrialMemory("lqr", 2)
    theta, n, k = np.array(theta0), M, 0
    proposals = []
    while mem.n_trials < budget:
        add_trials(mem, theta, n, rng, k)
        p = learner.propose(mem)
        proposals.append(p)
        theta, n, k = p.theta, p.n_trials, k + 1
    return learner, mem, proposals


def final_theta(learner, proposals):
    return learner.mean if spec_for("cmaes").learner is type(learner) else proposals[-1].theta


def memory_at(thetas, n_each=M, seed=0):
    rng = np.random.default_rng(seed)
    mem = TrialMemory("lqr", 2)
    for k, th in enumerate(thetas):
        add_trials(mem, np.asarray(th, dtype=float), n_each, rng, k)
    return mem


def true_gradient(theta, h=1e-5):
    e = np.eye(2) * h
    return np.array([(lqr_expected_return(theta + e[i]) - lqr_expected_return(theta - e[i])) / (2 * h) for i in range(2)])


# -- every learner improves ---------------------------------------------------------------------

#: fraction of the gap U* - U(theta0) closed after 200 trials.  Measured over seeds 0-5
#: (docs/learners.md): >= 0.98 for every name at seeds where it does not diverge, except
#: ps at seed 2 (0.90) and ps+m at seed 1 (0.95).  The two variants with neither memory
#: nor the ESS region (ps, ps+b) diverge at some seeds, and which seeds depends on the
#: machine's floating point (sessions 1-13: ps at 0 and 1, ps+b at 1 and 3; session 14's
#: AMD EPYC without AVX-512: ps at 0, and ps+b closes only 0.87 at seed 2), so they are
#: checked over seeds 0-7, at least half of which must close the margin (session 14: 7 of 8
#: each); their divergence -- the paper's case for memory and ESS -- is its own test below.
MARGIN = {name: 0.9 for name in ALGORITHMS}
#: seeds of the two chaotic variants, and how many of them must close MARGIN
CHAOTIC_SEEDS, MOSTLY = range(8), 4


def test_all_names_are_registered():
    assert set(SEARCH + GRADIENT + ("cmaes", "isps", "bo")) == set(ALGORITHMS)


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_learner_improves_lqr_within_200_trials(name):
    closed = []
    for seed in CHAOTIC_SEEDS if name in ("ps", "ps+b") else [0]:
        learner, mem, proposals = run(name, seed=seed)
        assert mem.n_trials == 200
        U = lqr_expected_return(final_theta(learner, proposals))
        closed.append((U - U0) / (U_OPT - U0))
    need = MOSTLY if len(closed) > 1 else 1
    assert sum(c >= MARGIN[name] for c in closed) >= need, (
        f"{name}: from U {U0:.3f}, the fraction of the gap closed at seeds {[round(c, 3) for c in closed]}")


def test_memory_or_the_ess_region_prevents_peshkin_shelton_divergence():
    # Section 8: PS without memory or the ESS region walks into regions where the IS
    # estimate is meaningless; either component alone keeps every seed on track.
    def closed(name, seed):
        learner, _, proposals = run(name, seed=seed)
        return (lqr_expected_return(final_theta(learner, proposals)) - U0) / (U_OPT - U0)

    ps = [closed("ps", s) for s in range(3)]
    assert min(ps) < 0  # it diverges at some seed (seed 0 here)
    for name in ("ps+m", "ps+e"):
        assert min(closed(name, s) for s in range(3)) > 0.9, name


# -- ablation switches --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lqr_memory():
    # three policies, 10 trials each; the best is the first, not the last
    return memory_at([lqr_theta(-0.3, 0.3), THETA0, lqr_theta(-0.2, 0.4)])


def test_each_ablation_changes_the_proposal(lqr_memory):
    rng = np.random.default_rng(0)
    proposals = {n: make_learner(n, POLICY, rng).propose(lqr_memory).theta for n in SEARCH}
    for name in SEARCH:
        if name != "ours":
            assert not np.allclose(proposals[name], proposals["ours"]), name


@pytest.mark.parametrize("name", SEARCH)
def test_switched_off_components_are_really_off(name, lqr_memory):
    learner = make_learner(name, POLICY, np.random.default_rng(0))
    cfg = learner.config
    diag = learner.propose(lqr_memory).diagnostics
    theta = np.array([-2.0, 1.0])
    est = learner.search.estimator(lqr_memory).evaluate(theta)
    if cfg.baseline_depth == 0:
        assert est.u_hat[0] == est.u_hat_plain[0]
    else:
        assert abs(est.u_hat[0] - est.u_hat_plain[0]) > 1e-6
    if not cfg.use_ess:
        assert diag["ess_rejections"] == 0 and diag["ess_threshold"] == 0.0
    else:
        assert diag["ess_threshold"] == cfg.ess_threshold and diag["ess"] >= diag["ess_threshold"]
    cands = learner.search.candidates(lqr_memory)
    if not cfg.memory:
        np.testing.assert_array_equal(cands, lqr_memory.policies[-1].theta[None])
        assert diag["candidates_tried"] == 1
    else:
        assert len(cands) == len(lqr_memory.policies)


def test_ess_region_rejects_steps_during_an_lqr_run():
    _, _, proposals = run("ours", budget=100)
    assert sum(p.diagnostics["ess_rejections"] for p in proposals) > 0
    assert all(p.diagnostics["ess"] >= p.diagnostics["ess_threshold"] for p in proposals)


def test_memory_lets_ours_backtrack_to_a_better_past_policy():
    good, bad = lqr_theta(-0.39, 0.05), lqr_theta(-1.6, 0.3)
    mem = memory_at([good, bad])
    assert lqr_expected_return(good) > lqr_expected_return(bad) + 10
    rng = np.random.default_rng(0)
    a = make_learner("ours", POLICY, rng).propose(mem).theta
    b = make_learner("ours-m", POLICY, rng).propose(mem).theta
    assert lqr_expected_return(a) > lqr_expected_return(b)


# -- improvement direction ----------------------------------------------------------------------


@pytest.mark.parametrize("name", ["gp", "isgp", "reinforce", "ours"])
def test_step_follows_the_sign_of_the_true_gradient(name):
    theta = lqr_theta(-1.2, 0.5)  # L too aggressive (dU/dK1 < 0), sigma too large (dU/dK2 > 0)
    g = true_gradient(theta)
    assert g[0] < 0 < g[1]
    mem = memory_at([theta], n_each=200, seed=3)
    p = make_learner(name, POLICY, np.random.default_rng(0), trials_per_iteration=200).propose(mem)
    np.testing.assert_array_equal(np.sign(p.theta - theta), np.sign(g))


# -- the gradient estimators --------------------------------------------------------------------


def batch_estimates(theta, batches=40, m=200, seed=7):
    """GPOMDP / REINFORCE estimates (with and without baseline) on independent batches, (B, 4, n)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(batches):
        mem = TrialMemory("lqr", 2)
        add_trials(mem, theta, m, rng, 0)
        arr = mem.arrays()
        psi = prefix_scores(POLICY, theta, arr)
        r = arr.rewards
        out.append(
            [
                lr_gradient(psi, r, baseline=True)[0],
                lr_gradient(psi, r, baseline=False)[0],
                reinforce_gradient(psi[:, -1], r.sum(1), baseline=True)[0],
                reinforce_gradient(psi[:, -1], r.sum(1), baseline=False)[0],
            ]
        )
    return np.array(out)


@pytest.fixture(scope="module")
def estimates():
    theta = lqr_theta(-1.2, 0.5)
    return theta, batch_estimates(theta)


def assert_matches(est, g):
    """Batch mean within 4 standard errors of g, and those errors small enough to matter."""
    mean = est.mean(axis=0)
    se = est.std(axis=0, ddof=1) / np.sqrt(est.shape[0])
    assert np.all(se < 0.1 * np.abs(g)), (se, g)  # precise enough to tell a wrong estimator apart
    assert np.all(np.abs(mean - g) < 4 * se), (mean, g, se)


@pytest.mark.parametrize("which", [0, 1, 2, 3], ids=["gp", "gp-no-baseline", "reinforce", "reinforce-no-baseline"])
def test_gpomdp_and_reinforce_match_the_true_gradient(estimates, which):
    # Without a baseline the estimators are unbiased.  The optimal baselines are fitted on
    # the same trials (as usual, footnote 2), a bias of order 1/m: ~10% at m = 50 on this
    # LQR policy, below the error bars at the m = 200 used here.
    theta, est = estimates
    assert_matches(est[:, which], true_gradient(theta))


def test_optimal_baselines_reduce_variance(estimates):
    _, est = estimates
    var = est.var(axis=0)
    assert np.all(var[0] < var[1])  # GPOMDP: per-step baseline vs none
    assert np.all(var[2] < var[3])  # REINFORCE: per-component baseline vs none
    assert np.all(var[0] < var[3])  # GPOMDP with baseline beats plain REINFORCE


def test_optimal_baseline_formula_by_hand():
    psi = np.array([[[1.0, 0.0]], [[2.0, 0.0]]])  # (N=2, L=1, n=2); component 2 has no score
    r = np.array([[3.0], [5.0]])
    b = optimal_baseline(psi, r)
    assert b[0, 0] == pytest.approx((1 * 3 + 4 * 5) / 5.0) and b[0, 1] == 0.0
    w = np.array([[2.0], [1.0]])
    bw = optimal_baseline(psi, r, w)
    assert bw[0, 0] == pytest.approx((4 * 1 * 3 + 1 * 4 * 5) / (4 * 1 + 1 * 4))


def test_prefix_scores_after_termination_use_the_full_score():
    # trial a: 2 actions, 4 rewards (2 after termination); trial b: 4 actions
    rng = np.random.default_rng(0)
    mem = TrialMemory("lqr", 2)
    theta = np.array([0.3, -0.2])
    for tid, T in (("a", 2), ("b", 4)):
        s = rng.standard_normal((T, 1))
        u = rng.standard_normal((T, 1))
        mem.add(Trial(tid, "p0", theta, "lqr", s, u, -np.arange(1.0, 5.0), POLICY.log_prob(theta, s[None], u[None])[0]))
    arr = mem.arrays()
    psi = prefix_scores(POLICY, theta, arr)
    assert psi.shape == (2, 4, 2)
    tr = mem.trials[0]
    score = POLICY.grad_log_prob(theta, tr.states[None], tr.actions[None])[0]
    np.testing.assert_allclose(psi[0, 1], score.sum(0))
    np.testing.assert_allclose(psi[0, 2], score.sum(0))
    np.testing.assert_allclose(psi[0, 3], score.sum(0))
    np.testing.assert_allclose(psi[0, 0], score[0])
    # brute force: GPOMDP without baseline = mean_i sum_k psi_ik r_ik
    g, _ = lr_gradient(psi, arr.rewards, baseline=False)
    brute = np.mean([sum(psi[i, k] * arr.rewards[i, k] for k in range(4)) for i in range(2)], axis=0)
    np.testing.assert_allclose(g, brute)


def test_isgp_equals_gp_on_one_policy_and_uses_the_whole_memory():
    one = memory_at([THETA0], n_each=20)
    gp = make_learner("gp", POLICY, np.random.default_rng(0), step_size=0.01).propose(one)
    isgp = make_learner("isgp", POLICY, np.random.default_rng(0), step_size=0.01).propose(one)
    np.testing.assert_allclose(isgp.theta, gp.theta, rtol=1e-9, atol=1e-12)
    two = memory_at([lqr_theta(-0.3, 0.4), THETA0], n_each=20)
    gp2 = make_learner("gp", POLICY, np.random.default_rng(0), step_size=0.01).propose(two)
    is2 = make_learner("isgp", POLICY, np.random.default_rng(0), step_size=0.01).propose(two)
    assert is2.diagnostics["n_trials_used"] == 40 and gp2.diagnostics["n_current_trials"] == 20
    assert not np.allclose(is2.theta, gp2.theta)


@pytest.mark.parametrize("baseline", [False, True])
def test_isgp_plain_is_gradient_matches_the_true_gradient_off_policy(baseline):
    theta = lqr_theta(-1.2, 0.5)
    behaviour = lqr_theta(-1.1, 0.55)  # trials from another policy: importance weights != 1
    rng = np.random.default_rng(11)
    learner = make_learner("isgp", POLICY, rng, weighting="is", step_size=1.0, baseline=baseline)
    est = []
    for _ in range(40):
        mem = TrialMemory("lqr", 2)
        add_trials(mem, behaviour, 200, rng, 0)
        est.append(learner.gradient(mem, theta, np.arange(0))[0])
    assert_matches(np.array(est), true_gradient(theta))


# -- step sizes and guards ----------------------------------------------------------------------


@pytest.mark.parametrize("name", GRADIENT)
def test_tuned_step_size_is_loaded_for_the_testbed(name):
    mem = memory_at([THETA0])
    p = make_learner(name, POLICY, np.random.default_rng(0)).propose(mem)
    entry = load_step_sizes()["lqr"][name]
    assert p.diagnostics["step_size"] == entry["alpha"] and p.diagnostics["step_size_tuned"] == 1.0
    assert entry["alpha"] in entry["grid"] and entry["criterion"] and entry["command"]


def test_untuned_testbed_falls_back_to_the_default_with_a_warning():
    mem = memory_at([THETA0])
    mem.testbed = "untuned"
    with pytest.warns(UserWarning, match="no tuned step size"):
        p = make_learner("gp", POLICY, np.random.default_rng(0)).propose(mem)
    assert p.diagnostics["step_size"] == DEFAULT_STEP_SIZE and p.diagnostics["step_size_tuned"] == 0.0


def test_non_finite_step_is_refused_and_clipping_works():
    mem = memory_at([THETA0])
    with pytest.raises(NonFiniteStepError), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        make_learner("gp", POLICY, np.random.default_rng(0), step_size=1e308).propose(mem)
    p = make_learner("gp", POLICY, np.random.default_rng(0), step_size=10.0, max_step_norm=0.1).propose(mem)
    assert p.diagnostics["clipped"] == 1.0
    assert np.linalg.norm(p.theta - THETA0) == pytest.approx(0.1)


@pytest.mark.parametrize("name", GRADIENT)
def test_incomplete_iteration_is_topped_up_first(name):
    mem = memory_at([THETA0], n_each=4)
    p = make_learner(name, POLICY, np.random.default_rng(0)).propose(mem)
    np.testing.assert_array_equal(p.theta, THETA0)
    assert p.n_trials == M - 4 and p.diagnostics["top_up"] == 1.0


# -- CMA-ES accounting ---------------------------------------------------------------------------


def test_cmaes_proposes_one_trial_per_candidate_one_generation_per_iteration():
    state = np.random.get_state()[1].copy()
    learner, mem, proposals = run("cmaes", budget=10 + 3 * M)
    assert all(p.n_trials == 1 for p in proposals)
    gens = [p.diagnostics["generation"] for p in proposals]
    assert gens == [0] * M + [1] * M + [2] * M + [3]
    assert [p.diagnostics["candidate"] for p in proposals[:M]] == list(range(M))
    assert len({p.theta.tobytes() for p in proposals}) == len(proposals)
    np.testing.assert_array_equal(np.random.get_state()[1], state)  # numpy's global rng untouched


def test_cmaes_hands_over_its_mean_not_a_candidate():
    learner, mem, proposals = run("cmaes", budget=10 + 3 * M + 4)  # mid-generation: 4 candidates of the 4th run
    rec = learner.recommend(mem)
    assert learner.generation == 3
    np.testing.assert_array_equal(rec.theta, learner.mean)
    assert not any(np.array_equal(rec.theta, p.theta) for p in proposals)
    # a fresh learner on the same memory (a resumed run) hands over the same policy
    fresh = make_learner("cmaes", POLICY, np.random.default_rng(100))
    np.testing.assert_array_equal(fresh.recommend(mem).theta, rec.theta)


def test_cmaes_tells_on_trials_per_candidate():
    learner, mem, proposals = run("cmaes", budget=10 + 2 * M, trials_per_candidate=2)
    assert all(p.n_trials == 2 for p in proposals)
    assert learner.config.popsize == 5 and learner.generation == 2


# -- determinism and resume ---------------------------------------------------------------------


@pytest.mark.parametrize("name", ["ours", "ps", "gp", "isgp", "reinforce", "cmaes"])
def test_same_seed_same_proposals(name):
    _, _, a = run(name, seed=5, budget=60)
    _, _, b = run(name, seed=5, budget=60)
    assert len(a) == len(b)
    for p, q in zip(a, b):
        np.testing.assert_array_equal(p.theta, q.theta)
        assert p.n_trials == q.n_trials


@pytest.mark.parametrize("name", ["ours", "ours-m", "gp", "isgp", "reinforce", "cmaes"])
def test_resumed_learner_proposes_what_the_uninterrupted_run_would(name):
    learner, mem, proposals = run(name, seed=2, budget=75)  # cmaes: mid-generation
    restored = TrialMemory("lqr", 2)
    restored.extend(mem.trials)  # as if from a bag
    fresh = make_learner(name, POLICY, np.random.default_rng(2 + 100))
    p, q = proposals[-1], fresh.propose(restored)
    np.testing.assert_allclose(q.theta, p.theta, rtol=1e-12, atol=1e-12)
    assert q.n_trials == p.n_trials
    if name == "cmaes":
        np.testing.assert_array_equal(q.theta, p.theta)
        # and the original learner, handed a different memory object, replays to the same point
        np.testing.assert_array_equal(learner.propose(restored).theta, p.theta)


# -- configurations -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_config_fields_are_documented_scalars_with_defaults(name):
    fields = config_fields(name)
    assert fields["trials_per_iteration"].default == 10
    config = spec_for(name).config
    source = "".join(inspect.getsource(c) for c in config.__mro__ if dataclasses.is_dataclass(c))
    for f in fields.values():
        assert f.default is not dataclasses.MISSING, f.name
        assert isinstance(f.default, (int, float, str, bool)), f.name
        assert f"#: " in source.split(f"    {f.name}:")[0].rstrip().splitlines()[-1], f"{name}.{f.name} lacks a #: doc comment"


@pytest.mark.parametrize(
    "name,kwargs",
    [
        ("gp", dict(step_size=-1.0)),
        ("gp", dict(trials_per_iteration=0)),
        ("reinforce", dict(gamma=0.0)),
        ("isgp", dict(weighting="x")),
        ("isgp", dict(max_step_norm=-1.0)),
        ("cmaes", dict(sigma0=0.0)),
        ("cmaes", dict(trials_per_candidate=3)),
        ("cmaes", dict(trials_per_iteration=1)),
    ],
)
def test_bad_comparator_config_is_refused(name, kwargs):
    with pytest.raises(ValueError):
        make_config(name, **kwargs)
