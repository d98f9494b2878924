from sb3_guider.iqn import IQN
from tests.cartpole import assert_learns_cartpole


def test_iqn_learns_cartpole():
    assert_learns_cartpole(IQN, threshold=400)
