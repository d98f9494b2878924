"""PGM-guided policies: the IQN and IEQN policies with a frozen Policy Guidance Model saved inside them (PGM-IQN).

A guided policy acts as its unguided class does; the PGM is a frozen submodule (``pgm``, state-dict keys ``pgm.*``)
that :class:`~sb3_guider.guidance.PGMGuidance` uses during collection, and its config is a constructor argument
(``pgm_config``), so that ``IQN.load`` rebuilds it and fills its weights from the saved state dict.
:class:`~sb3_guider.guidance.PGMGuidance` turns the policy of the model it guides into the guided policy of its class
(:func:`guide_policy`) and names that class in the model, so that the saved zip names it.

Zips saved before the PGM moved here name the *unguided* class with ``pgm_config`` in their ``policy_kwargs``:
importing this module registers each guided class as the owner of ``pgm_config`` for its unguided class
(:func:`~sb3_guider.iqn.policies.register_argument_owner`), so ``IQN.load`` and ``IEQN.load`` build the guided policy
for them too; :func:`load_model` loads either kind and names the guided class in the model it returns.
"""

from __future__ import annotations

import io
from dataclasses import asdict
from pathlib import Path
from typing import Any, TypeVar, cast

from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_guider.guidance.pgm import PGMConfig, PolicyGuidanceModel
from sb3_guider.ieqn import policies as ieqn_policies
from sb3_guider.iqn import policies as iqn_policies
from sb3_guider.iqn.policies import IQNPolicy, register_argument_owner

AlgorithmT = TypeVar("AlgorithmT", bound=BaseAlgorithm)


