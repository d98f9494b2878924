"""Configuration of the navigation worlds: physics, rewards and scenario requests.

Every value is checked at construction, so a bad config fails where it is written, with the offending value in the
message, instead of deep inside a rollout. Defaults follow the reference code (Lin et al. 2024, see
``shared/docs/reference_lin_stack.md`` §1); rewards follow the GUIDER paper, with the reference values as a preset.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Literal

AngularMode = Literal["rate", "acceleration"]


def _check_finite(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            raise ValueError(f"{owner}.{name} must be a finite number, got {value!r}")


def _check_positive(owner: str, **values: float) -> None:
    _check_finite(owner, **values)
    for name, value in values.items():
        if value <= 0:
            raise ValueError(f"{owner}.{name} must be > 0, got {value!r}")


def _check_non_negative(owner: str, **values: float) -> None:
    _check_finite(owner, **values)
    for name, value in values.items():
        if value < 0:
            raise ValueError(f"{owner}.{name} must be >= 0, got {value!r}")


def _check_count(owner: str, **values: int) -> None:
    for name, value in values.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise ValueError(f"{owner}.{name} must be a non-negative integer, got {value!r}")


@dataclass(frozen=True)
class PhysicsConfig:
    """
    Robot dynamics, geometry and perception.

    :param currents: Whether the vortex current field acts on robots (Maritime) or not (Terrestrial).
    :param drag: Linear drag coefficient k in ``u' = a - k u`` (1/s). The reference value 0.2 makes full throttle
        saturate exactly at ``max_speed``.
    :param dt: Integration sub-step (s).
    :param n_substeps: Sub-steps per decision; one decision lasts ``dt * n_substeps`` seconds.
    :param max_speed: Upper clip of the forward (steering) speed (m/s). Speed never goes below 0 (no reverse).
    :param accelerations: The three longitudinal accelerations (m/s^2), index ``i_a`` of action ``3 i_a + i_w``.
    :param turn_rates: The three angular commands (rad/s or rad/s^2), index ``i_w``; positive turns left.
    :param angular_mode: ``"rate"`` applies the angular command as a yaw rate (reference code); ``"acceleration"``
        integrates it into a yaw rate clipped to ``max_turn_rate`` (the paper's literal wording).
    :param max_turn_rate: Clip of the yaw rate in ``"acceleration"`` mode (rad/s).
    :param robot_radius: Collision radius of a robot (m).
    :param robot_detect_radius: Radius used when detecting other robots (reference: 0.5 * sqrt(1.25) m).
    :param goal_radius: A robot whose centre is within this distance of its goal has arrived (m).
    :param sensor_range: Perception range (m); field of view is 360 degrees.
    :param n_obstacle_slots: Obstacle slots in the observation (nearest first).
    :param n_robot_slots: Robot slots in the observation (nearest first).
    :param vortex_core_radius: Rankine core radius (m).
    :param vortex_edge_speed: Range of the tangential speed at the core edge (m/s), sampled per vortex.
    """

    currents: bool = True
    drag: float = 0.2
    dt: float = 0.05
    n_substeps: int = 10
    max_speed: float = 2.0
    accelerations: tuple[float, float, float] = (-0.4, 0.0, 0.4)
    turn_rates: tuple[float, float, float] = (-math.pi / 6, 0.0, math.pi / 6)
    angular_mode: AngularMode = "rate"
    max_turn_rate: float = math.pi / 6
    robot_radius: float = 0.8
    robot_detect_radius: float = 0.5 * math.sqrt(1.25)
    goal_radius: float = 2.0
    sensor_range: float = 15.0
    n_obstacle_slots: int = 5
    n_robot_slots: int = 5
    vortex_core_radius: float = 0.5
    vortex_edge_speed: tuple[float, float] = (5.0, 10.0)

    def __post_init__(self) -> None:
        name = type(self).__name__
        _check_non_negative(name, drag=self.drag)
        _check_positive(
            name,
            dt=self.dt,
            max_speed=self.max_speed,
            max_turn_rate=self.max_turn_rate,
            robot_radius=self.robot_radius,
            robot_detect_radius=self.robot_detect_radius,
            goal_radius=self.goal_radius,
            sensor_range=self.sensor_range,
            vortex_core_radius=self.vortex_core_radius,
        )
        _check_count(
            name, n_substeps=self.n_substeps, n_obstacle_slots=self.n_obstacle_slots, n_robot_slots=self.n_robot_slots
        )
        if self.n_substeps == 0:
            raise ValueError(f"{name}.n_substeps must be >= 1, got 0")
        if len(self.accelerations) != 3 or len(self.turn_rates) != 3:
            raise ValueError(f"{name}: accelerations and turn_rates must have 3 values each (9 actions)")
        _check_finite(name, **{f"accelerations[{i}]": a for i, a in enumerate(self.accelerations)})
        _check_finite(name, **{f"turn_rates[{i}]": w for i, w in enumerate(self.turn_rates)})
        if self.angular_mode not in ("rate", "acceleration"):
            raise ValueError(f"{name}.angular_mode must be 'rate' or 'acceleration', got {self.angular_mode!r}")
        low, high = self.vortex_edge_speed
        _check_positive(name, vortex_edge_speed_low=low, vortex_edge_speed_high=high)
        if low > high:
            raise ValueError(f"{name}.vortex_edge_speed must be (low, high) with low <= high, got {self.vortex_edge_speed}")

    @property
    def decision_period(self) -> float:
        """Seconds of simulated time per decision."""
        return self.dt * self.n_substeps

    @property
    def observation_size(self) -> int:
        """Length of the ego observation: goal (2) + velocity (2) + obstacles (3 each) + robots (4 each)."""
        return 4 + 3 * self.n_obstacle_slots + 4 * self.n_robot_slots


MARITIME_PHYSICS = PhysicsConfig()
TERRESTRIAL_PHYSICS = PhysicsConfig(currents=False, drag=0.0)


@dataclass(frozen=True)
class RewardConfig:
    """
    Per-robot reward: ``time_penalty + progress_weight * (d_{t-1} - d_t)`` plus a terminal term.

    A robot that collides gets ``collision`` (which wins over ``goal`` if both happen in one step), a robot that
    arrives gets ``goal``. Inactive robots receive 0.
    """

    goal: float = 50.0
    collision: float = -100.0
    time_penalty: float = -0.1
    progress_weight: float = 1.0

    def __post_init__(self) -> None:
        _check_finite(
            type(self).__name__,
            goal=self.goal,
            collision=self.collision,
            time_penalty=self.time_penalty,
            progress_weight=self.progress_weight,
        )


#: Reward presets: the GUIDER paper's values (default) and the reference code's values.
REWARD_PRESETS: dict[str, RewardConfig] = {
    "paper": RewardConfig(),
    "reference": RewardConfig(goal=100.0, collision=-50.0, time_penalty=-1.0),
}


def reward_preset(name: str) -> RewardConfig:
    """Return a reward preset by name (``"paper"`` or ``"reference"``)."""
    try:
        return REWARD_PRESETS[name]
    except KeyError:
        raise ValueError(f"Unknown reward preset {name!r}; choose one of {sorted(REWARD_PRESETS)}") from None


@dataclass(frozen=True)
class SpawnRules:
    """
    Rejection-sampling rules for placing robots, vortices and obstacles (reference code values).

    :param robot_margin: Starts and goals are drawn in ``[margin, map_size - margin]^2`` (m).
    :param robot_spacing: Minimum distance between two starts and between two goals (m).
    :param clearance: Clear radius kept around every start and goal (m); a vortex keeps ``core + clearance``,
        an obstacle ``radius + clearance``.
    :param obstacle_margin: Obstacle centres are drawn in ``[margin, map_size - margin]^2`` (m).
    :param obstacle_radius: Radius of the static discs (m).
    :param vortex_relative_speed: ``v_rel_max`` of the same-direction vortex spacing rule (m/s).
    :param vortex_opposite_ratio: ``p`` of the opposite-direction vortex rule.
    :param max_draws: Bound on candidate draws per entity kind; past it, :class:`ScenarioError` names the rule.
    """

    robot_margin: float = 2.0
    robot_spacing: float = 5.0
    clearance: float = 5.0
    obstacle_margin: float = 5.0
    obstacle_radius: float = 1.0
    vortex_relative_speed: float = 1.0
    vortex_opposite_ratio: float = 0.8
    max_draws: int = 20_000

    def __post_init__(self) -> None:
        name = type(self).__name__
        _check_non_negative(
            name,
            robot_margin=self.robot_margin,
            robot_spacing=self.robot_spacing,
            clearance=self.clearance,
            obstacle_margin=self.obstacle_margin,
        )
        _check_positive(
            name,
            obstacle_radius=self.obstacle_radius,
            vortex_relative_speed=self.vortex_relative_speed,
            vortex_opposite_ratio=self.vortex_opposite_ratio,
        )
        _check_count(name, max_draws=self.max_draws)
        if self.max_draws == 0:
            raise ValueError(f"{name}.max_draws must be >= 1, got 0")


@dataclass(frozen=True)
class ScenarioConfig:
    """
    A request for one kind of scenario: how many of each entity, on which map, from which seed.

    :param n_robots: Robots (>= 1).
    :param n_obstacles: Static discs.
    :param n_vortices: Vortex cores (must be 0 for a world without currents).
    :param min_start_goal: Minimum start-to-goal distance of every robot (m).
    :param map_size: Side of the square map (m).
    :param seed: Seed of the scenario stream; ``None`` draws fresh entropy.
    :param spawn: The placement rules.
    """

    n_robots: int = 3
    n_obstacles: int = 2
    n_vortices: int = 2
    min_start_goal: float = 30.0
    map_size: float = 50.0
    seed: int | None = None
    spawn: SpawnRules = field(default_factory=SpawnRules)

    def __post_init__(self) -> None:
        name = type(self).__name__
        _check_count(name, n_robots=self.n_robots, n_obstacles=self.n_obstacles, n_vortices=self.n_vortices)
        if self.n_robots == 0:
            raise ValueError(f"{name}.n_robots must be >= 1, got 0")
        _check_non_negative(name, min_start_goal=self.min_start_goal)
        _check_positive(name, map_size=self.map_size)
        if self.seed is not None and (not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0):
            raise ValueError(f"{name}.seed must be None or a non-negative integer, got {self.seed!r}")
        if 2 * self.spawn.robot_margin >= self.map_size:
            raise ValueError(
                f"{name}.map_size={self.map_size} leaves no room inside the robot margin {self.spawn.robot_margin}"
            )

    def replace(self, **changes: object) -> ScenarioConfig:
        """Return a copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]


