"""``GuiderExperimentManager``: rl-zoo3's ``ExperimentManager`` with the few hooks sb3_guider needs.

Everything else (reading and preprocessing the config, wrappers, callbacks, evaluation, saving, Optuna) is the zoo's
own code; each override calls the zoo's method and adds one thing:

- ``create_envs`` tells :class:`~sb3_guider.zoo.vec_env.ZooMultiRobotVecEnv` whether it builds the training env, the
  evaluation env or the ``--optimize`` probe (:func:`~sb3_guider.zoo.vec_env.env_role`);
- ``_preprocess_action_noise`` (the zoo's one hook that sees both the hyperparameters and the built env) makes
  :class:`~sb3_guider.MultiRobotReplayBuffer` the default buffer of off-policy algorithms on a guider env;
- ``objective`` lets the samplers merge into the config's ``policy_kwargs``
  (:func:`~sb3_guider.zoo.hyperparams_opt.base_policy_kwargs`), and ``load_trial`` / ``_preprocess_hyperparams`` /
  ``_save_config`` do the same for ``--trial-id``;
- ``read_hyperparameters`` applies ``--trial-id 0``, which the zoo tests for truth and so silently ignores;
- ``hyperparameters_optimization`` turns the missing-pandas ``ImportError`` of the end-of-study report into a
  message (the trials are done by then and live in ``--storage``).
"""

from __future__ import annotations

import warnings
from typing import Any

import optuna
from gymnasium import spaces
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.utils import ALGOS
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.vec_env import VecEnv

from sb3_guider.common.buffers import MultiRobotDictReplayBuffer, MultiRobotReplayBuffer
from sb3_guider.zoo.hyperparams_opt import HYPERPARAMS_SAMPLER, base_policy_kwargs, merge_policy_kwargs
from sb3_guider.zoo.vec_env import env_role


def is_guider_env(env_id: str) -> bool:
    """Whether ``env_id`` is registered with a guider navigation env (``NavigationEnv`` or a subclass) as entry point."""
    import gymnasium as gym
    from gymnasium.envs.registration import load_env_creator

    from guider_envs.navigation_env import NavigationEnv

    if env_id not in gym.registry:
        return False
    entry_point = gym.registry[env_id].entry_point
    try:
        creator = load_env_creator(entry_point) if isinstance(entry_point, str) else entry_point
    except (ImportError, AttributeError, ValueError):
        return False
    return isinstance(creator, type) and issubclass(creator, NavigationEnv)


class GuiderExperimentManager(ExperimentManager):
    """
    rl-zoo3's :class:`~rl_zoo3.exp_manager.ExperimentManager` for sb3_guider (see the module docstring). Same
    constructor arguments.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.guider_env = is_guider_env(self.env_name.gym_id)
        # policy_kwargs of the trial loaded by --trial-id, merged into the config's in _preprocess_hyperparams()
        self._trial_policy_kwargs: dict[str, Any] | None = None

    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        if self.trial_id == 0 and self.storage and self.study_name:
            # The zoo checks `if ... and self.trial_id`, so trial 0 would be ignored without a word. Apply it as the zoo
            # applies a trial: on top of the config, under the -params overrides.
            print("Loading from Optuna study...")
            trial = self.load_trial(self.storage, self.study_name, 0)
            custom = self.custom_hyperparams
            self.custom_hyperparams = {**trial, **(custom or {})}
            try:
                return super().read_hyperparameters()
            finally:
                self.custom_hyperparams = custom
        return super().read_hyperparameters()

    def load_trial(self, storage: str, study_name: str, trial_id: int | None = None, convert: bool = True) -> dict[str, Any]:
        params = super().load_trial(storage, study_name, trial_id, convert)
        if convert and self.algo in HYPERPARAMS_SAMPLER and "policy_kwargs" in params:
            # The zoo would replace the config's policy_kwargs with the trial's: keep them apart to merge later.
            params = dict(params)
            self._trial_policy_kwargs = params.pop("policy_kwargs")
        return params

    def _preprocess_hyperparams(self, hyperparams: dict[str, Any]) -> tuple[dict[str, Any], Any, Any, Any]:
        hyperparams, env_wrapper, callbacks, vec_env_wrapper = super()._preprocess_hyperparams(hyperparams)
        if self._trial_policy_kwargs is not None:
            # After the zoo's eval() of a string policy_kwargs, so both sides are dicts
            hyperparams["policy_kwargs"] = merge_policy_kwargs(hyperparams.get("policy_kwargs"), self._trial_policy_kwargs)
        return hyperparams, env_wrapper, callbacks, vec_env_wrapper

    def _preprocess_action_noise(
        self, hyperparams: dict[str, Any], saved_hyperparams: dict[str, Any], env: VecEnv
    ) -> dict[str, Any]:
        hyperparams = super()._preprocess_action_noise(hyperparams, saved_hyperparams, env)
        if self.guider_env and issubclass(ALGOS[self.algo], OffPolicyAlgorithm):
            # A finished robot keeps its slot with a zero observation until its world resets: those transitions
            # must not be learnt from, which the masked buffers guarantee.
            buffer = MultiRobotDictReplayBuffer if isinstance(env.observation_space, spaces.Dict) else MultiRobotReplayBuffer
            chosen = hyperparams.setdefault("replay_buffer_class", buffer)
            if not (isinstance(chosen, type) and issubclass(chosen, (MultiRobotReplayBuffer, MultiRobotDictReplayBuffer))):
                warnings.warn(
                    f"replay_buffer_class={chosen!r} stores the placeholder transitions of finished robots; "
                    f"use {buffer.__name__} (the default for guider envs)"
                )
        return hyperparams

    def _save_config(self, saved_hyperparams: dict[str, Any]) -> None:
        if self._trial_policy_kwargs is not None:
            saved_hyperparams["policy_kwargs"] = self._hyperparams.get("policy_kwargs")
        super()._save_config(saved_hyperparams)

    def create_envs(self, n_envs: int, eval_env: bool = False, no_log: bool = False) -> VecEnv:
        if eval_env:
            role = "eval"
        elif self.optimize_hyperparameters and not no_log:
            role = "probe"  # setup_experiment() builds one env for the spaces, then closes it
        else:
            role = "train"
        with env_role(role):
            return super().create_envs(n_envs, eval_env, no_log)

    def objective(self, trial: optuna.Trial) -> float:
        with base_policy_kwargs(self._hyperparams.get("policy_kwargs")):
            return super().objective(trial)

    def hyperparameters_optimization(self) -> None:
        try:
            super().hyperparameters_optimization()
        except ImportError as error:
            # Only the report (study.trials_dataframe()) needs pandas, after every trial has run.
            if "pandas" not in str(error):
                raise
            print(
                "[sb3_guider.zoo] the study finished, but the zoo's report_*.csv/.pkl need pandas (pip install pandas); "
                "the trials are kept in --storage when one is given"
            )
