"""Gymnasium environments as testbeds (issue 12): policies, episodes, the whole pipeline.

Known answers: the policies against scipy's densities, brute-force softmax and central
differences; the episodes against the same environment replayed with the recorded
actions; the pipeline against the in-process proposal and the offline one from the bag.
"""
import json

import numpy as np
import pytest
from scipy.stats import norm

gymnasium = pytest.importorskip("gymnasium")

from isps_ros import bag as bagmod  # noqa: E402
from isps_ros.cli import main as cli_main  # noqa: E402
from isps_ros.cli import offline  # noqa: E402
from isps_ros.runner import run_in_process  # noqa: E402
from isps_ros.testbeds import make
from isps_ros.testbeds import testbed_options as options_for  # noqa: E402
from isps_ros.testbeds.gym import GymGaussianPolicy, GymSoftmaxPolicy, load_entry_point  # noqa: E402


def _fd_grad(policy, theta, states, actions, h=1e-6):
    g = np.zeros(states.shape[:-1] + (theta.size,))
    for i in range(theta.size):
        e = np.zeros_like(theta)
        e[i] = h
        g[..., i] = (policy.log_prob(theta + e, states, actions) - policy.log_prob(theta - e, states, actions)) / (2 * h)
    return g


def test_gaussian_policy_density_gradient_and_batch():
    rng = np.random.default_rng(0)
    pol = GymGaussianPolicy(3, 2, obs_scale=[2.0, 1.0, 0.5])
    assert pol.param_names == ("K_a0_o0", "K_a0_o1", "K_a0_o2", "b_a0", "K_a1_o0", "K_a1_o1", "K_a1_o2", "b_a1",
                               "sigma_a0", "sigma_a1")
    theta = rng.normal(size=pol.n_params)
    theta[-2:] = [0.7, -1.3]  # sigma may be negative: the density uses sqrt(sigma^2 + 1e-6)
    S, A = rng.normal(size=(4, 5, 3)), rng.normal(size=(4, 5, 2))
    x = S / np.array([2.0, 1.0, 0.5])
    W = theta[:8].reshape(2, 4)
    mean = x @ W[:, :3].T + W[:, 3]
    sd = np.sqrt(theta[-2:] ** 2 + 1e-6)
    expected = norm.logpdf(A, mean, sd).sum(axis=-1)
    np.testing.assert_allclose(pol.log_prob(theta, S, A), expected, rtol=1e-12, atol=1e-12)
    thetas = rng.normal(size=(3, pol.n_params))
    batch = pol.log_prob(thetas, S, A)
    assert batch.shape == (3, 4, 5)
    for k in range(3):
        np.testing.assert_allclose(batch[k], pol.log_prob(thetas[k], S, A), rtol=1e-12, atol=1e-12)
    out = np.full((4, 5, pol.n_params), np.nan)
    g = pol.grad_log_prob(theta, S, A, out=out)
    assert g is out
    np.testing.assert_allclose(g, _fd_grad(pol, theta, S, A), rtol=1e-5, atol=1e-6)
    draw = pol.sampler(theta)
    u, lp = draw(S[:, 0], np.random.default_rng(1))
    np.testing.assert_allclose(lp, pol.log_prob(theta, S[:, :1], u[:, None])[:, 0], rtol=1e-12, atol=1e-12)


def test_softmax_policy_density_gradient_and_sampling():
    rng = np.random.default_rng(2)
    pol = GymSoftmaxPolicy(2, 3)
    assert pol.param_names == ("K_a1_o0", "K_a1_o1", "b_a1", "K_a2_o0", "K_a2_o1", "b_a2")
    theta = rng.normal(size=pol.n_params)
    S = rng.normal(size=(3, 4, 2))
    A = rng.integers(0, 3, size=(3, 4, 1)).astype(float)
    W = theta.reshape(2, 3)
    z = np.concatenate([np.zeros((3, 4, 1)), S @ W[:, :2].T + W[:, 2]], axis=-1)
    p = np.exp(z) / np.exp(z).sum(-1, keepdims=True)
    expected = np.log(np.take_along_axis(p, A.astype(int), axis=-1))[..., 0]
    np.testing.assert_allclose(pol.log_prob(theta, S, A), expected, rtol=1e-12, atol=1e-12)
    out = np.empty((3, 4, pol.n_params))
    assert pol.grad_log_prob(theta, S, A, out=out) is out
    np.testing.assert_allclose(out, _fd_grad(pol, theta, S, A), rtol=1e-5, atol=1e-7)
    # sampling: frequencies at one state match the probabilities, log-probs match log_prob
    s = np.repeat(S[:1, 0], 20000, axis=0)
    u, lp = pol.sampler(theta)(s, np.random.default_rng(3))
    freq = np.bincount(u[:, 0].astype(int), minlength=3) / len(u)
    np.testing.assert_allclose(freq, p[0, 0], atol=0.015)
    np.testing.assert_allclose(lp, np.log(p[0, 0])[u[:, 0].astype(int)], rtol=1e-12)
    with pytest.raises(ValueError, match="integers"):
        pol.log_prob(theta, S, A + 0.5)


