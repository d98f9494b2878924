"""
The reference code's pretrained IQN (Lin et al., ICRA 2024) as an :class:`~sb3_guider.iqn.IQN` of this package.

The reference saves its network as a torch state dict of its ``IQN_Policy`` (``network_params.pth``; the network of
``reference_lin_stack.md`` §3.1). Its keys map one to one onto the quantile network of
:class:`~sb3_guider.iqn.MultiRobotPolicy` (:data:`REFERENCE_KEY_MAP`), so :func:`load_reference_iqn` builds a fresh
``IQN("MultiRobotPolicy", ...)`` and loads the weights into its quantile and target networks, strictly: every key
mapped, every shape checked. :func:`convert_reference_iqn` saves that model as an IQN zip, which ``IQN.load`` and the
evaluation methods (``iqn``, ``ada-iqn``, ``art-iqn`` with ``{"checkpoint": zip}``) accept; ``guider
import-reference`` does the same from the command line.

The two networks give the same quantiles for the same observation and fractions up to float rounding: the reference
computes its cosine frequencies ``π·i`` in float64 and casts them, this package multiplies in float32 (max
``|Δq|`` about 5e-4 at ``|q|`` about 325 for the shipped seed-9 network).
"""

from __future__ import annotations

import hashlib
import os
import pickle
import warnings
from pathlib import Path
from typing import Any

import torch as th
from torch import nn

from sb3_guider.iqn.iqn import IQN

#: Reference ``IQN_Policy`` layer -> layer of :class:`~sb3_guider.iqn.networks.ImplicitQuantileNetwork` (of a
#: ``MultiRobotPolicy``); each with its ``.weight`` and ``.bias``.
REFERENCE_KEY_MAP: dict[str, str] = {
    "self_encoder.0": "features_extractor.ego_encoder.0",
    "static_encoder.0": "features_extractor.static_encoder.0",
    "dynamic_encoder.0": "features_extractor.dynamic_encoder.0",
    "cos_embedding": "tau_embedding.0",
    "hidden_layer": "head.0",
    "hidden_layer_2": "head.2",
    "output_layer": "head.4",
}
#: The architecture arguments of the policy that the reference network fixes.
_ARCHITECTURE_KEYS = (
    "net_arch",
    "torso_arch",
    "n_cos",
    "activation_fn",
    "features_extractor_class",
    "features_extractor_kwargs",
)
OBSERVATION_SIZE = 39
N_ACTIONS = 9


def _key_map() -> dict[str, str]:
    """Full state-dict keys: reference -> ours."""
    return {f"{src}.{kind}": f"{dst}.{kind}" for src, dst in REFERENCE_KEY_MAP.items() for kind in ("weight", "bias")}


