"""Ada-IQN and function adapters, with the cases of algorithms.md §2."""

import math
import time
import warnings

import numpy as np
import pytest

from guider_envs import Situation
from sb3_guider.common.risk import RiskAdapter
from sb3_guider.common.risk_adapters import AdaRisk, ARTRisk
from sb3_guider.evolution.risk import FALLBACK_RULE, FunctionRisk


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
        return 0.1 if s.obstacles and s.obstacles[0].clearance < 5 else 0.0

    adapter = FunctionRisk(risk_alpha)
    batch = np.stack([obs_with(obstacles=[(5, 0, 1)]), np.zeros(39, dtype=np.float32), obs_with()])
    np.testing.assert_allclose(adapter.alpha(batch), [0.1, 1.0, 1e-3])  # 0 is raised to min_alpha, inactive skipped
    assert len(calls) == 2
    assert adapter.failures == {}


def test_deployed_programs_decode_what_they_read():
    from sb3_guider.evolution.risk import deploy_unchecked

    batch = np.stack([obs_with(obstacles=[(5, 0, 1)]), obs_with(), obs_with(robots=[(0, 7, 0, 0)])])
    batch[1] = 0.0  # an inactive slot
    constant = deploy_unchecked("def risk_alpha(s):\n    return 0.4\n")
    reader = deploy_unchecked("def risk_alpha(s):\n    return min(1.0, s.goal_distance / 100.0 + len(s.obstacles) / 10.0)\n")
    assert not constant.reads_situation and reader.reads_situation
    np.testing.assert_allclose(constant.alpha(batch), [0.4, 1.0, 0.4], atol=1e-6)
    np.testing.assert_allclose(reader.alpha(batch), [0.3, 1.0, 0.2], atol=1e-6)  # each slot its own situation
    seen = []
    spy = FunctionRisk(lambda s: seen.append(s) or 0.5, reads_situation=False)
    spy.alpha(batch)
    assert len(seen) == 2 and seen[0] is seen[1]  # one decoded situation for the batch's active slots


GARBAGE = {
    "raised": lambda s: math.log(-1.0),
    "non-finite": lambda s: float("nan"),
    "out-of-range": lambda s: 2.0,
    "output-type": lambda s: "0.5",
}


@pytest.mark.parametrize("kind", sorted(GARBAGE))
def test_function_risk_falls_back_to_the_named_rule_and_warns_once(kind):
    adapter = FunctionRisk(GARBAGE[kind])
    batch = np.stack([obs_with(obstacles=[(5, 0, 1)]), obs_with()])  # Ada: 0.32 and 1.0
    with pytest.warns(RuntimeWarning, match=f"{kind}.*{FALLBACK_RULE}"):
        first = adapter.alpha(batch)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # said once: the second call is silent
        second = adapter.alpha(batch)
    np.testing.assert_allclose(first, [0.32, 1.0], atol=1e-6)
    np.testing.assert_allclose(second, first)
    assert adapter.failures == {kind: 4}


def test_function_risk_interrupts_an_overrun_and_stops_calling():
    calls = []

    def slow(s):
        calls.append(1)
        t = 0
        for i in range(10**8):  # seconds of pure Python: interrupted at the budget
            t += i
        return 0.5

    adapter = FunctionRisk(slow, max_call_seconds=0.05)
    start = time.perf_counter()
    with pytest.warns(RuntimeWarning, match="overrun"):
        alphas = adapter.alpha(np.stack([obs_with(obstacles=[(5, 0, 1)]), obs_with()]))
    assert time.perf_counter() - start < 2.0
    np.testing.assert_allclose(alphas, [0.32, 1.0], atol=1e-6)
    assert adapter.disabled and len(calls) == 1  # the second slot no longer calls it
    np.testing.assert_allclose(adapter.alpha(obs_with()[None]), [1.0])
    assert len(calls) == 1


def test_function_risk_rich_situations_track_the_water_speed_and_read_quantiles():
    seen = []

    def risk_alpha(s):
        seen.append(s)
        return 0.5

    adapter = FunctionRisk(risk_alpha, needs_quantiles=True)
    obs = obs_with(robots=[(10, 0, -1, 0)])
    obs[2:4] = [1.5, 0.0]
    adapter.reset(np.ones(1, dtype=bool))
    quantiles = np.tile(np.linspace(-10, 10, 32)[:, None], (1, 9))  # (n_tau, n_actions)
    quantiles[:, 4] *= 2  # action 4: twice the spread, and the same mean
    adapter.alpha(obs[None], quantiles[None])
    s = seen[-1]
    assert s.water_speed == pytest.approx(1.5) and s.current_speed == pytest.approx(0.0)
    assert s.ttc_robot == pytest.approx((10 - 1.6) / 2.5)  # closing at 2.5 m/s from 8.4 m
    assert s.uncertainty == pytest.approx(2 * (np.mean(np.linspace(-10, 10, 32)[-3:]) * 2))
    adapter.observe_actions(obs[None], np.array([8]), lambda taus: None)  # full throttle: u grows
    adapter.alpha(obs[None], quantiles[None])
    assert seen[-1].water_speed > 1.5
    assert seen[-1].current_x == pytest.approx(1.5 - seen[-1].water_speed)


