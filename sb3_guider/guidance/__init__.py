"""GUIDER guidance: snapshots, teachers (planner, LLM), the label store, the Policy Guidance Model and its gating.

Offline pipeline: :func:`collect_snapshots` -> :func:`label_snapshots` (a :class:`Teacher` into a :class:`LabelStore`)
-> :func:`train_pgm` -> :func:`validate_pgm`. Online primitives: :class:`UncertaintyTrigger`, :func:`linear_lambda`,
:func:`mix_q` (Eq. 4), and :meth:`PolicyGuidanceModel.guidance` (the gated prior); :class:`PGMGuidance` guides IQN's
collection with them and saves the PGM inside the model's policy, a :class:`GuidedIQNPolicy` (:func:`load_model` loads
such models, also those of older versions).
"""

from sb3_guider.common.llm import LLMEndpointError
from sb3_guider.guidance.callback import PGMGuidance
from sb3_guider.guidance.llm import LLMConfig, LLMTeacher, PromptTemplate, parse_reply
from sb3_guider.guidance.mixing import UncertaintyTrigger, linear_lambda, mix_q
from sb3_guider.guidance.pgm import (
    BRANCH_COARSE,
    BRANCH_FINE,
    BRANCH_NONE,
    NumpyPGM,
    PGMConfig,
    PGMPolicy,
    PolicyGuidanceModel,
    TrainConfig,
    coarse_broadcast,
    dual_confidence_gate,
    pgm_loss,
    plot_reliability,
    time_inference,
    train_pgm,
    validate_pgm,
    validate_safety,
)
from sb3_guider.guidance.planner import PlannerConfig, PlannerTeacher
from sb3_guider.guidance.policies import GUIDED_POLICIES, GuidedIQNPolicy, guide_policy, guided_policy_class, load_model
from sb3_guider.guidance.simulator_teacher import (
    SimulatorRisk,
    SimulatorTeacher,
    SimulatorTeacherConfig,
    WorldLabels,
    collect_privileged_labels,
)
from sb3_guider.guidance.snapshots import (
    RandomPolicy,
    Snapshot,
    collect_snapshots,
    drive_fleet,
    load_snapshots,
    save_snapshots,
    snapshot_key,
)
from sb3_guider.guidance.store import LabelledSet, LabelStore, label_snapshots
from sb3_guider.guidance.teacher import COARSE_GROUPS, COARSE_NAMES, FINE_TO_COARSE, Label, LabelFailure, Teacher, action_name
from sb3_guider.guidance.veto import CollisionRisk, PGMSafetyRisk, SafetyVeto

__all__ = [
    "BRANCH_COARSE",
    "BRANCH_FINE",
    "BRANCH_NONE",
    "COARSE_GROUPS",
    "COARSE_NAMES",
    "FINE_TO_COARSE",
    "GUIDED_POLICIES",
    "CollisionRisk",
    "GuidedIQNPolicy",
    "LLMConfig",
    "LLMEndpointError",
    "LLMTeacher",
    "Label",
    "LabelFailure",
    "LabelStore",
    "LabelledSet",
    "NumpyPGM",
    "PGMConfig",
    "PGMGuidance",
    "PGMPolicy",
    "PGMSafetyRisk",
    "PlannerConfig",
    "PlannerTeacher",
    "PolicyGuidanceModel",
    "PromptTemplate",
    "RandomPolicy",
    "SafetyVeto",
    "SimulatorRisk",
    "SimulatorTeacher",
    "SimulatorTeacherConfig",
    "Snapshot",
    "Teacher",
    "TrainConfig",
    "UncertaintyTrigger",
    "WorldLabels",
    "action_name",
    "coarse_broadcast",
    "collect_privileged_labels",
    "collect_snapshots",
    "drive_fleet",
    "dual_confidence_gate",
    "guide_policy",
    "guided_policy_class",
    "label_snapshots",
    "linear_lambda",
    "load_model",
    "load_snapshots",
    "mix_q",
    "parse_reply",
    "pgm_loss",
    "plot_reliability",
    "save_snapshots",
    "snapshot_key",
    "time_inference",
    "train_pgm",
    "validate_pgm",
    "validate_safety",
]
