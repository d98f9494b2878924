"""Ada-IQN and function adapters, with the cases of algorithms.md §2."""

import numpy as np
import pytest

from guider_envs import Situation
from sb3_guider.common.risk import RiskAdapter
from sb3_guider.common.risk_adapters import AdaRisk, FunctionRisk


def obs_with(obstacles=(), robots=()):
    obs = np.zeros(39, dtype=np.float32)
    obs[0:2] = [20.0, 0.0]
    for i, (x, y, r) in enumerate(obstacles):
        obs[4 + 3 * i : 7 + 3 * i] = [x, y, r]
    for i, (x, y, vx, vy) in enumerate(robots):
        obs[19 + 4 * i : 23 + 4 * i] = [x, y, vx, vy]
    return obs


def test_ada_cases_of_algorithms_md_section_2():
    ada = AdaRisk()
    batch = np.stack(
        [
            obs_with(),  # nothing sensed: 1
            obs_with(obstacles=[(5, 0, 1)]),  # d = 3.2
            obs_with(robots=[(0, 7, 0, 0)]),  # d = 5.4
            obs_with(obstacles=[(5, 0, 1)], robots=[(0, 7, 0, 0)]),  # the minimum wins
            obs_with(obstacles=[(13.8, 0, 1)]),  # 12 m clearance
            obs_with(obstacles=[(0, 0, 1)]),  # a zero-padded slot with r != 0 is ignored
        ]
    )
    np.testing.assert_allclose(ada.alpha(batch), [1.0, 0.32, 0.54, 0.32, 1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(ada.alpha(batch), ada.alpha(batch))  # no state between calls
    assert isinstance(ada, RiskAdapter)


def test_ada_clamps_at_contact_and_validates():
    assert AdaRisk().alpha(obs_with(obstacles=[(1.5, 0, 1)])[None])[0] == pytest.approx(1e-3)
    with pytest.raises(ValueError, match="threshold"):
        AdaRisk(threshold=0)
    with pytest.raises(TypeError, match="Dict"):
        AdaRisk().alpha({"obs": np.zeros((1, 39))})


def test_function_risk_calls_the_function_on_active_slots_only():
    calls = []

    def risk_alpha(s: Situation) -> float:
        calls.append(s)
        return 0.1 if s.obstacles and s.obstacles[0].clearance < 5 else 2.0

    adapter = FunctionRisk(risk_alpha)
    batch = np.stack([obs_with(obstacles=[(5, 0, 1)]), np.zeros(39, dtype=np.float32), obs_with()])
    np.testing.assert_allclose(adapter.alpha(batch), [0.1, 1.0, 1.0])  # 2.0 is clipped, the inactive slot skipped
    assert len(calls) == 2


def test_function_risk_rejects_non_finite_output_and_untrusted_files(tmp_path):
    with pytest.raises(ValueError, match="nan"):
        FunctionRisk(lambda s: float("nan")).alpha(obs_with()[None])
    path = tmp_path / "policy.py"
    path.write_text("def risk_alpha(s):\n    return min(1.0, s.goal_distance / math.e / 10)\n")
    with pytest.raises(PermissionError, match="trusted"):
        FunctionRisk.from_file(path)
    adapter = FunctionRisk.from_file(path, trusted=True)
    assert adapter.alpha(obs_with()[None])[0] == pytest.approx(20 / np.e / 10, rel=1e-6)
    with pytest.raises(ValueError, match="no function"):
        FunctionRisk.from_file(path, name="other", trusted=True)
