"""Optuna samplers of IQN and IEQN for ``python -m sb3_guider.zoo train --optimize`` (``rl_zoo3/hyperparams_opt.py`` style).

rl-zoo3 calls ``HYPERPARAMS_SAMPLER[algo](trial, n_actions, n_envs, additional_args)`` and then does
``kwargs.update(sampled)``, so a sampler that returns ``policy_kwargs`` replaces the config's whole dict (its
``features_extractor_class``, ``torso_arch``, ``n_cos``...). These samplers instead **merge** the sampled policy keys
into the config's ``policy_kwargs``, which :class:`~sb3_guider.zoo.exp_manager.GuiderExperimentManager` provides
for every trial through :func:`base_policy_kwargs`. ``HYPERPARAMS_CONVERTER`` (``--trial-id``) turns a finished
trial's raw parameters back into constructor arguments; the manager merges their ``policy_kwargs`` the same way.

Counting: IQN and IEQN count ``train_freq``, ``target_update_interval`` and ``learning_starts`` in transitions (all
slots together), so a sampled value means the same replay ratio and target period for any number of robot slots.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Any

import optuna

#: Head sizes (``net_arch``, after the Hadamard product) the samplers choose from; "lin" is Lin et al.'s head.
NET_ARCHS: dict[str, list[int]] = {"small": [64], "lin": [156, 156], "medium": [256, 256]}
#: Mapper head sizes (``mapper_arch``) of IEQN.
MAPPER_ARCHS: dict[str, list[int]] = {"small": [64], "medium": [128, 128]}
# Sampled names that are policy keywords, with the table that maps a name to the value.
_POLICY_CHOICES = {"net_arch": NET_ARCHS, "mapper_arch": MAPPER_ARCHS}

# The policy_kwargs of the config being tuned. A ContextVar, because optuna's --n-jobs runs trials in threads.
_BASE_POLICY_KWARGS: ContextVar[dict[str, Any] | None] = ContextVar("sb3_guider_zoo_base_policy_kwargs", default=None)


@contextmanager
def base_policy_kwargs(policy_kwargs: dict[str, Any] | None) -> Iterator[None]:
    """
    Make ``policy_kwargs`` the dict the samplers merge into, inside the ``with`` block.

    :param policy_kwargs: The config's ``policy_kwargs`` (``None``: none).
    """
    token = _BASE_POLICY_KWARGS.set(dict(policy_kwargs or {}))
    try:
        yield
    finally:
        _BASE_POLICY_KWARGS.reset(token)


def merge_policy_kwargs(base: dict[str, Any] | None, update: dict[str, Any] | None) -> dict[str, Any]:
    """
    ``base`` with the keys of ``update`` on top (a new dict; neither input is modified).

    :param base: The config's ``policy_kwargs``.
    :param update: Sampled or loaded policy keys.
    """
    if base is not None and not isinstance(base, dict):
        raise TypeError(f"policy_kwargs must be a dict to merge into, got {type(base).__name__}: {base!r}")
    return {**(base or {}), **(update or {})}


def convert_iqn_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    Raw trial parameters -> IQN/IEQN constructor arguments (the ``HYPERPARAMS_CONVERTER`` of both, for ``--trial-id``).

    ``one_minus_gamma`` -> ``gamma``, ``batch_size_pow`` -> ``batch_size``, and the names of ``net_arch`` /
    ``mapper_arch`` -> layer lists in ``policy_kwargs`` (which holds only the sampled keys: merge it).

    :param sampled_params: ``trial.params``.
    :return: Constructor arguments.
    """
    hyperparams = dict(sampled_params)
    if "one_minus_gamma" in hyperparams:
        hyperparams["gamma"] = 1 - hyperparams.pop("one_minus_gamma")
    if "batch_size_pow" in hyperparams:
        hyperparams["batch_size"] = 2 ** hyperparams.pop("batch_size_pow")
    policy_kwargs = {}
    for key, table in _POLICY_CHOICES.items():
        if key in hyperparams:
            name = hyperparams.pop(key)
            if name not in table:
                raise ValueError(f"unknown {key} {name!r}; choose from {sorted(table)}")
            policy_kwargs[key] = list(table[name])
    if policy_kwargs:
        hyperparams["policy_kwargs"] = policy_kwargs
    return hyperparams


