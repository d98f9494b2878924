"""n-step returns through SB3's NStepReplayBuffer."""

import numpy as np
import torch as th
from stable_baselines3.common.buffers import NStepReplayBuffer

from sb3_guider import IQN


def test_n_step_returns_use_the_n_step_buffer_and_its_discounts():
    model = IQN("MlpPolicy", "CartPole-v1", n_steps=3, learning_starts=50, seed=0, policy_kwargs={"net_arch": [16]})
    assert isinstance(model.replay_buffer, NStepReplayBuffer) and model.replay_buffer.n_steps == 3
    model.learn(200)
    np.random.seed(0)  # noqa: NPY002  (SB3 buffers sample from the legacy global generator)
    batch = model.replay_buffer.sample(64)
    # Transitions far from an episode end bootstrap with gamma^3, those cut short by a termination with less.
    discounts = batch.discounts.flatten().numpy()
    assert np.isclose(discounts, model.gamma**3).any()
    assert np.all((discounts >= model.gamma**3 - 1e-6) & (discounts <= model.gamma + 1e-6))
    th.manual_seed(1)  # the same target fractions for both calls
    targets = model.target_quantiles(batch.next_observations, batch.rewards, batch.dones, batch.discounts)
    th.manual_seed(1)
    one_step = model.target_quantiles(batch.next_observations, batch.rewards, batch.dones, model.gamma)
    assert targets.shape == (64, model.n_tau_target)
    # The bootstrap term scales with the per-sample discount: (y - r) = discount / gamma * (y_1 - r) where not done.
    live = batch.dones.flatten() == 0
    ratio = batch.discounts[live] / model.gamma  # (n_live, 1)
    th.testing.assert_close(targets[live] - batch.rewards[live], ratio * (one_step[live] - batch.rewards[live]))