def test_a_program_that_reads_only_the_quantile_fields_gets_each_slots_own_values():
    """The one-view batch path (a U(s) rule) gives every slot the levels the full per-slot views give."""
    from sb3_guider.evolution.risk import deploy_unchecked

    source = "def risk_alpha(s):\n    return max(0.0, min(1.0, 1.0 - s.uncertainty / 100.0 + s.quantile_spread / 1000.0))\n"
    fast = deploy_unchecked(source)
    full = deploy_unchecked(source, fields=None)
    assert fast.fields == {"uncertainty", "quantile_spread"} and fast.needs_quantiles
    obs = np.stack([obs_with(robots=[(10, 0, -1, 0)]), np.zeros(39, np.float32), obs_with(obstacles=[(5, 0, 1)]), obs_with()])
    grid = np.linspace(-1.0, 1.0, 32)[:, None]  # (n_tau, 1)
    quantiles = np.stack([np.tile(grid * width, (1, 9)) for width in (10.0, 99.0, 25.0, 60.0)])  # (4, n_tau, n_actions)
    quantiles[3, :, 2] *= 1.5  # the widest action of slot 3 is not its best
    alphas = fast.alpha(obs, quantiles)
    np.testing.assert_array_equal(alphas, full.alpha(obs, quantiles))
    assert alphas[1] == 1.0  # the inactive slot
    assert len(set(alphas[[0, 2, 3]].tolist())) == 3  # its own U(s) per slot, not the first slot's


def test_function_risk_validates_untrusted_files(tmp_path):
    path = tmp_path / "policy.py"
    path.write_text("def risk_alpha(s):\n    return min(1.0, s.goal_distance / math.e / 10)\n")
    adapter = FunctionRisk.from_file(path)  # untrusted: validated in the sandbox, then compiled restricted
    assert adapter.alpha(obs_with()[None])[0] == pytest.approx(20 / np.e / 10, rel=1e-6)
    hostile = tmp_path / "hostile.py"
    hostile.write_text("import os\ndef risk_alpha(s):\n    return 1.0\n")
    with pytest.raises(ValueError, match="import"):
        FunctionRisk.from_file(hostile)
    trusted = FunctionRisk.from_file(hostile, trusted=True)  # your own file runs as plain Python
    assert trusted.alpha(obs_with()[None])[0] == 1.0
    with pytest.raises(ValueError, match="no function"):
        FunctionRisk.from_file(path, name="other", trusted=True)


def run_art(tcvs, **kwargs):
    art = ARTRisk(**kwargs)
    art.reset(np.ones(1, dtype=bool))
    alphas = []
    for tcv in tcvs:
        art.update(np.array([tcv]))
        alphas.append(float(art.current_alpha()[0]))
    return alphas


def test_art_initial_alpha_and_limits():
    art = ARTRisk()
    art.reset(np.ones(2, dtype=bool))
    np.testing.assert_allclose(art.alpha(np.zeros((2, 39))), [0.99777] * 2, atol=1e-5)
    art._weights[:] = [[50.0, -50.0], [-50.0, 50.0]]
    np.testing.assert_allclose(art.current_alpha(), [0.1, 1.0], atol=1e-6)


def test_art_tcv_of_constant_and_linear_quantiles():
    fractions = ARTRisk.TCV_FRACTIONS
    assert ARTRisk.tail_variance(np.full(8, 3.0)) == 0.0
    c = 7.0
    assert ARTRisk.tail_variance(c * fractions + 2.0) == pytest.approx(c**2 * 140 / 8192)


def test_art_regression_sequences_of_algorithms_md_section_3():
    expected = [0.9978, 0.9951, 0.9910, 0.9848, 0.9753, 0.9636, 0.9542, 0.9468, 0.9426, 0.9426, 0.9426, 0.9426]
    np.testing.assert_allclose(run_art([0.1] * 12), expected, atol=5e-5)
    np.testing.assert_allclose(run_art([1.0] * 4), [0.9978, 0.2073, 0.1003, 0.1000], atol=5e-5)
    falling = run_art([0.1] * 6 + [0.05] * 6)
    assert max(falling[7:]) > falling[6]  # less uncertainty: the forecaster turns back towards risk-neutral


def test_art_keeps_independent_state_per_slot_and_resets_per_episode():
    art = ARTRisk()
    art.reset(np.ones(2, dtype=bool))
    for _ in range(3):
        art.update(np.array([1.0, 0.0]))
    a = art.current_alpha()
    assert a[0] < 0.2 and a[1] == pytest.approx(0.99777, abs=1e-5)
    art.reset(np.array([True, False]))
    assert art.current_alpha()[0] == pytest.approx(0.99777, abs=1e-5)


def test_art_options_and_validation():
    assert run_art([1.0] * 3, warmup_steps=2) == pytest.approx([0.99777] * 3, abs=1e-5)
    normalized = run_art([1.0] * 6, normalize_feedback=True)
    assert min(normalized) > 0.5  # the z-scored feedback does not collapse alpha on a constant TCV
    with pytest.raises(ValueError, match="arms"):
        ARTRisk(arms=(0.0, 1.0))
    with pytest.raises(ValueError, match="window"):
        ARTRisk(window=0)


def test_art_drives_an_iqn_policy_through_predict():
    from guider_envs import ScenarioConfig
    from sb3_guider import IQN, MultiRobotVecEnv

    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=1, seed=0)
    art = ARTRisk()
    model = IQN("MlpPolicy", venv, risk_adapter=art, learning_starts=10_000, seed=0, policy_kwargs={"net_arch": [16]})
    obs = venv.reset()
    model.predict(obs, episode_start=np.ones(3, dtype=bool), deterministic=True)
    assert art._steps.tolist() == [1, 1, 1]
    model.predict(obs, deterministic=True)
    assert art._steps.tolist() == [2, 2, 2]
    assert not np.allclose(art.current_alpha(), 0.99777)  # the forecaster moved