class GuidedIQNPolicy(IQNPolicy):
    """
    :class:`~sb3_guider.iqn.policies.IQNPolicy` with a frozen Policy Guidance Model (``pgm``), saved and loaded with
    the policy and never trained. Without ``pgm_config`` it holds no PGM until :meth:`attach_pgm`.

    :param pgm_config: The PGM's config as a dict (``dataclasses.asdict`` of a
        :class:`~sb3_guider.guidance.PGMConfig`): an untrained PGM of that architecture is built, whose weights the
        saved state dict fills at load time; ``None``: no PGM
    :param args: The unguided policy's positional arguments
    :param kwargs: The unguided policy's keyword arguments
    """

    pgm: PolicyGuidanceModel | None
    pgm_config: dict[str, Any] | None

    def __init__(self, *args: Any, pgm_config: dict[str, Any] | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._init_guidance()
        if pgm_config is not None:
            self.attach_pgm(PolicyGuidanceModel(PGMConfig(**pgm_config)))

    def _init_guidance(self) -> None:
        """No PGM yet (also for a policy that :func:`guide_policy` turned into this class)."""
        self.pgm = None
        self.pgm_config = None

    def attach_pgm(self, pgm: PolicyGuidanceModel) -> None:
        """
        Keep a Policy Guidance Model as a frozen submodule (it replaces the one the policy held).

        :param pgm: The model; it is moved to the policy's device, put in evaluation mode and frozen
        """
        pgm = pgm.to(self.device).eval()
        for parameter in pgm.parameters():
            parameter.requires_grad_(False)
        self.pgm = pgm
        self.pgm_config = asdict(pgm.config)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(pgm_config=self.pgm_config)
        return data


class GuidedIQNMultiRobotPolicy(GuidedIQNPolicy, iqn_policies.MultiRobotPolicy):
    """:class:`~sb3_guider.iqn.policies.MultiRobotPolicy` with a PGM. Same parameters as :class:`GuidedIQNPolicy`."""


class GuidedIQNCnnPolicy(GuidedIQNPolicy, iqn_policies.CnnPolicy):
    """:class:`~sb3_guider.iqn.policies.CnnPolicy` with a PGM. Same parameters as :class:`GuidedIQNPolicy`."""


class GuidedIQNMultiInputPolicy(GuidedIQNPolicy, iqn_policies.MultiInputPolicy):
    """:class:`~sb3_guider.iqn.policies.MultiInputPolicy` with a PGM. Same parameters as :class:`GuidedIQNPolicy`."""


class GuidedIEQNPolicy(GuidedIQNPolicy, ieqn_policies.IEQNPolicy):
    """:class:`~sb3_guider.ieqn.policies.IEQNPolicy` with a PGM. Same parameters as :class:`GuidedIQNPolicy`."""


class GuidedIEQNMultiRobotPolicy(GuidedIQNPolicy, ieqn_policies.MultiRobotPolicy):
    """:class:`~sb3_guider.ieqn.policies.MultiRobotPolicy` with a PGM. Same parameters as :class:`GuidedIQNPolicy`."""


class GuidedIEQNCnnPolicy(GuidedIQNPolicy, ieqn_policies.CnnPolicy):
    """:class:`~sb3_guider.ieqn.policies.CnnPolicy` with a PGM. Same parameters as :class:`GuidedIQNPolicy`."""


class GuidedIEQNMultiInputPolicy(GuidedIQNPolicy, ieqn_policies.MultiInputPolicy):
    """:class:`~sb3_guider.ieqn.policies.MultiInputPolicy` with a PGM. Same parameters as :class:`GuidedIQNPolicy`."""


#: The guided policy of every IQN and IEQN policy class (``MlpPolicy`` is ``IQNPolicy`` / ``IEQNPolicy``).
GUIDED_POLICIES: dict[type[IQNPolicy], type[GuidedIQNPolicy]] = {
    iqn_policies.IQNPolicy: GuidedIQNPolicy,
    iqn_policies.MultiRobotPolicy: GuidedIQNMultiRobotPolicy,
    iqn_policies.CnnPolicy: GuidedIQNCnnPolicy,
    iqn_policies.MultiInputPolicy: GuidedIQNMultiInputPolicy,
    ieqn_policies.IEQNPolicy: GuidedIEQNPolicy,
    ieqn_policies.MultiRobotPolicy: GuidedIEQNMultiRobotPolicy,
    ieqn_policies.CnnPolicy: GuidedIEQNCnnPolicy,
    ieqn_policies.MultiInputPolicy: GuidedIEQNMultiInputPolicy,
}

for _unguided, _guided in GUIDED_POLICIES.items():
    register_argument_owner(_unguided, "pgm_config", _guided)  # the zips of older versions: see the module's docstring


def guided_policy_class(policy_class: type[IQNPolicy]) -> type[GuidedIQNPolicy]:
    """
    The guided policy of a policy class.

    :param policy_class: An IQN or IEQN policy class, guided or not
    :return: ``policy_class`` itself when it is guided, else its entry of :data:`GUIDED_POLICIES`
    """
    if issubclass(policy_class, GuidedIQNPolicy):
        return policy_class
    guided = GUIDED_POLICIES.get(policy_class)
    if guided is None:
        known = ", ".join(f"{c.__module__}.{c.__name__}" for c in GUIDED_POLICIES)
        raise TypeError(
            f"no guided policy for {policy_class.__module__}.{policy_class.__qualname__} (there is one for {known}); "
            "for another policy class, define class GuidedPolicy(GuidedIQNPolicy, ThatPolicy) and build the model with it"
        )
    return guided


def guide_policy(policy: IQNPolicy, pgm: PolicyGuidanceModel) -> GuidedIQNPolicy:
    """
    Give a policy a frozen PGM. An unguided policy becomes the guided policy of its class in place (the object,
    its networks, its optimizer and every reference to them stay the same; no random number is drawn), so that a
    model built with an unguided policy can be guided; a guided one gets ``pgm`` instead of its PGM.

    :param policy: An IQN or IEQN policy
    :param pgm: The Policy Guidance Model
    :return: ``policy``, now guided and holding ``pgm``
    """
    if not isinstance(policy, GuidedIQNPolicy):
        policy.__class__ = guided_policy_class(type(policy))
        cast(GuidedIQNPolicy, policy)._init_guidance()
    guided = cast(GuidedIQNPolicy, policy)
    guided.attach_pgm(pgm)
    return guided


def load_model(algorithm_class: type[AlgorithmT], path: str | Path | io.BufferedIOBase, **kwargs: Any) -> AlgorithmT:
    """
    Load an IQN or IEQN zip, guided or not, saved by this version or an older one (whose guided zips name the
    unguided policy class with ``pgm_config``): ``algorithm_class.load`` with this module's guided policies
    registered. The model names the class of the policy it holds, so that saving it again writes a zip of this
    version.

    :param algorithm_class: ``IQN`` or ``IEQN``
    :param path: The zip (a path or a binary file)
    :param kwargs: Keyword arguments of ``algorithm_class.load`` (``env``, ``device``, ...)
    :return: The model
    """
    model = algorithm_class.load(path, **kwargs)
    model.policy_class = type(model.policy)
    return model