def _replay(env_id, horizon, trial_seeds, actions, lengths, tb):
    """Rewards of the recorded actions in a fresh environment reset with the same seeds."""
    env = gymnasium.make(env_id, max_episode_steps=horizon)
    out = np.zeros((len(trial_seeds), horizon))
    ends = []
    for m, seed in enumerate(trial_seeds):
        env.reset(seed=seed)
        for t in range(lengths[m]):
            _, r, term, trunc, _ = env.step(tb.env_action(actions[m, t]))
            out[m, t] = r
        ends.append((term, trunc))
    return out, ends


@pytest.mark.parametrize("env_id,horizon", [("Pendulum-v1", 40), ("CartPole-v1", 60), ("InvertedPendulum-v5", 30)])
def test_episodes_replay_in_a_fresh_environment(env_id, horizon):
    tb = make(f"gym:{env_id}", gym_horizon=horizon)
    assert tb.horizon == horizon and tb.name == f"gym:{env_id}"
    low, high = tb.pool_box()
    theta = np.random.default_rng(0).uniform(low, high)
    roll = tb.rollout(theta, 4, np.random.default_rng(5))
    # the generator is shared by seeds and policy noise: rebuild each episode's seed in order
    rng = np.random.default_rng(5)
    draw = tb.policy.sampler(theta)
    seeds = []
    for m in range(4):
        seeds.append(int(rng.integers(0, 2**31 - 1)))
        for t in range(roll.lengths[m]):
            draw(roll.states[m, t][None], rng)
    rewards, ends = _replay(env_id, horizon, seeds, roll.actions, roll.lengths, tb)
    np.testing.assert_allclose(roll.rewards, rewards, rtol=0, atol=0)
    for m, (term, trunc) in enumerate(ends):
        T = roll.lengths[m]
        assert (term or trunc) or T == horizon
        assert trunc == (T == horizon and not term)
        assert np.all(roll.rewards[m, T:] == 0.0) and not roll.mask[m, T:].any()
    lp = tb.policy.trajectory_log_prob(theta, roll.states, roll.actions, roll.mask)
    np.testing.assert_allclose(lp, roll.log_probs, rtol=1e-12, atol=1e-12)
    again = tb.rollout(theta, 4, np.random.default_rng(5))
    np.testing.assert_array_equal(again.states, roll.states)
    if env_id == "Pendulum-v1":  # Box bounds: the draw is recorded, the environment gets it clipped
        assert tb.env_action(np.array([5.0]))[0] == 2.0
    if env_id == "CartPole-v1":  # +1 per step until termination, 0 after: return = episode length
        np.testing.assert_array_equal(roll.returns, roll.lengths)


def test_options_and_errors():
    with pytest.raises(ValueError, match="only gym:<id> testbeds"):
        options_for("lqr", {"gym_horizon": 5})
    with pytest.raises(ValueError, match="gymnasium.make"):
        make("gym:NoSuchEnv-v0")
    with pytest.raises(ValueError, match="entry point"):
        make("gym:Pendulum-v1", gym_policy="no_colon")
    with pytest.raises(ValueError, match="cannot import"):
        load_entry_point("no_such_module_xyz:Policy")
    with pytest.raises(ValueError, match="gym_obs_scale needs 1 or 3"):
        make("gym:Pendulum-v1", gym_obs_scale=[1.0, 2.0])
    tb = make("gym:Pendulum-v1", gym_pool_low=[-0.1], gym_pool_high=[0.1])
    low, high = tb.pool_box()
    assert low.tolist() == [-0.1] * 5 and high.tolist() == [0.1] * 5
    assert make("gym:CartPole-v1").horizon == 500


def test_user_policy_by_entry_point(tmp_path):
    opts = {"gym_policy": "gym_policies:ConstantGaussianPolicy", "gym_horizon": 30}
    tb = make("gym:Pendulum-v1", **opts)
    assert tb.policy.param_names == ("mu", "log_sigma") and tb.action_names == ("a0",)
    reports = run_in_process("gym:Pendulum-v1", "ours", iterations=3, trials_per_iteration=4, seed=0, sim_seed=1,
                             testbed_options=opts)
    assert len(reports) == 3 and reports[-1].next_theta.shape == (2,)
    with pytest.raises(ValueError, match="built-in policies only"):
        make("gym:Pendulum-v1", gym_obs_scale=[2.0], **opts)


