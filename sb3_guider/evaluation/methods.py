"""Methods under evaluation: picklable specs and a registry of factories that build predictors inside workers.

A *method* is any object with the SB3 predictor signature
``predict(observation (n, 39), state=None, episode_start=None, deterministic=True) -> (actions (n,), state)``.
Workers never receive the predictor itself (a torch model does not travel well between processes); they receive a
:class:`MethodSpec` (registry name + keyword arguments such as a checkpoint path) and the factory registered under
that name, and build the predictor there. Factories must therefore be importable module-level callables.

A method may expose ``reset(slot_mask)``: it is then treated as stateful. At every episode start the harness calls
``reset(np.ones(n_robots, bool))`` and passes the observations of *all* robots of the world at every step (rows in
robot order, zero rows for robots that finished, whose actions are ignored), so row ``i`` is always robot ``i``.
Stateless methods get the active robots' rows only.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from sb3_guider.baselines import IAPFController, RVOController
from sb3_guider.common.risk import ConstantRisk, RiskAdapter
from sb3_guider.common.risk_adapters import AdaRisk, ARTRisk
from sb3_guider.common.stages import file_digest
from sb3_guider.evolution.risk import load_validated
from sb3_guider.guidance.policies import load_model
from sb3_guider.ieqn import IEQN
from sb3_guider.iqn import IQN


@runtime_checkable
class Predictor(Protocol):
    """The SB3 ``PolicyPredictor`` signature the harness calls."""

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Actions for a batch of observations."""
        ...


#: A factory builds a predictor from the keyword arguments of a :class:`MethodSpec`.
MethodFactory = Callable[..., Predictor]

_REGISTRY: dict[str, MethodFactory] = {}


def register_method(name: str, factory: MethodFactory, overwrite: bool = False) -> None:
    """
    Make a method available to :func:`sb3_guider.evaluation.evaluate` and ``guider evaluate`` under ``name``.

    :param name: Registry name used in :class:`MethodSpec` and on the command line.
    :param factory: Module-level callable (it is pickled by reference into spawned workers) returning a predictor;
        it receives the spec's ``kwargs``.
    :param overwrite: Replace an existing registration instead of raising.
    :raises ValueError: ``name`` is taken (and ``overwrite`` is false) or ``factory`` is not callable.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"method name must be a non-empty string, got {name!r}")
    if not callable(factory):
        raise ValueError(f"factory for {name!r} must be callable, got {type(factory).__name__}")
    if name in _REGISTRY and not overwrite and _REGISTRY[name] is not factory:
        raise ValueError(f"method {name!r} is already registered; pass overwrite=True to replace it")
    _REGISTRY[name] = factory


def registered_methods() -> list[str]:
    """Names of the registered methods, sorted."""
    return sorted(_REGISTRY)


def method_factory(name: str) -> MethodFactory:
    """
    The factory registered under ``name``.

    :param name: Registry name.
    :raises ValueError: unknown name (the message lists the known ones).
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown method {name!r}; registered methods: {registered_methods()}")
    return _REGISTRY[name]


@dataclass(frozen=True)
class MethodSpec:
    """
    What a worker needs to build one method instance.

    :param name: Registry name of the factory.
    :param kwargs: Keyword arguments of the factory (JSON-serialisable: they enter the resume key).
    :param label: Row name in tables and plots; specs sharing a label are aggregated as mean ± SD across them
        (e.g. one spec per training seed of an RL method). Defaults to ``name``.
    :param seed: Training seed of this instance, if any (metadata; distinguishes specs of one label).
    """

    name: str
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    label: str | None = None
    seed: int | None = None

    def __post_init__(self) -> None:
        try:
            json.dumps(dict(self.kwargs), sort_keys=True)
        except TypeError as error:
            raise ValueError(f"MethodSpec {self.name!r}: kwargs must be JSON-serialisable ({error})") from error

    @property
    def display(self) -> str:
        """The label, or the registry name."""
        return self.label or self.name

    def to_dict(self) -> dict[str, Any]:
        """JSON form (also what the resume key hashes)."""
        return {"name": self.name, "kwargs": dict(self.kwargs), "label": self.display, "seed": self.seed}

    @property
    def key(self) -> str:
        """
        Short stable hash of the instance: the spec, with each file an argument names (a checkpoint, a program) by
        its content, not its path, so that a moved run folder keeps its results and a retrained checkpoint does not.
        """
        data = self.to_dict()
        files = file_fingerprints(self)
        data["kwargs"] = {name: {"file": files[name]} if name in files else value for name, value in data["kwargs"].items()}
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]

    def build(self, factory: MethodFactory | None = None) -> Predictor:
        """
        Build the predictor.

        :param factory: The factory to use (workers get it from the parent); defaults to the registry entry.
        """
        return (factory or method_factory(self.name))(**dict(self.kwargs))