def _unpickler_reason(error: Exception) -> str:
    """The line of torch's weights-only unpickler message that names what it refused."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    for index, line in enumerate(lines):
        if "WeightsUnpickler error" in line:
            rest = line.split("WeightsUnpickler error:", 1)[-1].strip()
            reason = rest or (lines[index + 1] if index + 1 < len(lines) else "refused")
            return reason.split(". ")[0].rstrip(".")  # its first sentence, without the advice that follows
    return lines[0].split(". ")[0] if lines else type(error).__name__


def read_reference_state_dict(path: str | os.PathLike[str]) -> dict[str, th.Tensor]:
    """
    Read a reference ``network_params.pth`` (``torch.load(weights_only=True)``, mapped to the CPU: the shipped file was
    saved from a CUDA device) and check its keys.

    :param path: The file.
    :return: Its tensors by reference key (float32).
    :raises ValueError: no such file, not a torch state dict, missing or unexpected keys, non-finite values.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such file (the reference's network_params.pth)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # torch's note on a pickle protocol it did not write
            state = th.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        if "Unsupported global" not in str(error):  # not even a pickle torch wrote (a text file, another format)
            raise ValueError(
                f"{path}: not a readable torch file (truncated, damaged or another format: {_unpickler_reason(error)})"
            ) from error
        # objects other than tensors and containers (a pickled module...)
        raise ValueError(
            f"{path}: holds objects that torch.load(weights_only=True) does not unpickle ({_unpickler_reason(error)}); "
            "the reference's network_params.pth is a state dict of tensors"
        ) from error
    except Exception as error:  # truncated, damaged, not a torch file
        reason = str(error).strip().splitlines()[0] if str(error).strip() else "unexpected end of file"
        raise ValueError(
            f"{path}: not a readable torch file (truncated, damaged or another format: {type(error).__name__}: {reason})"
        ) from error
    if not isinstance(state, dict) or not all(isinstance(value, th.Tensor) for value in state.values()):
        raise ValueError(f"{path}: holds a {type(state).__name__}, not a state dict of tensors (reference IQN_Policy)")
    expected = _key_map()
    missing = [key for key in expected if key not in state]
    unexpected = [key for key in state if key not in expected]
    if missing or unexpected:
        raise ValueError(
            f"{path}: not a state dict of the reference IQN_Policy: missing keys {missing or 'none'}, "
            f"unexpected keys {unexpected or 'none'}"
        )
    tensors: dict[str, th.Tensor] = {}
    for key, value in state.items():
        if not value.is_floating_point():
            raise ValueError(f"{path}: {key} has dtype {value.dtype}, not a floating-point weight")
        if not bool(th.isfinite(value).all()):
            raise ValueError(f"{path}: {key} has non-finite values")
        tensors[key] = value.detach().to(th.float32)
    return tensors


def map_reference_state_dict(state: dict[str, th.Tensor], network: nn.Module, source: str = "state dict") -> dict[str, Any]:
    """
    The reference tensors under the keys of ``network`` (a ``MultiRobotPolicy``'s quantile network), shapes checked.

    :param state: Tensors by reference key (:func:`read_reference_state_dict`).
    :param network: The target network, for its keys and shapes.
    :param source: What the tensors came from, for the messages.
    :return: A state dict for ``network.load_state_dict(..., strict=True)``.
    :raises ValueError: a key of the network that no reference key maps onto, or a shape that differs.
    """
    ours = network.state_dict()
    mapped = {_key_map()[key]: value for key, value in state.items() if key in _key_map()}
    missing = [key for key in ours if key not in mapped]
    unexpected = [key for key in mapped if key not in ours]
    if missing or unexpected:
        raise ValueError(
            f"{source}: the network's keys {missing or 'none'} are not mapped and {unexpected or 'none'} are not in the "
            "network (is it a MultiRobotPolicy with the default architecture?)"
        )
    wrong = [
        f"{key} {tuple(mapped[key].shape)} vs {tuple(value.shape)}"
        for key, value in ours.items()
        if tuple(mapped[key].shape) != tuple(value.shape)
    ]
    if wrong:
        raise ValueError(f"{source}: shapes differ from the network's (reference vs ours): {', '.join(wrong)}")
    return {key: mapped[key].to(dtype=ours[key].dtype, device=ours[key].device) for key in ours}


def _default_env() -> Any:
    """A small Maritime VecEnv with the reference's rewards (only its spaces are kept in a saved model)."""
    from guider_envs import ScenarioConfig
    from sb3_guider.common.vec_env import MultiRobotVecEnv

    return MultiRobotVecEnv(
        world="maritime", scenario=ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=2), rewards="reference", seed=0
    )


def _check_env(env: Any) -> None:
    from gymnasium import spaces

    observation_space, action_space = env.observation_space, env.action_space
    if not isinstance(observation_space, spaces.Box) or int(observation_space.shape[-1]) != OBSERVATION_SIZE:
        raise ValueError(
            f"the reference network needs the {OBSERVATION_SIZE}-D robot observation, the env has {observation_space}"
        )
    if not isinstance(action_space, spaces.Discrete) or int(action_space.n) != N_ACTIONS:
        raise ValueError(f"the reference network has {N_ACTIONS} actions, the env has {action_space}")


