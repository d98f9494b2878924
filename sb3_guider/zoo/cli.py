"""``python -m sb3_guider.zoo {train,enjoy} ARGS``: rl-zoo3 with sb3_guider's algorithms and multi-robot envs.

The wrapper registers ``iqn`` and ``ieqn`` (``ALGOS``, ``HYPERPARAMS_SAMPLER``, ``HYPERPARAMS_CONVERTER``), makes sure
the guider gym ids exist, arranges that a guider env id is built as one
:class:`~sb3_guider.MultiRobotVecEnv` (see :mod:`sb3_guider.zoo.vec_env`), then calls ``rl_zoo3.train.train()`` or
``rl_zoo3.enjoy.enjoy()`` with the arguments unchanged. Why a wrapper rather than ``--gym-packages``: the zoo
builds its ``--algo`` choices before it imports those packages, and its ``custom_envs`` hook hides ImportErrors.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import importlib.util
import sys
import types
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sb3_guider.common.resources import shipped, shipped_names

COMMANDS = ("train", "enjoy")
USAGE = (
    "usage: python -m sb3_guider.zoo {train,enjoy} [rl-zoo3 arguments]\n"
    "  e.g. python -m sb3_guider.zoo train --algo iqn --env guider/Maritime-v0 --conf-file iqn\n"
    "  (--conf-file: a shipped config name, iqn, pgm_iqn or ieqn, or a YAML file such as zoo_configs/zoo/iqn.yml)\n"
    "  'python -m sb3_guider.zoo train -h' lists rl-zoo3's arguments"
)


def register_zoo() -> None:
    """
    Register sb3_guider's algorithms with rl-zoo3 (idempotent). ``ALGOS`` and the Optuna registries are updated
    in place: every zoo module bound the same dict objects at import time.
    """
    import rl_zoo3.exp_manager
    import rl_zoo3.hyperparams_opt
    import rl_zoo3.utils

    import guider_envs.registration  # noqa: F401  (the gym ids)
    from sb3_guider.common.buffers import MultiRobotDictReplayBuffer, MultiRobotReplayBuffer
    from sb3_guider.ieqn import IEQN
    from sb3_guider.iqn import IQN
    from sb3_guider.iqn.networks import MultiRobotExtractor
    from sb3_guider.zoo.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

    rl_zoo3.utils.ALGOS.update({"iqn": IQN, "ieqn": IEQN})
    rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER.update(HYPERPARAMS_SAMPLER)
    rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER.update(HYPERPARAMS_CONVERTER)
    # The zoo eval()s string policy_kwargs / replay_buffer_class / replay_buffer_kwargs in its exp_manager module, so
    # "dict(features_extractor_class=MultiRobotExtractor)" or "MultiRobotReplayBuffer" only work with these names there.
    namespace = {
        "MultiRobotReplayBuffer": MultiRobotReplayBuffer,
        "MultiRobotDictReplayBuffer": MultiRobotDictReplayBuffer,
        "MultiRobotExtractor": MultiRobotExtractor,
    }
    for name, value in namespace.items():
        setattr(rl_zoo3.exp_manager, name, value)


def use_multi_robot_vec_env(env_id: str) -> bool:
    """
    If ``env_id`` is a guider env, make the zoo build it as one multi-robot VecEnv; otherwise change nothing.

    In this process only, the id's entry point becomes :class:`~sb3_guider.zoo.vec_env.ZooNavigationEnv` (which
    takes the ``curriculum`` keys) and ``ExperimentManager.default_vec_env_cls`` (read by train, optimize and enjoy)
    becomes :class:`~sb3_guider.zoo.vec_env.ZooMultiRobotVecEnv`.

    :param env_id: The ``--env`` id.
    :return: Whether it is a guider env.
    """
    import gymnasium as gym
    from rl_zoo3.exp_manager import ExperimentManager

    from sb3_guider.zoo.exp_manager import is_guider_env
    from sb3_guider.zoo.vec_env import ZOO_ENTRY_POINT, ZooMultiRobotVecEnv

    if not is_guider_env(env_id):
        return False
    gym.registry[env_id] = dataclasses.replace(gym.registry[env_id], entry_point=ZOO_ENTRY_POINT)
    ExperimentManager.default_vec_env_cls = ZooMultiRobotVecEnv
    return True


def _preparse(args: Sequence[str]) -> argparse.Namespace:
    """The few zoo arguments the wrapper needs before handing over (the zoo parses everything again)."""
    parser = argparse.ArgumentParser(prog="python -m sb3_guider.zoo", add_help=False, allow_abbrev=False)
    parser.add_argument("--algo", default="ppo")
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--gym-packages", nargs="+", default=[])
    parser.add_argument("-conf", "--conf-file", default=None)
    parser.add_argument("--vec-env", default="dummy")
    parser.add_argument("--n-envs", type=int, default=1)
    parser.add_argument("--no-render", action="store_true")
    parser.add_argument("--sampler", default="tpe")
    parser.add_argument("-optimize", "--optimize", "--optimize-hyperparameters", dest="optimize", action="store_true")
    options, _ = parser.parse_known_args(args)
    return options


def _check_args(command: str, options: argparse.Namespace) -> None:
    """Refuse, with a clear message, arguments the zoo would only fail on late or with a bare traceback."""
    from sb3_guider.zoo.vec_env import ZooConfigError

    conf = options.conf_file
    if conf is not None and conf.endswith((".yml", ".yaml", ".py")) and not Path(conf).is_file():
        raise ZooConfigError(f"--conf-file {conf}: no such file")
    if command == "train" and conf is None and options.algo in ("iqn", "ieqn"):
        spec = importlib.util.find_spec("rl_zoo3")
        zoo_dir = Path(spec.origin).parent if spec is not None and spec.origin else None
        if zoo_dir is None or not (zoo_dir / "hyperparams" / f"{options.algo}.yml").is_file():
            raise ZooConfigError(
                f"--algo {options.algo} needs --conf-file (rl-zoo3 ships no hyperparameters for it): pass a shipped "
                f"config name ({', '.join(shipped_names('zoo'))}) or a YAML file"
            )
    if command == "train" and options.optimize and options.sampler == "auto" and importlib.util.find_spec("optunahub") is None:
        raise ZooConfigError("--sampler auto needs optunahub (pip install optunahub); use --sampler tpe or random")


def _shipped_conf_file(args: list[str], options: argparse.Namespace) -> list[str]:
    """``--conf-file iqn`` (a shipped name, not a file here) -> the shipped ``configs/zoo/iqn.yml``, in any install."""
    conf = options.conf_file
    if conf is None or Path(conf).exists() or Path(conf).suffix or conf not in shipped_names("zoo"):
        return args
    path = str(shipped("zoo", f"{conf}.yml"))
    options.conf_file = path
    out = list(args)
    for i, arg in enumerate(out):
        if arg in ("-conf", "--conf-file") and i + 1 < len(out) and out[i + 1] == conf:
            out[i + 1] = path
        elif arg in (f"-conf={conf}", f"--conf-file={conf}"):
            out[i] = f"{arg.split('=', 1)[0]}={path}"
    return out


def _check_guider_args(command: str, options: argparse.Namespace) -> None:
    """The arguments that mean something else for a guider env (robots are slots)."""
    from sb3_guider.zoo.vec_env import ZooConfigError

    if command == "enjoy" and options.n_envs < 2:
        raise ZooConfigError(
            f"enjoy on {options.env}: pass --n-envs N >= 2 (robot slots, rounded up to whole worlds, e.g. --n-envs 3): "
            "rl-zoo3's enjoy treats --n-envs 1 as one single-agent env"
        )
    if command == "enjoy" and not options.no_render:
        print(f"[sb3_guider.zoo] {options.env} cannot be shown on screen (rgb_array frames only); running without rendering")
    if options.vec_env != "dummy":
        warnings.warn(f"--vec-env {options.vec_env} is ignored: a guider env runs as one in-process MultiRobotVecEnv")


def _print_enjoy_statistics() -> None:
    """rl-zoo's enjoy prints episode statistics only for ``--n-envs 1``; a guider env has one slot per robot."""
    import sb3_guider.zoo.vec_env as vec_env

    env = vec_env.LAST_TEST_ENV
    if env is not None:
        summary = env.episode_summary()
        print(f"[sb3_guider.zoo] enjoy: {summary or 'no robot episode finished (raise -n)'}")