@pytest.mark.parametrize("env_id,horizon", [("Pendulum-v1", 50), ("CartPole-v1", 100), ("InvertedPendulum-v5", 50)])
def test_pipeline_run_record_replay_offline(tmp_path, env_id, horizon):
    """In-process run -> bag (as the learner node records it) -> offline proposal = the session's."""
    name, opts = f"gym:{env_id}", {"gym_horizon": horizon}
    sessions = []
    reports = run_in_process(name, "ours", iterations=3, trials_per_iteration=5, seed=0, sim_seed=2,
                             testbed_options=opts, session_out=sessions)
    session = sessions[0]
    tb = session.testbed
    assert len(session.memory) == 15 and all(t.horizon == horizon for t in session.memory.trials)
    path = tmp_path / "run.mcap"
    with bagmod.BagWriter(path, name, testbed_options=session.run.testbed_options()) as bag:
        for t in session.memory.trials:
            bag.write_trial(t, "sim", tb.state_names, tb.action_names, tb.policy.param_names)
    c = bagmod.read_bag(path)
    assert c.testbed == name and c.testbed_options["gym_horizon"] == horizon and len(c.trials) == 15
    np.testing.assert_array_equal(c.trials[3].actions, session.memory.trials[3].actions)
    result = offline([str(path)], "ours")  # options from the bag
    np.testing.assert_allclose(result["theta"], reports[-1].next_theta, rtol=0, atol=1e-8)  # same optimum
    # the replayed memory warm-starts a run (the bag has no progress messages: iterations start at 1)
    more = run_in_process(name, "ours", iterations=2, trials_per_iteration=5, seed=0, sim_seed=3,
                          testbed_options=opts, replay=[str(path)])
    assert [r.total_trials for r in more] == [20, 25]


def test_ours_improves_on_cartpole():
    """Seeded: 6 iterations of 10 trials from pool policy 0 raise the mean return (episode length)."""
    reports = run_in_process("gym:CartPole-v1", "ours", iterations=6, trials_per_iteration=10, seed=0, sim_seed=0,
                             per_trial=False, testbed_options={"gym_horizon": 200})
    first, best = reports[0].mean_return, max(r.mean_return for r in reports[1:])
    assert best > 2 * first, [r.mean_return for r in reports]


def test_cli_gym_testbeds(tmp_path, capsys):
    assert cli_main(["evaluate", "--testbed", "gym:CartPole-v1", "--theta", "0", "0", "1", "1", "0", "--trials", "3",
                     "--json", "--gym-horizon", "50"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["trials"] == 3 and 0 < r["mean_return"] <= 50
    csv = tmp_path / "p.csv"
    assert cli_main(["experiment", "--testbed", "gym:Pendulum-v1", "--algorithm", "ours", "--iterations", "2",
                     "--trials-per-iteration", "3", "--gym-horizon", "20", "--csv", str(csv)]) == 0
    meta = json.loads(csv.with_suffix(".json").read_text())
    assert meta["testbed_options"]["gym_horizon"] == 20 and meta["param_names"][-1] == "sigma_a0"
    assert cli_main(["reproduce", "--testbed", "gym:Pendulum-v1", "--algorithm", "ours", "--initial-policy", "0",
                     "--iterations", "2", "--gym-horizon", "20", "--workers", "1", "--out", str(tmp_path / "g")]) == 0
    assert "gym:Pendulum-v1" in (tmp_path / "g" / "results.md").read_text()


@pytest.mark.filterwarnings("ignore:no tuned step size")
@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_every_registered_learner_runs_on_the_gym_policies(env_id):
    """The gym policies implement the Policy interface: every learner works on them unchanged."""
    from isps_ros.learners import ALGORITHMS

    n = len(make(f"gym:{env_id}").policy.param_names)
    for alg in ALGORITHMS:
        sessions = []
        reports = run_in_process(f"gym:{env_id}", alg, iterations=2, trials_per_iteration=4, seed=0, sim_seed=1,
                                 testbed_options={"gym_horizon": 30}, session_out=sessions)
        assert len(reports) == 2 and sessions[0].memory.n_trials == 8, alg
        theta = reports[-1].next_theta
        assert theta.shape == (n,) and np.all(np.isfinite(theta)), alg