def load_reference_iqn(path: str | os.PathLike[str], env: Any = None, **iqn_kwargs: Any) -> IQN:
    """
    A fresh ``IQN("MultiRobotPolicy", env, ...)`` whose quantile network and target network hold the weights of the
    reference's ``network_params.pth``.

    :param path: The reference state dict (``pretrained_models/IQN/seed_*/network_params.pth``).
    :param env: A multi-robot VecEnv with the 39-D observation and 9 actions (e.g. a Maritime
        :class:`~sb3_guider.MultiRobotVecEnv`); default: a 3-robot Maritime one with the reference's rewards.
    :param iqn_kwargs: More :class:`~sb3_guider.iqn.IQN` arguments (``device``, ``seed``, ``buffer_size``...; default
        ``device="cpu"``, ``seed=0`` and the multi-robot replay buffer). ``policy_kwargs`` may set the acting
        (``alpha``, ``n_tau_act``), not the architecture, which the file fixes.
    :return: The model; ``model.reference_source`` records the file's name and SHA-1 (saved with the model).
    :raises ValueError: a wrong file (:func:`read_reference_state_dict`), an env or architecture that does not fit.
    """
    state = read_reference_state_dict(path)  # the file first: a wrong one fails before any model is built
    policy_kwargs = dict(iqn_kwargs.pop("policy_kwargs", None) or {})
    fixed = [key for key in _ARCHITECTURE_KEYS if key in policy_kwargs]
    if fixed:
        raise ValueError(f"policy_kwargs {fixed}: the reference network's architecture is fixed by the file")
    if env is None:
        env = _default_env()
    _check_env(env)
    if "replay_buffer_class" not in iqn_kwargs:
        from sb3_guider.common.buffers import MultiRobotReplayBuffer

        iqn_kwargs["replay_buffer_class"] = MultiRobotReplayBuffer
    iqn_kwargs.setdefault("device", "cpu")
    iqn_kwargs.setdefault("seed", 0)
    model = IQN("MultiRobotPolicy", env, policy_kwargs=policy_kwargs, **iqn_kwargs)
    weights = map_reference_state_dict(state, model.quantile_net, source=str(path))
    model.quantile_net.load_state_dict(weights, strict=True)
    model.quantile_net_target.load_state_dict(weights, strict=True)
    model.reference_source = {  # type: ignore[attr-defined]
        "file": Path(path).name,
        "sha1": hashlib.sha1(Path(path).read_bytes()).hexdigest(),
    }
    return model


def convert_reference_iqn(
    pth_path: str | os.PathLike[str], zip_path: str | os.PathLike[str], env: Any = None, **iqn_kwargs: Any
) -> Path:
    """
    Convert the reference's ``network_params.pth`` into an IQN zip (:func:`load_reference_iqn`, then ``save``); the
    zip is read back and its weights compared with the file's.

    :param pth_path: The reference state dict.
    :param zip_path: Where to save (``.zip`` is appended when missing, as SB3 does); parent folders are created.
    :param env: See :func:`load_reference_iqn`.
    :param iqn_kwargs: See :func:`load_reference_iqn`.
    :return: The path of the saved zip.
    :raises ValueError: a wrong file, or an output path that is a folder.
    """
    out = Path(zip_path)
    if out.suffix != ".zip":
        out = out.with_name(out.name + ".zip")
    if out.is_dir():
        raise ValueError(f"{out}: is a folder, not a file to save the model in")
    model = load_reference_iqn(pth_path, env=env, **iqn_kwargs)
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out)
    loaded = IQN.load(out, device="cpu")
    expected = model.quantile_net.state_dict()
    for net in (loaded.quantile_net, loaded.quantile_net_target):
        for key, value in net.state_dict().items():
            if not th.equal(value.cpu(), expected[key].cpu()):
                raise RuntimeError(f"{out}: {key} differs after saving and loading")  # pragma: no cover (SB3 bug)
    return out
