"""rl-zoo3 glue: ``python -m sb3_guider.zoo {train,enjoy} ARGS`` runs the zoo with IQN/IEQN and the multi-robot envs.

Importing this package does not import rl_zoo3 (whose import patches gymnasium's ``TimeLimit``); only
:func:`main` / :func:`register_zoo` do. Configs: ``zoo_configs/zoo/{iqn,pgm_iqn,ieqn}.yml``.
"""

from sb3_guider.zoo.cli import main, register_zoo
from sb3_guider.zoo.hyperparams_opt import convert_iqn_params, sample_ieqn_params, sample_iqn_params

__all__ = ["convert_iqn_params", "main", "register_zoo", "sample_ieqn_params", "sample_iqn_params"]
