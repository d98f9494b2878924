from sb3_guider.ieqn import IEQN
from tests.cartpole import assert_learns_cartpole


def test_ieqn_learns_cartpole():
    # The hyperparameters of the IQN CartPole test, plus the mapper head
    assert_learns_cartpole(IEQN, threshold=200, mapper_arch=[64])
