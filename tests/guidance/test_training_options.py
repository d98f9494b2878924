"""PGM-IQN beyond the paper: the training-time collision veto, guided exploration and the additive mixing form."""

import numpy as np
import pytest
import torch as th

from guider_envs import ScenarioConfig
from sb3_guider import IQN, MultiRobotReplayBuffer, MultiRobotVecEnv
from sb3_guider.guidance import PGMConfig, PolicyGuidanceModel
from sb3_guider.guidance.callback import PGMGuidance
from sb3_guider.guidance.mixing import mix_q

from .test_callback import constant_pgm, make_model, stored_actions


def exploring_model(epsilon: float, seed: int = 0) -> IQN:
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=2), n_worlds=2, seed=seed)
    return IQN("MlpPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer, learning_starts=0,
               exploration_initial_eps=epsilon, exploration_final_eps=epsilon, train_freq=10_000,
               policy_kwargs={"net_arch": [32], "torso_arch": [32]}, seed=seed)  # fmt: skip


def safety_pgm(safe_action: int, recommended: int) -> PolicyGuidanceModel:
    """Recommends ``recommended``; its safety head flags every action but ``safe_action``."""
    pgm = PolicyGuidanceModel(PGMConfig(safety_head=True))
    base = constant_pgm(recommended)
    pgm.load_state_dict({**pgm.state_dict(), **{k: v for k, v in base.state_dict().items() if "head" in k}})
    with th.no_grad():
        last = pgm.safety_head[2]
        last.weight.zero_()
        last.bias.fill_(10.0)
        last.bias[safe_action] = -10.0
    return pgm


def test_additive_mixing_lets_a_recommended_lowest_value_action_win():
    q = th.tensor([[5.0, 1.0, 3.0]])
    prior = th.tensor([[0.0, 1.0, 0.0]])
    assert mix_q(q, prior, 1.0, "sign_safe").argmax().item() == 0  # (Q - min Q) = 0: no weight at all
    assert mix_q(q, prior, 1.0, "additive").argmax().item() == 1
    assert mix_q(q, prior, 0.1, "additive").argmax().item() == 0  # far below the agent's choice at a small lambda
    with pytest.raises(ValueError, match="mode"):
        mix_q(q, prior, 1.0, "product")  # type: ignore[arg-type]


def test_training_veto_executes_and_stores_only_safe_actions_even_when_exploring():
    model = exploring_model(0.5)  # half of the actions are random
    guidance = PGMGuidance(safety_pgm(safe_action=2, recommended=7), percentile=0.0, min_history=1, veto_threshold=0.5)
    model.learn(300, callback=guidance)
    assert np.all(stored_actions(model) == 2)
    assert model.exploration_hook is None  # removed after learn()


def test_guided_exploration_draws_random_actions_from_the_prior():
    uniform = exploring_model(1.0)
    uniform.learn(400)
    guided = exploring_model(1.0)  # every action is an epsilon action
    guidance = PGMGuidance(constant_pgm(3), percentile=0.0, min_history=1, lam_start=0.0, lam_end=0.0,
                           guided_exploration=True)  # fmt: skip
    guided.learn(400, callback=guidance)
    assert np.mean(stored_actions(uniform) == 3) < 0.2
    assert np.mean(stored_actions(guided) == 3) > 0.35


def test_veto_needs_a_safety_head():
    model = make_model()
    with pytest.raises(ValueError, match="safety head"):
        model.learn(50, callback=PGMGuidance(constant_pgm(1), veto_threshold=0.5))
    with pytest.raises(ValueError, match="veto_threshold"):
        PGMGuidance(constant_pgm(1), veto_threshold=1.5)