_DIGESTS: dict[tuple[str, int, int], str] = {}  # (path, size, mtime_ns) -> digest: each file read once per process


def file_fingerprints(spec: MethodSpec) -> dict[str, str]:
    """
    Digest (:func:`~sb3_guider.common.stages.file_digest`) of the content of every file a spec's arguments name (a string
    argument that is the path of a file).

    :param spec: The method.
    :return: Argument name -> digest, for the arguments that name files.
    """
    fingerprints = {}
    for name, value in sorted(spec.kwargs.items()):
        if not isinstance(value, str) or not os.path.isfile(value):
            continue
        status = os.stat(value)
        cache_key = (os.path.abspath(value), status.st_size, status.st_mtime_ns)
        if cache_key not in _DIGESTS:
            _DIGESTS[cache_key] = file_digest(value)
        fingerprints[name] = _DIGESTS[cache_key]
    return fingerprints


def as_spec(method: str | MethodSpec) -> MethodSpec:
    """
    Normalise a method given as a registry name or a spec.

    :param method: ``"iapf"`` or a :class:`MethodSpec`.
    """
    if isinstance(method, MethodSpec):
        return method
    if isinstance(method, str):
        return MethodSpec(name=method)
    raise ValueError(f"a method must be a registry name or a MethodSpec, got {type(method).__name__}")


def make_iapf(**kwargs: Any) -> IAPFController:
    """Factory of the IAPF baseline (keyword arguments go to :class:`IAPFController`)."""
    return IAPFController(**kwargs)


def make_rvo(**kwargs: Any) -> RVOController:
    """Factory of the RVO baseline (keyword arguments go to :class:`RVOController`)."""
    return RVOController(**kwargs)


