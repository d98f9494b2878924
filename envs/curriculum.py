"""Training curricula: scenario stages keyed by joint world steps.

A *joint world step* is one decision of one world (all its robots at once), the unit of the paper's Table 1 and of
the reference code. With ``n_worlds`` worlds stepping together, each batched step advances it by ``n_worlds``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

from guider_envs.config import ScenarioConfig


@dataclass(frozen=True)
class CurriculumStage:
    """One stage: from ``start_step`` (joint world steps, inclusive) on, worlds are built from ``scenario``."""

    start_step: int
    scenario: ScenarioConfig


class Curriculum:
    """
    An ordered schedule of :class:`CurriculumStage`; the first stage must start at 0.

    :param stages: Stages with strictly increasing ``start_step``.
    """

    def __init__(self, stages: list[CurriculumStage]) -> None:
        if not stages:
            raise ValueError("a curriculum needs at least one stage")
        if stages[0].start_step != 0:
            raise ValueError(f"the first curriculum stage must start at step 0, got {stages[0].start_step}")
        for prev, nxt in itertools.pairwise(stages):
            if nxt.start_step <= prev.start_step:
                raise ValueError(
                    f"curriculum stages must start at increasing steps, got {prev.start_step} then {nxt.start_step}"
                )
        self.stages = list(stages)

    def stage_index(self, joint_steps: int) -> int:
        """Index of the stage in force after ``joint_steps`` joint world steps."""
        index = 0
        for i, stage in enumerate(self.stages):
            if joint_steps >= stage.start_step:
                index = i
        return index

    def scenario_at(self, joint_steps: int) -> ScenarioConfig:
        return self.stages[self.stage_index(joint_steps)].scenario

    @property
    def max_robots(self) -> int:
        return max(stage.scenario.n_robots for stage in self.stages)

    def __len__(self) -> int:
        return len(self.stages)

    def __repr__(self) -> str:
        parts = ", ".join(
            f"{st.start_step}: {sc.n_robots}r/{sc.n_obstacles}o/{sc.n_vortices}v/{sc.min_start_goal:g}m"
            for st, sc in ((stage, stage.scenario) for stage in self.stages)
        )
        return f"Curriculum({parts})"


def paper_curriculum(currents: bool = True, stage_steps: int = 500_000, seed: int | None = None) -> Curriculum:
    """
    GUIDER Table 1: three stages of ``stage_steps`` joint world steps (0.5 M each in the paper, 1.5 M total):
    robots 3/5/7, obstacles 2/4/6, vortices 2/4/6 (0 without currents), min start-goal 30/35/40 m.
    """
    rows = [(3, 2, 2, 30.0), (5, 4, 4, 35.0), (7, 6, 6, 40.0)]
    return Curriculum(
        [
            CurriculumStage(
                i * stage_steps,
                ScenarioConfig(n_robots=r, n_obstacles=o, n_vortices=v if currents else 0, min_start_goal=d, seed=seed),
            )
            for i, (r, o, v, d) in enumerate(rows)
        ]
    )


#: The test protocols' densest conditions (3-12 robots, 6 obstacles, 6 vortices, 40 m): the robot count of the dense
#: stage is 10, the largest whose worlds fill 21 slots with one padding slot (12 robots would leave 9 of 21 idle).
DENSE_STAGE = (10, 6, 6, 40.0)


def dense_curriculum(currents: bool = True, stage_steps: int = 375_000, seed: int | None = None) -> Curriculum:
    """
    The paper's three stages (:func:`paper_curriculum`) and a fourth at the test's densest conditions: 10 robots,
    6 obstacles, 6 vortices (0 without currents), 40 m. Four stages of the default 375,000 joint world steps keep the
    paper's 1.5 M budget.
    """
    stages = paper_curriculum(currents, stage_steps, seed).stages
    robots, obstacles, vortices, distance = DENSE_STAGE
    scenario = ScenarioConfig(
        n_robots=robots, n_obstacles=obstacles, n_vortices=vortices if currents else 0, min_start_goal=distance, seed=seed
    )
    return Curriculum([*stages, CurriculumStage(len(stages) * stage_steps, scenario)])


#: Curricula by name: what ``guider train``'s ``curriculum`` preset key and the zoo's ``env_kwargs`` accept.
CURRICULA = ("paper", "dense", "reference")


def named_curriculum(name: str, currents: bool, stage_steps: int | None = None) -> Curriculum:
    """
    A curriculum by name (:data:`CURRICULA`).

    :param name: ``"paper"``, ``"dense"`` or ``"reference"`` (Lin et al.'s six stages: vortices, so currents only).
    :param currents: Whether the world has currents (the paper and dense stages then have vortices).
    :param stage_steps: Joint world steps per stage (paper: 500,000, dense: 375,000 by default; not for reference).
    """
    if name == "paper":
        return paper_curriculum(currents, 500_000 if stage_steps is None else stage_steps)
    if name == "dense":
        return dense_curriculum(currents, 375_000 if stage_steps is None else stage_steps)
    if name == "reference":
        if stage_steps is not None:
            raise ValueError("the reference curriculum has its own 1 M-step stages: stage_steps does not apply to it")
        if not currents:
            raise ValueError("the reference curriculum has vortices, so it needs a world with currents (Maritime)")
        return reference_curriculum()
    raise ValueError(f"unknown curriculum {name!r}; choose one of {', '.join(CURRICULA)}")


def reference_curriculum(seed: int | None = None) -> Curriculum:
    """The reference code's six 1 M-step stages (robots 3/5/7..., vortices 4/6/8..., obstacles 0/0/0/6/8/10)."""
    rows = [(3, 0, 4, 30.0), (5, 0, 6, 35.0), (7, 0, 8, 40.0), (7, 6, 8, 40.0), (7, 8, 8, 40.0), (7, 10, 8, 40.0)]
    return Curriculum(
        [
            CurriculumStage(
                i * 1_000_000, ScenarioConfig(n_robots=r, n_obstacles=o, n_vortices=v, min_start_goal=d, seed=seed)
            )
            for i, (r, o, v, d) in enumerate(rows)
        ]
    )
