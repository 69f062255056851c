"""A small user policy class for the ``gym_policy`` entry point test (``gym_policies:ConstantGaussianPolicy``)."""
import numpy as np

from isps_ros.policies import LOG_2PI, Policy, as_theta_batch, store


class ConstantGaussianPolicy(Policy):
    """u ~ N(mu, exp(log_sigma)^2), whatever the observation; theta = (mu, log_sigma), for a 1-D Box action."""

    action_dim = 1
    n_params = 2
    param_names = ("mu", "log_sigma")

    def __init__(self, observation_space, action_space):
        import gymnasium

        self.state_dim = int(gymnasium.spaces.flatdim(observation_space))
        assert action_space.shape == (1,)

    def log_prob(self, theta, states, actions):
        batch, single = as_theta_batch(theta, 2)
        mu, ls = batch[:, 0, None, None], batch[:, 1, None, None]
        z = (actions[None, ..., 0] - mu) / np.exp(ls)
        lp = -0.5 * z * z - ls - 0.5 * LOG_2PI
        return lp[0] if single else lp

    def grad_log_prob(self, theta, states, actions, out=None):
        mu, ls = as_theta_batch(theta, 2)[0][0]
        z = (actions[..., 0] - mu) / np.exp(ls)
        return store(np.stack([z / np.exp(ls), z * z - 1.0], axis=-1), out)

    def sample(self, theta, states, rng):
        mu, ls = as_theta_batch(theta, 2)[0][0]
        e = rng.standard_normal(states.shape[0])
        return (mu + np.exp(ls) * e)[:, None], -0.5 * e * e - ls - 0.5 * LOG_2PI

    def pool_box(self, action_low=None, action_high=None):
        return np.array([-1.0, -1.0]), np.array([1.0, 0.0])