class RiskAdaptedModel:
    """
    A trained distributional model (IQN, IEQN) acting deterministically on CVaR with an optional risk adapter.

    It has ``reset``, so the harness passes every robot's row in robot order and resets the adapter's per-robot
    state at each episode start (ART-IQN's forecaster needs both).

    :param model: A loaded SB3 model whose policy accepts a ``risk_adapter`` (``sb3_guider.IQN``).
    :param risk_adapter: The adapter, or ``None`` for a constant level set on the policy (risk-neutral by default).
    :param veto: A collision veto (:class:`~sb3_guider.guidance.veto.SafetyVeto`) installed as the policy's
        ``q_value_hook``: actions it flags are taken out of the argmax.
    """

    def __init__(self, model: Any, risk_adapter: RiskAdapter | None = None, veto: Any = None) -> None:
        self.model = model
        self.risk_adapter = risk_adapter
        self.veto = veto
        model.policy.risk_adapter = risk_adapter
        model.policy.q_value_hook = veto

    def bind_world(self, world: Any) -> None:
        """Hand the harness's world to a privileged veto (the simulator's); a PGM veto ignores it."""
        if self.veto is not None:
            self.veto.bind_world(world)

    def reset(self, slot_mask: np.ndarray) -> None:
        """Start new episodes in the adapter's slots."""
        if self.risk_adapter is not None:
            self.risk_adapter.reset(slot_mask)

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Deterministic actions (midpoint fractions, no exploration) for every row."""
        return self.model.predict(observation, state, None, deterministic=True)


def _load_iqn(checkpoint: str, device: str = "cpu") -> IQN:
    return load_model(IQN, checkpoint, device=device)  # a PGM-guided checkpoint too, of this version or an older one


def make_veto(veto: str | None, threshold: float = 0.5, penalty: float = 0.0) -> Any:
    """
    The collision veto a method spec names, or ``None``.

    :param veto: ``None``; ``"simulator"`` (the privileged simulator teacher's flags: the ceiling, not deployable);
        or the path of a ``pgm.pt`` with a safety head (deployable).
    :param threshold: Collision probability above which an action is vetoed.
    :param penalty: Weight of the collision probability under the threshold (:class:`SafetyVeto`'s ``penalty``).
    """
    if veto is None:
        return None
    from sb3_guider.guidance.simulator_teacher import SimulatorRisk
    from sb3_guider.guidance.veto import PGMSafetyRisk, SafetyVeto

    if veto == "simulator":
        return SafetyVeto(SimulatorRisk(), threshold, penalty)
    if not os.path.isfile(veto):
        raise ValueError(f"veto must be 'simulator' or the path of a pgm.pt with a safety head; {veto!r} is neither")
    return SafetyVeto(PGMSafetyRisk(veto), threshold, penalty)


def make_iqn(
    checkpoint: str,
    alpha: float = 1.0,
    device: str = "cpu",
    veto: str | None = None,
    veto_threshold: float = 0.5,
    veto_penalty: float = 0.0,
) -> RiskAdaptedModel:
    """Factory of IQN acting on CVaR at a constant ``alpha`` (1 = risk-neutral, the paper's IQN baseline), optionally
    with a collision veto (:func:`make_veto`)."""
    return RiskAdaptedModel(_load_iqn(checkpoint, device), ConstantRisk(alpha), make_veto(veto, veto_threshold, veto_penalty))


def make_ada_iqn(
    checkpoint: str,
    threshold: float = 10.0,
    device: str = "cpu",
    veto: str | None = None,
    veto_threshold: float = 0.5,
    veto_penalty: float = 0.0,
) -> RiskAdaptedModel:
    """Factory of Ada-IQN: the IQN checkpoint with the distance-scheduled CVaR level of Lin et al. (optional veto)."""
    return RiskAdaptedModel(
        _load_iqn(checkpoint, device), AdaRisk(threshold=threshold), make_veto(veto, veto_threshold, veto_penalty)
    )


def make_art_iqn(
    checkpoint: str,
    normalize_feedback: bool = False,
    warmup_steps: int = 0,
    device: str = "cpu",
    veto: str | None = None,
    veto_threshold: float = 0.5,
    veto_penalty: float = 0.0,
) -> RiskAdaptedModel:
    """Factory of ART-IQN: the IQN checkpoint with the EWAF risk forecaster (faithful variant by default)."""
    return RiskAdaptedModel(
        _load_iqn(checkpoint, device),
        ARTRisk(normalize_feedback=normalize_feedback, warmup_steps=warmup_steps),
        make_veto(veto, veto_threshold, veto_penalty),
    )


def make_ieqn(checkpoint: str, alpha: float = 1.0, device: str = "cpu") -> RiskAdaptedModel:
    """Factory of IEQN (risk-neutral by default: the mean-greedy expectile action)."""
    return RiskAdaptedModel(load_model(IEQN, checkpoint, device=device), ConstantRisk(alpha))


def make_guider(
    checkpoint: str,
    program: str,
    device: str = "cpu",
    veto: str | None = None,
    veto_threshold: float = 0.5,
    veto_penalty: float = 0.0,
) -> RiskAdaptedModel:
    """
    Factory of GUIDER: a PGM-guided IQN checkpoint acting with an evolved risk function.

    :param checkpoint: The Phase-1 (PGM-IQN) checkpoint.
    :param program: A ``risk_alpha(s)`` program file; it must pass the evolution sandbox's validation.
    :param device: Torch device.
    :param veto: The PGM (``pgm.pt`` with a safety head) whose collision veto acts at deployment, or ``None``.
    :param veto_threshold: Collision probability above which an action is vetoed.
    :param veto_penalty: Weight of the collision probability under the threshold (:func:`make_veto`).
    """
    return RiskAdaptedModel(
        _load_iqn(checkpoint, device), load_validated(Path(program)), make_veto(veto, veto_threshold, veto_penalty)
    )


def make_evolved_iqn(checkpoint: str, source: str, device: str = "cpu") -> RiskAdaptedModel:
    """
    Factory of a Phase-1 IQN checkpoint acting with an evolved program given as text (the deployment fitness of the
    risk-function search scores its candidates this way); the program passes the sandbox first.

    :param checkpoint: Path of the Phase-1 IQN checkpoint.
    :param source: The program text.
    :param device: Torch device.
    """
    return RiskAdaptedModel(_load_iqn(checkpoint, device), load_validated(source))


def make_planner(world: str = "maritime") -> Any:
    """
    Factory of the embedded teacher as a policy (:class:`~sb3_guider.guidance.PlannerTeacher`, the default label
    source of the PGM), with the dynamics of ``world``: how good the knowledge is that the PGM distils.
    """
    from guider_envs.config import WORLD_PHYSICS
    from sb3_guider.guidance import PlannerTeacher

    if world not in WORLD_PHYSICS:
        raise ValueError(f"unknown world {world!r}; choose one of {sorted(WORLD_PHYSICS)}")
    return PlannerTeacher(physics=WORLD_PHYSICS[world])


def make_simulator(**config: Any) -> Any:
    """
    Factory of the privileged simulator teacher as a policy (:class:`~sb3_guider.guidance.SimulatorTeacher`): it
    plans with a copy of the true world, so it is the ceiling of what its labels can teach, not a deployable method.
    Keyword arguments are :class:`~sb3_guider.guidance.SimulatorTeacherConfig` fields.
    """
    from sb3_guider.guidance.simulator_teacher import SimulatorTeacher, SimulatorTeacherConfig

    if "continuations" in config:
        config["continuations"] = tuple(config["continuations"])
    return SimulatorTeacher(SimulatorTeacherConfig(**config))


def make_random(seed: int | None = None) -> Any:
    """Factory of the uniformly random policy (:class:`~sb3_guider.guidance.RandomPolicy`), e.g. to collect snapshots."""
    from sb3_guider.guidance import RandomPolicy

    return RandomPolicy(seed)


def build_behaviour(spec: str | Predictor, seed: int | None = None, world: str = "maritime") -> Predictor:
    """
    A policy from what a user names: a registered method that needs no checkpoint (``iapf``, ``rvo``, ``planner``,
    ``random``...), the path of an IQN checkpoint (``.zip``, loaded as it is, acting on its own CVaR level), or an
    object with ``predict`` (returned as is). ``guider distill --behaviour`` resolves its value here.

    :param spec: The name, path or policy.
    :param seed: Seed of a factory that takes one (``random``).
    :param world: World of a factory that takes one (``planner``).
    :raises ValueError: an unknown name, or a method that needs more than a seed and a world.
    """
    import inspect

    if not isinstance(spec, str):
        return spec
    if spec.endswith(".zip") or Path(spec).exists():
        return _load_iqn(spec)
    if spec not in _REGISTRY:
        raise ValueError(
            f"unknown behaviour policy {spec!r}; use an IQN checkpoint path or one of {', '.join(registered_methods())}"
        )
    factory = _REGISTRY[spec]
    parameters = inspect.signature(factory).parameters
    kwargs = {k: v for k, v in {"seed": seed, "world": world}.items() if k in parameters}
    try:
        return factory(**kwargs)
    except TypeError as error:
        raise ValueError(f"behaviour {spec!r} needs arguments (a checkpoint?): {error}") from error


def make_pgm(path: str) -> Any:
    """Factory of the Policy Guidance Model acting alone (:class:`~sb3_guider.guidance.PGMPolicy`) from a ``pgm.pt``."""
    from sb3_guider.guidance import PGMPolicy

    return PGMPolicy(path)


register_method("iapf", make_iapf)
register_method("rvo", make_rvo)
register_method("iqn", make_iqn)
register_method("ada-iqn", make_ada_iqn)
register_method("art-iqn", make_art_iqn)
register_method("ieqn", make_ieqn)
register_method("guider", make_guider)
register_method("iqn-evolved", make_evolved_iqn)
# The ablations of the paper's Fig. 8 are the same adapters on a PGM-IQN checkpoint.
register_method("guider-wo-ra", make_iqn)
register_method("guider-ada", make_ada_iqn)
register_method("guider-art", make_art_iqn)
# the knowledge source and its distillation as policies (diagnostics, not rows of the paper's tables)
register_method("planner", make_planner)
register_method("simulator", make_simulator)
register_method("pgm", make_pgm)
register_method("random", make_random)
