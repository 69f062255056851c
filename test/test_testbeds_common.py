"""Properties every testbed shares: determinism, shapes, masks, log-densities and their gradients."""
import numpy as np
import pytest

from isps_ros.testbeds import TESTBEDS, make

# a theta per testbed, in the paper's parameterisation, for which trials are not trivial
THETAS = {
    "lqr": np.array([0.3, -0.5]),
    "cartpole": np.array([1.0, 2.0, 25.0, 4.0, 2.0]),
    "mountain_car": np.array([50.0, 0.2, 0.1]),
    "acrobot": np.array([0.5, -0.2, 0.1, 0.3, -0.4, 0.2, 0.1, -0.1, 0.3]),
}


def test_registry_names_and_unknown_name():
    assert TESTBEDS == tuple(THETAS)[: len(TESTBEDS)]
    with pytest.raises(ValueError, match="valid names: " + ", ".join(TESTBEDS)):
        make("pendulum")


@pytest.mark.parametrize("name", TESTBEDS)
def test_same_seed_same_trials_different_seed_different(name):
    tb = make(name)
    a = tb.rollout(THETAS[name], 6, np.random.default_rng(7))
    b = tb.rollout(THETAS[name], 6, np.random.default_rng(7))
    c = tb.rollout(THETAS[name], 6, np.random.default_rng(8))
    for field in ("states", "actions", "mask", "rewards", "log_probs"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.array_equal(a.states, c.states)


@pytest.mark.parametrize("name", TESTBEDS)
def test_rollout_shapes_and_behaviour_log_probs(name):
    tb = make(name)
    M, H = 5, tb.horizon
    r = tb.rollout(THETAS[name], M, np.random.default_rng(0))
    ds, du = len(tb.state_names), len(tb.action_names)
    assert r.states.shape == (M, H, ds) and r.actions.shape == (M, H, du)
    assert r.mask.shape == r.rewards.shape == r.log_probs.shape == (M, H)
    assert r.mask[:, 0].all()
    # the mask is a prefix: once off, it stays off
    assert np.all(np.diff(r.mask.astype(int), axis=1) <= 0)
    assert np.all(r.log_probs[~r.mask] == 0.0) and np.all(np.isfinite(r.rewards))
    assert np.all(r.returns >= tb.worst_return)
    # the behaviour log-probability stored by the rollout is the policy's own density
    lp = tb.policy.trajectory_log_prob(THETAS[name], r.states, r.actions, r.mask)
    np.testing.assert_allclose(lp, r.log_probs, rtol=1e-9, atol=1e-9)
    trials = r.to_trials(THETAS[name], name, "p0", [f"t{i}" for i in range(M)])
    assert [t.discounted_return() for t in trials] == pytest.approx(list(r.returns))


@pytest.mark.parametrize("name", TESTBEDS)
def test_grad_log_prob_matches_finite_differences(name):
    tb = make(name)
    theta = THETAS[name]
    r = tb.rollout(theta, 3, np.random.default_rng(2))
    g = tb.policy.grad_log_prob(theta, r.states, r.actions)
    assert g.shape == r.mask.shape + (theta.size,)
    h = 1e-6
    fd = np.empty_like(g)
    for j in range(theta.size):
        e = np.zeros_like(theta)
        e[j] = h * max(1.0, abs(theta[j]))
        fd[..., j] = (tb.policy.log_prob(theta + e, r.states, r.actions) - tb.policy.log_prob(theta - e, r.states, r.actions)) / (2 * e[j])
    m = r.mask
    np.testing.assert_allclose(g[m], fd[m], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", TESTBEDS)
def test_log_prob_batch_of_thetas_equals_one_at_a_time(name):
    tb = make(name)
    r = tb.rollout(THETAS[name], 3, np.random.default_rng(4))
    thetas = THETAS[name] + np.random.default_rng(5).normal(scale=0.1, size=(4, THETAS[name].size))
    lp = tb.policy.log_prob(thetas, r.states, r.actions)
    assert lp.shape == (4,) + r.mask.shape
    for k in range(4):
        np.testing.assert_allclose(lp[k], tb.policy.log_prob(thetas[k], r.states, r.actions), rtol=1e-12)


@pytest.mark.parametrize("name", ["cartpole", "acrobot"])
def test_feature_memo_serves_only_frozen_arrays(name):
    # the estimators evaluate the same stored states under many thetas; features of a frozen
    # (read-only, data-owning) array are memoised, any other array is recomputed every call
    import pickle

    tb = make(name)
    roll = tb.rollout(THETAS[name], 4, np.random.default_rng(3))
    pol, theta = tb.policy, THETAS[name]
    states = roll.states.copy()
    fresh = pol.log_prob(theta, states, roll.actions)
    states *= 1.01  # mutated in place: a writable array must not be served from a memo
    changed = pol.log_prob(theta, states, roll.actions)
    assert not np.allclose(changed, fresh)
    np.testing.assert_array_equal(changed, type(pol)().log_prob(theta, states.copy(), roll.actions))
    frozen = states.copy()
    frozen.setflags(write=False)
    for _ in range(2):  # second call: from the memo
        np.testing.assert_array_equal(pol.log_prob(theta, frozen, roll.actions), changed)
        np.testing.assert_array_equal(pol.grad_log_prob(theta, frozen, roll.actions),
                                      type(pol)().grad_log_prob(theta, states, roll.actions))
    assert any(ref is frozen for ref, *_ in pol._memo)
    view = frozen[1:]  # read-only but not owning its data: not memoised
    pol.log_prob(theta, view, roll.actions[1:])
    assert not any(ref is view for ref, *_ in pol._memo)
    assert "_memo" not in pickle.loads(pickle.dumps(pol)).__dict__


@pytest.mark.parametrize("name", TESTBEDS)
def test_grad_log_prob_writes_into_out(name):
    tb = make(name)
    roll = tb.rollout(THETAS[name], 3, np.random.default_rng(4))
    want = tb.policy.grad_log_prob(THETAS[name], roll.states, roll.actions)
    buf = np.full(want.shape, np.nan)
    got = tb.policy.grad_log_prob(THETAS[name], roll.states, roll.actions, out=buf)
    assert got is buf
    np.testing.assert_array_equal(buf, want)


@pytest.mark.parametrize("name", TESTBEDS)
def test_return_upper_bound_bounds_every_reward_and_needs_no_instance(name):
    from isps_ros.testbeds import return_upper_bound
    from isps_ros.testbeds.pool import initial_policy_pool

    bound = return_upper_bound(name)
    assert bound == make(name).return_upper_bound == 0.0
    rng = np.random.default_rng(3)
    for theta in [THETAS[name], *initial_policy_pool(name, n=3, seed=1)]:
        ro = make(name).rollout(theta, 4, rng)
        assert np.all(ro.rewards[ro.mask] <= bound)  # so every return is <= bound
        assert np.all(ro.returns <= bound)
    assert return_upper_bound("gym:Pendulum-v1") is None and return_upper_bound(None) is None


@pytest.mark.parametrize("name, expected", [("lqr", None), ("cartpole", -2.0), ("mountain_car", -1.0),
                                            ("acrobot", -2.0)])
def test_step_reward_lower_bound_bounds_every_reward_and_is_reached(name, expected):
    from isps_ros.testbeds import step_reward_lower_bound
    from isps_ros.testbeds.pool import initial_policy_pool

    assert step_reward_lower_bound(name) == make(name).step_reward_lower_bound == expected
    assert step_reward_lower_bound("gym:Pendulum-v1") is None and step_reward_lower_bound(None) is None
    if expected is None:  # LQR: the quadratic cost is unbounded
        return
    rng = np.random.default_rng(4)
    rewards = np.concatenate([make(name).rollout(theta, 4, rng).rewards.ravel()
                              for theta in [THETAS[name], *initial_policy_pool(name, n=4, seed=2)]])
    assert np.all(rewards >= expected)
    assert np.any(rewards == expected)  # the bound is tight: a failing (or, mountain car, searching) step earns it
