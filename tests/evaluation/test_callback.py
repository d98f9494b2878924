"""GuiderEvalCallback: TensorBoard keys of a guided training run, deterministic evaluations that leave the training
untouched, the curriculum-following scenarios, the best model, and argument checks."""

import csv
import io
import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from PIL import Image
from stable_baselines3 import DQN
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from guider_envs import ScenarioConfig, paper_curriculum
from sb3_guider import IEQN, IQN, ARTRisk, MultiRobotReplayBuffer, MultiRobotVecEnv
from sb3_guider.evaluation import GuiderEvalCallback, read_evaluations
from sb3_guider.evaluation.callback import BEST_INFO, BEST_MODEL, FIGURE_KEY, LOGGED_METRICS
from sb3_guider.evaluation.seeds import VALIDATION_BLOCK
from sb3_guider.guidance import PGMConfig, PolicyGuidanceModel
from sb3_guider.guidance.callback import PGMGuidance

SCENARIO = ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=2, min_start_goal=30.0)
SMALL_NET = {"net_arch": [32], "torso_arch": [32]}


def make_venv(seed: int = 0, **kwargs) -> MultiRobotVecEnv:
    kwargs.setdefault("scenario", SCENARIO)
    kwargs.setdefault("n_worlds", 2)
    return MultiRobotVecEnv(max_steps=60, seed=seed, **kwargs)