def _sample_common(trial: optuna.Trial) -> dict[str, Any]:
    """The search space IQN and IEQN share (the replay, exploration and fraction settings)."""
    one_minus_gamma = trial.suggest_float("one_minus_gamma", 0.0001, 0.03, log=True)
    # From 2**5=32 to 2**8=256
    batch_size_pow = trial.suggest_int("batch_size_pow", 5, 8)
    trial.set_user_attr("gamma", 1 - one_minus_gamma)
    trial.set_user_attr("batch_size", 2**batch_size_pow)
    return {
        "one_minus_gamma": one_minus_gamma,
        "batch_size_pow": batch_size_pow,
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 2e-3, log=True),
        # transitions per gradient step: the replay ratio, whatever the slot count
        "train_freq": trial.suggest_categorical("train_freq", [1, 4, 8, 16, 32, 64]),
        "gradient_steps": 1,
        "target_update_interval": trial.suggest_int("target_update_interval", 100, 20000, log=True),
        "exploration_fraction": trial.suggest_float("exploration_fraction", 0.05, 0.5),
        "exploration_final_eps": trial.suggest_float("exploration_final_eps", 0.0, 0.2),
        "n_tau_train": trial.suggest_categorical("n_tau_train", [8, 16, 32, 64]),
        "n_tau_target": trial.suggest_categorical("n_tau_target", [8, 16, 32, 64]),
        "net_arch": trial.suggest_categorical("net_arch", list(NET_ARCHS)),
    }


def _finish(hyperparams: dict[str, Any]) -> dict[str, Any]:
    """Convert, then merge the sampled policy keys into the config's ``policy_kwargs``."""
    converted = convert_iqn_params(hyperparams)
    converted["policy_kwargs"] = merge_policy_kwargs(_BASE_POLICY_KWARGS.get(), converted.get("policy_kwargs"))
    return converted


def sample_iqn_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sampler for IQN hyperparams.

    :param trial: The Optuna trial.
    :param n_actions: Action dimension (unused: discrete actions).
    :param n_envs: Number of VecEnv slots (unused: IQN counts in transitions).
    :param additional_args: rl-zoo3's extra arguments (unused: no HER with IQN).
    :return: Constructor arguments, ``policy_kwargs`` merged into the config's.
    """
    hyperparams = _sample_common(trial)
    # Lin et al.'s per-fraction max or Dabney et al.'s greedy action for the TD target
    hyperparams["target_mode"] = trial.suggest_categorical("target_mode", ["per_tau_max", "greedy"])
    return _finish(hyperparams)


def sample_ieqn_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Sampler for IEQN hyperparams: IQN's space (without the target mode) plus the quantile-loss weight and the
    mapper head.

    :param trial: The Optuna trial.
    :param n_actions: Action dimension (unused: discrete actions).
    :param n_envs: Number of VecEnv slots (unused: IEQN counts in transitions).
    :param additional_args: rl-zoo3's extra arguments (unused).
    :return: Constructor arguments, ``policy_kwargs`` merged into the config's.
    """
    hyperparams = _sample_common(trial)
    hyperparams["quantile_loss_weight"] = trial.suggest_float("quantile_loss_weight", 0.1, 10.0, log=True)
    hyperparams["mapper_arch"] = trial.suggest_categorical("mapper_arch", list(MAPPER_ARCHS))
    return _finish(hyperparams)


HYPERPARAMS_SAMPLER = {
    "iqn": sample_iqn_params,
    "ieqn": sample_ieqn_params,
}

# Convert sampled value to hyperparameters
HYPERPARAMS_CONVERTER = {
    "iqn": convert_iqn_params,
    "ieqn": convert_iqn_params,
}
