"""Every estimate of U moves with the rewards as its mathematics says (issue 11).

Adding c to every per-step reward adds c * L to U(theta) (L reward steps); scaling the
rewards by a > 0 scales U.  A weighted-IS estimate, with or without any depth of
baseline, trajectory or per-decision, must do the same to rounding: it is a weighted
mean of the rewards whose correction term (the baseline) is fitted on rewards centred
at that mean (isps_ros/baselines.py).  Checked on real recorded trials, where the
uncentred fit was off by up to 2,100% (acrobot), and at thetas on and off the data.
"""
import dataclasses
import pathlib

import numpy as np
import pytest

from isps_ros import testbeds
from isps_ros.bag import read_bag
from isps_ros.estimators import ReturnEstimator
from isps_ros.learners import ALGORITHMS, make_config
from isps_ros.search import SearchConfig
from isps_ros.trial import Trial, TrialMemory

BAGS = pathlib.Path(__file__).resolve().parent.parent / "bags"

# every registered estimator (the search variants' estimator parts), and the other forms and depths
REGISTERED = sorted(
    {tuple(sorted(dataclasses.asdict(make_config(n).estimator_config()).items()))
     for n, spec in ALGORITHMS.items() if issubclass(spec.config, SearchConfig)}
)
EXTRA = [dict(estimate=e, baseline_depth=d, baseline_folds=f)
         for e in ("trajectory", "per_decision") for d in (0, 1, 2, 3) for f in (1, 3)]
EXTRA += [dict(estimate="per_decision", baseline_depth=d, baseline_folds=1, state_baseline=True, clip_sum_to_hull=c)
          for d in (0, 1, 2) for c in (False, True)]


def _memory(testbed, shift=0.0, scale=1.0):
    mem = TrialMemory(testbed=testbed)
    for t in read_bag(BAGS / f"{testbed}.mcap").trials:
        mem.add(dataclasses.replace(t, rewards=scale * np.asarray(t.rewards) + shift))
    return mem


def _thetas(testbed, mem):
    past = mem.policy_thetas
    rng = np.random.default_rng(0)
    off = past[-1] + 0.05 * np.abs(past[-1]).clip(0.2) * rng.standard_normal(past.shape[1])
    return np.vstack([past, off])


def _configs():
    out = [(f"registered{i}", dict(c)) for i, c in enumerate(REGISTERED)]
    out += [(f"{c['estimate']}-d{c['baseline_depth']}-f{c['baseline_folds']}"
             + ("-sb" if c.get("state_baseline") else "") + ("-cs" if c.get("clip_sum_to_hull") else ""), c)
            for c in EXTRA]
    return out


@pytest.mark.parametrize("testbed", ["lqr", "cartpole", "acrobot"])
@pytest.mark.parametrize("name, fields", _configs(), ids=[n for n, _ in _configs()])
def test_u_hat_is_shift_and_scale_equivariant(testbed, name, fields):
    from isps_ros.estimators import EstimatorConfig

    cfg = EstimatorConfig(**{k: v for k, v in fields.items() if k in EstimatorConfig.__dataclass_fields__})
    policy = testbeds.make(testbed).policy
    base = _memory(testbed)
    L = base.arrays().rewards.shape[1]
    assert all(t.horizon == L for t in base.trials), "the bag's trials share one horizon"
    thetas = _thetas(testbed, base)
    # U_hat at the thetas, and the estimate that ranks the search's starts (every past policy)
    values = lambda est: np.concatenate([est.evaluate(thetas).u_hat, est.rank_past_policies().u_hat])  # noqa: E731
    u0 = values(ReturnEstimator(policy, base, cfg))
    scale_of_u = np.maximum(1.0, np.abs(u0))
    for c in (-1.0, 1.0, 7.5):
        u = values(ReturnEstimator(policy, _memory(testbed, shift=c), cfg))
        np.testing.assert_allclose((u - c * L - u0) / scale_of_u, 0.0, atol=1e-9, err_msg=f"shift {c}")
    u = values(ReturnEstimator(policy, _memory(testbed, scale=3.0), cfg))
    np.testing.assert_allclose((u - 3.0 * u0) / scale_of_u, 0.0, atol=1e-9, err_msg="scale 3")


def test_registered_estimators_are_covered():
    # the ours/ps family spans trajectory and per-decision forms and baseline depths 0-2
    forms = {(dict(c)["estimate"], dict(c)["baseline_depth"]) for c in REGISTERED}
    assert {("trajectory", 1), ("per_decision", 0), ("per_decision", 1), ("per_decision", 2)} <= forms


@pytest.mark.parametrize("kind", ["recommend", "objective-worst", "objective-last"])
@pytest.mark.parametrize("testbed", ["cartpole", "acrobot"])
def test_the_coverage_counted_estimates_move_with_the_rewards_and_their_bound(monkeypatch, testbed, kind):
    # U_cov = c~ U_hat + (1 - c~) F: the final policy's covered bound and objective_coverage's objective, F = b L
    # with the step reward's lower bound b shifted and scaled as the rewards are, or (coverage_fill "last") the
    # last policy's mean return; both move as U does, and the final policy's standard error scales with it
    from isps_ros.learners import isps

    policy = testbeds.make(testbed).policy
    base = _memory(testbed)
    L = base.arrays().rewards.shape[1]
    thetas = _thetas(testbed, base)
    b = testbeds.step_reward_lower_bound(testbed)

    def bound(shift=0.0, scale=1.0):
        mem = _memory(testbed, shift=shift, scale=scale)
        monkeypatch.setattr(isps, "step_reward_lower_bound", lambda name: scale * b + shift)
        fields = {} if kind == "recommend" else dict(objective_coverage=True, coverage_fill=kind.split("-")[1])
        learner = isps.TrustRegionISPSLearner(policy, make_config("isps", **fields), np.random.default_rng(0))
        learner._prepare_search(mem)
        if kind == "recommend":
            return learner.covered_bound(mem, thetas)
        e = learner.search.estimator(mem).evaluate(thetas)
        return learner.search.value(e), e.se, e.coverage, e.u_hat

    u0, se0, c0, uh0 = bound()
    assert np.any(c0 < 1.0) and not np.allclose(u0, uh0), "some theta is off the data: the fill binds"
    scale_of_u = np.maximum(1.0, np.abs(u0))
    for c in (-1.0, 7.5):
        u, se, cov, _ = bound(shift=c)
        np.testing.assert_allclose((u - c * L - u0) / scale_of_u, 0.0, atol=1e-9, err_msg=f"shift {c}")
        np.testing.assert_allclose(cov, c0, rtol=1e-12)
    u, se, _, _ = bound(scale=3.0)
    np.testing.assert_allclose((u - 3.0 * u0) / scale_of_u, 0.0, atol=1e-9, err_msg="scale 3")
    np.testing.assert_allclose(se, 3.0 * se0, rtol=1e-9)