def _allow_enjoy_without_requests() -> None:
    """
    ``rl_zoo3.enjoy`` imports its Hugging Face download helper, which needs ``requests`` (not a dependency of the
    zoo 2.9.2 nor ours). Without it, stand in a helper that only fails when a download is actually attempted.
    """
    if "rl_zoo3.load_from_hub" in sys.modules or importlib.util.find_spec("requests") is not None:
        return
    module = types.ModuleType("rl_zoo3.load_from_hub")

    def download_from_hub(*args: Any, **kwargs: Any) -> None:
        raise ImportError("downloading a trained agent from the Hugging Face hub needs requests (pip install requests)")

    module.download_from_hub = download_from_hub  # type: ignore[attr-defined]
    sys.modules["rl_zoo3.load_from_hub"] = module


def main(argv: Sequence[str] | None = None) -> int:
    """
    Run ``python -m sb3_guider.zoo COMMAND ARGS``.

    :param argv: ``[COMMAND, *ARGS]`` (default: ``sys.argv[1:]``).
    :return: Exit status (argparse errors of the zoo exit by themselves, with status 2).
    """
    from sb3_guider.zoo.vec_env import ZooConfigError

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if argv else 2
    command, args = argv[0], argv[1:]
    if command not in COMMANDS:
        print(
            f"{USAGE}\npython -m sb3_guider.zoo: error: unknown command {command!r}; choose from {COMMANDS}", file=sys.stderr
        )
        return 2
    if importlib.util.find_spec("rl_zoo3") is None:
        print(
            f"python -m sb3_guider.zoo {command}: error: rl-zoo3 is not installed: pip install 'sb3-guider[zoo]' "
            '(from a checkout: pip install -e ".[zoo]")',
            file=sys.stderr,
        )
        return 2
    saved_argv = sys.argv
    try:
        options = _preparse(args)
        args = _shipped_conf_file(args, options)
        _check_args(command, options)
        # Before the zoo builds its parser, so a package that registers algorithms is in time for --algo's choices,
        # and without the zoo's `except ImportError: pass`, so a broken package fails loudly.
        for module in options.gym_packages:
            importlib.import_module(module)
        register_zoo()
        if use_multi_robot_vec_env(options.env):
            _check_guider_args(command, options)
        # argparse names the program after argv[0] in usage and error messages
        sys.argv = [f"python -m sb3_guider.zoo {command}", *args]
        if command == "train":
            import rl_zoo3.train

            from sb3_guider.zoo.exp_manager import GuiderExperimentManager

            # train() instantiates the name bound in its module
            rl_zoo3.train.ExperimentManager = GuiderExperimentManager  # type: ignore[misc]
            rl_zoo3.train.train()
        else:
            _allow_enjoy_without_requests()
            import rl_zoo3.enjoy

            rl_zoo3.enjoy.enjoy()
            _print_enjoy_statistics()
    except ZooConfigError as error:
        print(f"python -m sb3_guider.zoo {command}: error: {error}", file=sys.stderr)
        return 2
    finally:
        sys.argv = saved_argv
    return 0
