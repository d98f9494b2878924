import math

import numpy as np
import pytest
from sb3_contrib import QRDQN
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from guider_envs import ScenarioConfig, paper_curriculum
from sb3_guider import MultiRobotReplayBuffer, MultiRobotVecEnv, make_multi_robot_vec_env
from tests.envs.helpers import make_scenario

KEEP = 4


def two_robot_venv(**kwargs):
    venv = MultiRobotVecEnv(
        "terrestrial", ScenarioConfig(n_robots=2, n_obstacles=0, n_vortices=0, min_start_goal=10), **kwargs
    )
    venv.reset()
    # Robot 0 arrives in the first step; robot 1 drives away from its far goal.
    venv.world.load_scenario(0, make_scenario([[20, 20], [30, 30]], [[22.4, 20], [5, 5]], [0.0, math.pi / 4], [1.0, 0.0]))
    return venv


def test_finishing_robot_reports_done_once_then_sits_inactive():
    venv = two_robot_venv(max_steps=5)
    expected_terminal = venv.world.observe()[0, 0]  # not used for equality: the robot moves first
    obs, rewards, dones, infos = venv.step(np.array([KEEP, KEEP]))
    assert dones.tolist() == [True, False]
    assert infos[0]["is_success"] and not infos[0]["collided"] and not infos[0]["TimeLimit.truncated"]
    assert infos[0]["active"] and infos[1]["active"]
    terminal = infos[0]["terminal_observation"]
    assert terminal.shape == (39,) and np.any(terminal != 0) and not np.array_equal(terminal, expected_terminal)
    assert np.linalg.norm(terminal[:2]) <= 2.0  # within the goal radius
    assert infos[0]["episode"]["l"] == 1 and infos[0]["episode"]["r"] == pytest.approx(rewards[0])
    assert np.all(obs[0] == 0)
    for _ in range(3):
        obs, rewards, dones, infos = venv.step(np.array([7, KEEP]))
        assert not dones[0] and not infos[0]["active"] and rewards[0] == 0.0 and np.all(obs[0] == 0)
        assert infos[1]["active"] and not dones[1]
    # Step 5 hits the cap: robot 1 is truncated, the world resets, both slots start a new episode.
    obs, rewards, dones, infos = venv.step(np.array([KEEP, KEEP]))
    assert dones.tolist() == [False, True]
    assert infos[1]["TimeLimit.truncated"] and not infos[1]["is_success"] and "terminal_observation" in infos[1]
    assert np.any(obs != 0, axis=1).all()
    assert venv.world.active.all() and venv.world.steps[0] == 0
    assert venv.reset_infos[0] == {"active": True}


def test_padding_slots_and_joint_steps():
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_slots=8, seed=0)
    obs = venv.reset()
    assert venv.num_envs == 8 and venv.n_worlds == 2 and venv.n_used_slots == 6
    assert np.all(obs[6:] == 0)
    obs, _rewards, dones, infos = venv.step(np.zeros(8, dtype=int))
    assert not infos[6]["active"] and not dones[6:].any() and np.all(obs[6:] == 0)
    assert venv.joint_steps == 2
    assert venv.worlds_of([0, 3, 7]) == [0, 1, -1]


def test_seeding_is_reproducible_and_vecenv_seed_overrides():
    def run(venv):
        venv.reset()
        rng = np.random.default_rng(0)
        return [venv.step(rng.integers(0, 9, venv.num_envs))[0] for _ in range(30)]

    a = run(MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=3, seed=1))
    b = run(MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=3, seed=1))
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=False))
    c_env = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=3, seed=2)
    c_env.seed(1)
    d_env = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=3, seed=3)
    d_env.seed(1)
    assert all(np.array_equal(x, y) for x, y in zip(run(c_env), run(d_env), strict=False))
    assert not all(np.array_equal(x, y) for x, y in zip(a, run(c_env), strict=False))


def test_curriculum_stage_change_truncates_and_repacks():
    venv = MultiRobotVecEnv(curriculum=paper_curriculum(stage_steps=30), n_slots=21, seed=0)
    venv.reset()
    assert (venv.n_worlds, venv.n_robots) == (7, 3)
    for _ in range(4):  # 7 worlds: 28 joint steps
        obs, _, dones, infos = venv.step(np.full(21, KEEP))
    active_before = venv.world.active.reshape(-1).copy()
    obs, _, dones, infos = venv.step(np.full(21, KEEP))  # 35 joint steps: stage 2
    assert (venv.n_worlds, venv.n_robots, venv.world.n_obstacles, venv.world.n_vortices) == (4, 5, 4, 4)
    assert venv.n_used_slots == 20
    assert dones[np.flatnonzero(active_before)].all()
    assert all(
        infos[s]["TimeLimit.truncated"] or infos[s]["collided"] or infos[s]["is_success"]
        for s in np.flatnonzero(active_before)
    )
    assert np.any(obs[:20] != 0, axis=1).all() and np.all(obs[20] == 0)


def test_attributes_methods_and_wrapping():
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_slots=7, seed=0)
    venv.reset()
    assert venv.get_attr("render_mode") == [None] * 7
    assert venv.get_attr("world_index", [0, 4, 6]) == [0, 1, None]
    assert venv.get_attr("max_steps", 0) == [1000]
    with pytest.raises(AttributeError, match="no attribute"):
        venv.get_attr("does_not_exist")
    frames = venv.env_method("render")  # a world-level call: once per world, broadcast to its slots
    assert frames[0] is frames[2] and frames[3] is frames[5] and frames[0] is not frames[3] and frames[6] is None
    assert frames[0].ndim == 3 and frames[0].dtype == np.uint8
    assert venv.env_is_wrapped(Monitor) == [True] * 7
    venv.set_attr("max_steps", 500)
    assert venv.max_steps == 500