#: Physics of the named worlds.
WORLD_PHYSICS: dict[str, PhysicsConfig] = {"maritime": MARITIME_PHYSICS, "terrestrial": TERRESTRIAL_PHYSICS}


def resolve_world(
    world: str = "maritime",
    scenario: ScenarioConfig | None = None,
    physics: PhysicsConfig | None = None,
    rewards: RewardConfig | str | None = None,
) -> tuple[ScenarioConfig, PhysicsConfig, RewardConfig]:
    """
    Turn the user-facing world arguments into configs: the world name gives the physics (unless ``physics`` is
    given), the default scenario is ``ScenarioConfig()`` (without vortices when there are no currents), and a reward
    preset name gives the reward terms.
    """
    if world not in WORLD_PHYSICS:
        raise ValueError(f"Unknown world {world!r}; choose one of {sorted(WORLD_PHYSICS)}")
    if physics is None:
        physics = WORLD_PHYSICS[world]
    elif not isinstance(physics, PhysicsConfig):
        raise ValueError(f"physics must be a PhysicsConfig or None, got {type(physics).__name__}")
    if scenario is None:
        scenario = ScenarioConfig() if physics.currents else ScenarioConfig(n_vortices=0)
    elif not isinstance(scenario, ScenarioConfig):
        raise ValueError(f"scenario must be a ScenarioConfig or None, got {type(scenario).__name__}")
    if rewards is None or isinstance(rewards, str):
        rewards = reward_preset(rewards or "paper")
    elif not isinstance(rewards, RewardConfig):
        raise ValueError(f"rewards must be a RewardConfig, a preset name or None, got {type(rewards).__name__}")
    return scenario, physics, rewards