def make_iqn(venv, algo=IQN, **kwargs) -> IQN:
    kwargs = {"learning_starts": 300, "buffer_size": 10_000, "train_freq": 12, "policy_kwargs": SMALL_NET, **kwargs}
    return algo("MlpPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer, seed=0, device="cpu", **kwargs)


def without_timing(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k != "time_ms"}


def test_tensorboard_holds_sb3_guidance_rollout_and_eval_keys_and_the_figure(tmp_path):
    venv = make_venv()
    model = make_iqn(venv, log_uncertainty=True, tensorboard_log=str(tmp_path / "tb"))
    guidance = PGMGuidance(PolicyGuidanceModel(PGMConfig()), percentile=50.0, min_history=1)
    evaluation = GuiderEvalCallback(eval_freq=150, n_eval_episodes=2, max_steps=60, best_model_save_path=tmp_path / "best")
    model.learn(3000, callback=[guidance, evaluation], log_interval=1)  # 500 VecEnv steps of 6 slots

    (run,) = (tmp_path / "tb").iterdir()
    assert run.name == "PGM-IQN_1"  # a PGM-guided run is named apart from plain IQN runs
    events = EventAccumulator(str(run), size_guidance={"images": 0, "scalars": 0})
    events.Reload()
    scalars, images = set(events.Tags()["scalars"]), set(events.Tags()["images"])
    sb3_keys = {"rollout/exploration_rate", "rollout/ep_rew_mean", "rollout/ep_len_mean", "time/fps", "train/learning_rate"}
    iqn_keys = {"train/loss", "train/quantile_loss", "rollout/success_rate", "rollout/collision_rate", "rollout/alpha_mean",
                "rollout/uncertainty_mean"}  # fmt: skip
    guidance_keys = {"guidance/trigger_rate", "guidance/lambda", "guidance/threshold", "guidance/fine_share"}
    eval_keys = {*LOGGED_METRICS.values(), "eval/mean_return", "eval/fitness", "eval/best_fitness", "eval/robots"}
    for group in (sb3_keys, iqn_keys, guidance_keys, eval_keys | {"time/eval_seconds"}):
        assert group <= scalars, sorted(group - scalars)
    assert "train/n_updates" not in scalars  # IQN excludes it from TensorBoard

    # One evaluation every 150 VecEnv steps, logged at its num_timesteps (6 slots per VecEnv step)
    expected_steps = [150 * 6, 300 * 6, 450 * 6]
    for key in eval_keys:
        assert [e.step for e in events.Scalars(key)] == expected_steps, key
    for key in ("eval/tsr", "eval/isr", "eval/cr", "eval/timeout_rate"):
        assert all(0.0 <= e.value <= 1.0 for e in events.Scalars(key)), key
    # Every robot of an evaluation episode arrives, collides or times out
    last = {key: events.Scalars(key)[-1].value for key in ("eval/isr", "eval/cr", "eval/timeout_rate")}
    assert sum(last.values()) == pytest.approx(1.0, abs=1e-6)
    assert events.Scalars("eval/robots")[-1].value == 3
    logged = {metric: events.Scalars(key)[-1].value for metric, key in LOGGED_METRICS.items() if metric != "time_ms"}
    for metric, value in logged.items():
        expected = evaluation.last_metrics[metric]
        assert (math.isnan(value) and math.isnan(expected)) or value == pytest.approx(expected, rel=1e-6), metric

    assert FIGURE_KEY in images
    figures = events.Images(FIGURE_KEY)
    assert [e.step for e in figures] == expected_steps
    picture = Image.open(io.BytesIO(figures[-1].encoded_image_string))
    assert (picture.width, picture.height) == (400, 440)
    assert np.asarray(picture.convert("L")).std() > 10  # a drawing, not a blank canvas

    # The saved best model is the evaluated one: evaluating it again gives its recorded fitness
    info = json.loads((tmp_path / "best" / BEST_INFO).read_text())
    assert info["num_timesteps"] in expected_steps
    assert info["fitness"] == pytest.approx(max(e.value for e in events.Scalars("eval/fitness")), rel=1e-6)
    best = IQN.load(tmp_path / "best" / BEST_MODEL, env=venv)
    check = GuiderEvalCallback(n_eval_episodes=2, max_steps=60, render=False)
    check.init_callback(best)
    assert check.evaluate()["fitness"] == pytest.approx(info["fitness"])


@pytest.mark.parametrize("algo", [IQN, IEQN, DQN])
def test_evaluations_are_deterministic_and_use_the_validation_seeds(algo):
    venv = make_venv()
    if algo is DQN:  # any SB3 model with predict
        model = DQN("MlpPolicy", venv, learning_starts=0, train_freq=12, policy_kwargs={"net_arch": [32]}, seed=0)
    else:
        model = make_iqn(venv, algo=algo, learning_starts=0)
    model.learn(300)
    callback = GuiderEvalCallback(n_eval_episodes=3, max_steps=80, render=False)
    callback.init_callback(model)
    first = without_timing(callback.evaluate())
    first_steps = [r.steps for r in callback.last_records]
    assert first["robots"] == 9 and first["episodes"] == 3
    assert [r.scenario_seed for r in callback.last_records] == [VALIDATION_BLOCK + 3000 + i for i in range(3)]
    assert first["isr"] + first["cr"] + first["timeout"] == pytest.approx(1.0)
    second = without_timing(callback.evaluate())
    twin = GuiderEvalCallback(n_eval_episodes=3, max_steps=80, render=False)
    twin.init_callback(model)
    third = without_timing(twin.evaluate())
    assert second == pytest.approx(first, nan_ok=True) and third == pytest.approx(first, nan_ok=True)
    assert [r.steps for r in twin.last_records] == first_steps


def test_an_evaluation_leaves_the_training_acting_state_alone():
    venv = make_venv()
    adapter = ARTRisk()
    model = make_iqn(venv, learning_starts=0, risk_adapter=adapter)
    model.learn(120, callback=PGMGuidance(PolicyGuidanceModel(PGMConfig())))
    weights = adapter._weights.copy()  # per-slot forecaster state, sized to the 6 training slots
    hook = object()
    model.policy.q_value_hook = hook  # as during a PGM-guided rollout
    callback = GuiderEvalCallback(n_eval_episodes=2, max_steps=40, render=False)
    callback.init_callback(model)
    evaluated = callback.evaluate()
    assert model.policy.risk_adapter is adapter and model.policy.q_value_hook is hook
    assert adapter._n_slots == 6
    np.testing.assert_array_equal(adapter._weights, weights)
    assert without_timing(callback.evaluate()) == pytest.approx(without_timing(evaluated), nan_ok=True)


def test_training_with_evaluations_is_identical_to_training_without():
    runs = []
    for callback in (None, GuiderEvalCallback(eval_freq=20, n_eval_episodes=1, max_steps=40)):
        model = make_iqn(make_venv(), learning_starts=60, train_freq=6)
        model.learn(600, callback=callback)
        runs.append(model)
    plain, evaluated = runs
    assert evaluated.num_timesteps == plain.num_timesteps
    for a, b in zip(plain.policy.state_dict().values(), evaluated.policy.state_dict().values(), strict=True):
        assert th.equal(a, b)
    np.testing.assert_array_equal(plain.replay_buffer.actions, evaluated.replay_buffer.actions)


def test_the_evaluation_follows_the_curriculum_and_keeps_a_best_per_stage(tmp_path):
    # 21 slots: 7 worlds of 3 robots, then 4 of 5 (from joint step 200), then 3 of 7 (from 400)
    venv = MultiRobotVecEnv(curriculum=paper_curriculum(stage_steps=200), n_slots=21, max_steps=30, seed=0)
    model = IQN("MlpPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer, learning_starts=10**9,
                policy_kwargs=SMALL_NET, seed=0)  # fmt: skip
    model.set_logger(configure(str(tmp_path), ["csv"]))
    callback = GuiderEvalCallback(eval_freq=40, n_eval_episodes=1, max_steps=30, best_model_save_path=tmp_path / "best")
    model.learn(21 * 120, callback=callback)
    with open(tmp_path / "progress.csv") as f:
        rows = [row for row in csv.DictReader(f) if row.get("eval/robots")]
    # calls 40 / 80 / 120 are at joint steps 247 / 406 / 526
    assert [int(float(row["eval/robots"])) for row in rows] == [5, 7, 7]
    assert [int(row["time/total_timesteps"]) for row in rows] == [21 * 40, 21 * 80, 21 * 120]
    assert callback.last_records[0].scenario_seed == VALIDATION_BLOCK + 7000
    # A new stage starts a new best: the first 7-robot evaluation is the best of its stage whatever its fitness
    assert float(rows[1]["eval/best_fitness"]) == float(rows[1]["eval/fitness"])
    info = json.loads((tmp_path / "best" / BEST_INFO).read_text())
    assert info["scenario"]["n_robots"] == 7 and info["num_timesteps"] >= 21 * 80
    # A fixed scenario ignores the curriculum
    fixed = GuiderEvalCallback(scenario=SCENARIO, n_eval_episodes=1, max_steps=30, render=False)
    fixed.init_callback(model)
    fixed.evaluate()
    assert fixed.last_records[0].robots == 3 and fixed.current_scenario() == SCENARIO


def test_a_resumed_run_keeps_its_best_model(tmp_path):
    venv = make_venv()
    model = make_iqn(venv)
    model.learn(60)
    (tmp_path / BEST_INFO).write_text(
        json.dumps({"num_timesteps": 30, "fitness": 5.0, "scenario_key": repr(SCENARIO), "scenario": {}})
    )
    callback = GuiderEvalCallback(eval_freq=1, n_eval_episodes=1, max_steps=20, render=False, best_model_save_path=tmp_path)
    model.learn(6, callback=callback, reset_num_timesteps=False)
    assert callback.best_fitness == 5.0  # F <= 1 always: the stored best was not overwritten
    assert not (tmp_path / BEST_MODEL).exists()
    fresh = GuiderEvalCallback(eval_freq=1, n_eval_episodes=1, max_steps=20, render=False, best_model_save_path=tmp_path)
    make_iqn(venv).learn(6, callback=fresh)  # a new run in the same folder starts over
    assert fresh.best_fitness < 5.0 and (tmp_path / BEST_MODEL).exists()


def test_the_evaluation_csv_has_one_row_per_evaluation_and_a_resumed_run_drops_the_rows_after_its_checkpoint(tmp_path):
    venv = make_venv()
    model = make_iqn(venv)
    log = tmp_path / "evaluations.csv"
    callback = GuiderEvalCallback(eval_freq=2, n_eval_episodes=2, max_steps=20, render=False, log_path=log)
    model.learn(6 * venv.num_envs, callback=callback)
    rows = read_evaluations(log)
    assert [row["num_timesteps"] for row in rows] == [2 * venv.num_envs, 4 * venv.num_envs, 6 * venv.num_envs]
    last = callback.last_metrics
    assert rows[-1]["mean_return"] == pytest.approx(last["mean_return"], rel=1e-5)
    assert rows[-1]["tsr"] == pytest.approx(last["tsr"]) and rows[-1]["cr"] == pytest.approx(last["cr"])
    assert rows[-1]["robots"] == SCENARIO.n_robots and rows[-1]["episodes"] == 2
    assert rows[-1]["joint_steps"] == venv.joint_steps

    # A run resumed from the checkpoint at 4 VecEnv steps: the row written after it (6) goes, the others stay
    resumed = make_iqn(make_venv())
    resumed.num_timesteps = 4 * venv.num_envs
    again = GuiderEvalCallback(eval_freq=2, n_eval_episodes=2, max_steps=20, render=False, log_path=log)
    resumed.learn(2 * venv.num_envs, callback=again, reset_num_timesteps=False)
    assert [row["num_timesteps"] for row in read_evaluations(log)] == [2 * venv.num_envs, 4 * venv.num_envs, 6 * venv.num_envs]
    # A fresh run in the same place starts a new file
    make_iqn(make_venv()).learn(
        2 * venv.num_envs,
        callback=GuiderEvalCallback(eval_freq=2, n_eval_episodes=1, max_steps=20, render=False, log_path=log),
    )
    assert [row["num_timesteps"] for row in read_evaluations(log)] == [2 * venv.num_envs]

    log.write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="not an evaluation file"):
        read_evaluations(log)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"eval_freq": 0}, "eval_freq must be a positive integer"),
        ({"eval_freq": 2.5}, "eval_freq must be a positive integer"),
        ({"n_eval_episodes": 0}, "n_eval_episodes must be a positive integer"),
        ({"n_eval_episodes": 1001}, "at most 1000"),
        ({"max_steps": -1}, "max_steps must be a positive integer"),
        ({"scenario": {"n_robots": 3}}, "scenario must be a ScenarioConfig"),
        ({"world": "moon"}, "Unknown world 'moon'"),
    ],
)
def test_bad_arguments_are_refused_at_construction(kwargs, message):
    with pytest.raises(ValueError, match=message):
        GuiderEvalCallback(**kwargs)


def test_bad_set_ups_are_refused_before_training():
    model = make_iqn(make_venv())
    with pytest.raises(ValueError, match="without currents"):
        GuiderEvalCallback(world="terrestrial").init_callback(model)  # the default scenario of the venv has vortices
    impossible = ScenarioConfig(n_robots=12, n_obstacles=2, n_vortices=0, min_start_goal=200.0)
    with pytest.raises(ValueError, match="cannot be built"):
        GuiderEvalCallback(scenario=impossible).init_callback(model)
    with pytest.raises(RuntimeError, match="init_callback"):
        GuiderEvalCallback().evaluate()

    gym_env = DummyVecEnv([lambda: gym.make("CartPole-v1")])
    cartpole = DQN("MlpPolicy", gym_env, policy_kwargs={"net_arch": [8]})
    with pytest.raises(ValueError, match="not a MultiRobotVecEnv"):
        GuiderEvalCallback().init_callback(cartpole)
    with pytest.raises(ValueError, match="pass a fixed scenario"):
        GuiderEvalCallback(world="maritime").init_callback(cartpole)
    with pytest.raises(ValueError, match="9 discrete actions"):
        GuiderEvalCallback(world="maritime", scenario=SCENARIO).init_callback(cartpole)