def test_bad_arguments():
    with pytest.raises(ValueError, match="n_slots"):
        MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=5), n_slots=3)
    with pytest.raises(ValueError, match="not both"):
        MultiRobotVecEnv(n_slots=6, n_worlds=2)
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=1)
    venv.reset()
    with pytest.raises(ValueError, match="one per slot"):
        venv.step(np.zeros(5, dtype=int))


def test_make_from_gym_id():
    venv = make_multi_robot_vec_env("guider/Terrestrial-v0", n_worlds=2, n_robots=4, max_steps=50, seed=0)
    assert venv.num_envs == 8 and not venv.physics.currents and venv.max_steps == 50
    with pytest.raises(ValueError, match="not a guider"):
        make_multi_robot_vec_env("CartPole-v1")


def test_stock_qrdqn_trains_on_the_vec_env_and_stores_only_real_transitions():
    venv = MultiRobotVecEnv(
        scenario=ScenarioConfig(n_robots=3, n_obstacles=4, n_vortices=2, min_start_goal=30), n_slots=8, max_steps=60, seed=0
    )
    model = QRDQN(
        "MlpPolicy",
        venv,
        replay_buffer_class=MultiRobotReplayBuffer,
        learning_starts=200,
        buffer_size=20_000,
        policy_kwargs={"n_quantiles": 8, "net_arch": [32]},
        seed=0,
        device="cpu",
    )
    model.learn(1600)
    buffer = model.replay_buffer
    stored = buffer.pos if not buffer.full else buffer.buffer_size
    assert 0 < stored < model.num_timesteps  # padding slots (2 of 8) and finished robots were dropped
    assert not np.any(np.all(buffer.observations[:stored, 0] == 0, axis=-1))
    # evaluate_policy waits for an episode on every slot, so evaluate on a pool without padding slots.
    eval_venv = MultiRobotVecEnv(scenario=venv.world.scenario_config, n_worlds=2, max_steps=60, seed=1)
    rewards, lengths = evaluate_policy(model, eval_venv, n_eval_episodes=6, return_episode_rewards=True)
    assert len(rewards) == 6 and all(1 <= n <= 60 for n in lengths)


class CountingKeepPolicy:
    """A ``predict`` that keeps course and gives up after ``limit`` calls, so a hanging evaluation fails instead."""

    def __init__(self, limit: int = 3000) -> None:
        self.calls = 0
        self.limit = limit

    def predict(self, observations, state=None, episode_start=None, deterministic=True):
        self.calls += 1
        if self.calls > self.limit:
            raise RuntimeError(f"evaluate_policy still running after {self.limit} steps")
        return np.full(len(observations), KEEP), state


def test_evaluate_policy_refuses_a_pool_with_padding_instead_of_hanging():
    policy = CountingKeepPolicy()
    padded = MultiRobotVecEnv("maritime", n_slots=10, seed=1, scenario=ScenarioConfig(n_robots=3), max_steps=40)
    with pytest.raises(ValueError, match=r"padding slot never ends an episode.*GuiderEvalCallback"):
        evaluate_policy(policy, padded, n_eval_episodes=10)
    assert policy.calls == 0
    # Whole worlds still evaluate; outside evaluate_policy the padded pool resets and steps as before.
    whole = MultiRobotVecEnv("maritime", n_slots=9, seed=1, scenario=ScenarioConfig(n_robots=3), max_steps=40)
    rewards, _ = evaluate_policy(policy, whole, n_eval_episodes=9, return_episode_rewards=True)
    assert len(rewards) == 9
    assert padded.reset().shape == (10, 39) and padded.padding_stages() == [0] and whole.padding_stages() == []


@pytest.mark.filterwarnings("ignore:Training and eval env are not of the same type")
def test_eval_callback_on_the_curriculum_pool_refuses_instead_of_hanging():
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class StepLimit(VecEnvWrapper):
        def __init__(self, venv, limit=3000):
            super().__init__(venv)
            self.steps, self.limit = 0, limit

        def reset(self):
            return self.venv.reset()

        def step_wait(self):
            self.steps += 1
            if self.steps > self.limit:
                raise RuntimeError("the evaluation is still running")
            return self.venv.step_wait()

    # README's pool: 21 slots over the paper curriculum; stage 0 (3 robots) fills them, stage 1 (5 robots) pads one.
    train = MultiRobotVecEnv("maritime", curriculum=paper_curriculum(), n_slots=21, seed=0)
    assert MultiRobotVecEnv("maritime", curriculum=paper_curriculum(), n_slots=21).padding_stages() == [1]
    evaluation = StepLimit(MultiRobotVecEnv("maritime", curriculum=paper_curriculum(), n_slots=21, seed=1))
    evaluation.venv.joint_steps = 500_000  # in stage 1, where an unrefused evaluation would never end
    assert evaluation.venv.padding_stages() == [1]
    model = QRDQN("MlpPolicy", train, learning_starts=10_000, buffer_size=1000, seed=0)
    with pytest.raises(ValueError, match=r"padding at curriculum stage\(s\) \[1\] \(\[5\] robots\)"):
        model.learn(21 * 3, callback=EvalCallback(evaluation, eval_freq=1, n_eval_episodes=21, warn=False))
    assert evaluation.steps == 0
