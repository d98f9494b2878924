"""The ``Teacher`` protocol: anything that turns robot-centric snapshots into action labels.

A teacher is an offline knowledge source (GUIDER's LLM, or the embedded :class:`~sb3_guider.guidance.PlannerTeacher`).
It answers, per snapshot, either a :class:`Label` (the recommended fine action 0–8, a confidence in [0, 1] and the
rationale) or a :class:`LabelFailure` (a reply that could not be parsed, a timeout...). Failures are recorded, never
turned into a guessed label.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from sb3_guider.guidance.snapshots import Snapshot

N_FINE = 9
N_COARSE = 3
#: Lateral class names, index order of the coarse head (design.md §3: w > 0 turns left).
COARSE_NAMES: tuple[str, str, str] = ("Right", "Straight", "Left")
#: ``G(c)`` of Eq. 3: the fine actions ``3 i_a + i_w`` of each lateral class ``c = i_w``.
COARSE_GROUPS: tuple[tuple[int, ...], ...] = ((0, 3, 6), (1, 4, 7), (2, 5, 8))
#: Lateral class of every fine action, ``(9,)``.
FINE_TO_COARSE = np.array([a % 3 for a in range(N_FINE)], dtype=np.int64)
ACCEL_NAMES: tuple[str, str, str] = ("decelerate", "zero acceleration", "accelerate")


def action_name(action: int) -> str:
    """Human-readable name of a fine action, e.g. ``"accelerate + turn Left"``."""
    i_a, i_w = divmod(int(action), 3)
    turn = "straight" if i_w == 1 else f"turn {COARSE_NAMES[i_w]}"
    return f"{ACCEL_NAMES[i_a]} + {turn}"


@dataclass(frozen=True)
class Label:
    """
    A teacher's recommendation for one snapshot.

    :param action: Fine action ``3 i_a + i_w`` in ``[0, 9)``.
    :param confidence: Teacher confidence in ``[0, 1]``.
    :param rationale: Free text (the chain of thought, or the planner's score summary).
    :param coarse_confidence: Confidence in the lateral class alone, when the teacher knows it (the planner does:
        two throttle levels can tie while the turn is clear); ``None`` means "same as ``confidence``".
    """

    action: int
    confidence: float
    rationale: str = ""
    coarse_confidence: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.action, (int, np.integer)) or not 0 <= int(self.action) < N_FINE:
            raise ValueError(f"Label.action must be an integer in [0, {N_FINE}), got {self.action!r}")
        if not math.isfinite(self.confidence) or not 0.0 <= self.confidence <= 1.0:
            raise ValueError(f"Label.confidence must be in [0, 1], got {self.confidence!r}")
        c = self.coarse_confidence
        if c is not None and (not math.isfinite(c) or not 0.0 <= c <= 1.0):
            raise ValueError(f"Label.coarse_confidence must be None or in [0, 1], got {c!r}")

    @property
    def coarse(self) -> int:
        """Lateral class of the action (0 Right, 1 Straight, 2 Left)."""
        return int(self.action) % 3


@dataclass(frozen=True)
class LabelFailure:
    """
    A snapshot the teacher could not label.

    :param error: Why (``"unparseable reply"``, ``"timeout"``, ...).
    :param raw: The raw reply(ies), kept for debugging the prompt.
    """

    error: str
    raw: str = ""


@runtime_checkable
class Teacher(Protocol):
    """
    A knowledge source. ``identity`` names the teacher *and* everything that changes its answers (model, prompt
    version, planner parameters), so that labels of different teachers never mix in a :class:`LabelStore`.
    """

    @property
    def identity(self) -> str:
        """Stable identity string of this teacher configuration."""
        ...

    def label(self, snapshots: Sequence[Snapshot]) -> list[Label | LabelFailure]:
        """One result per snapshot, in order."""
        ...
