import numpy as np

from guider_envs import TERRESTRIAL_PHYSICS, BatchedWorld, Scenario, ScenarioConfig
from sb3_guider.guidance import FINE_TO_COARSE, Label, PlannerTeacher, RandomPolicy, Snapshot, Teacher, drive_fleet


def _obs(goal, velocity=(1.5, 0.0), obstacles=(), robots=()):
    obs = np.zeros(39, dtype=np.float32)
    obs[0:2], obs[2:4] = goal, velocity
    for i, o in enumerate(obstacles):
        obs[4 + 3 * i : 7 + 3 * i] = o
    for i, r in enumerate(robots):
        obs[19 + 4 * i : 23 + 4 * i] = r
    return obs


def test_is_a_teacher_with_stable_identity():
    teacher = PlannerTeacher()
    assert isinstance(teacher, Teacher)
    assert teacher.identity == PlannerTeacher().identity
    assert teacher.identity.startswith("planner-v1:")


def test_goes_for_the_goal_in_open_space():
    teacher = PlannerTeacher()
    left, right, ahead = _obs((5.0, 20.0)), _obs((5.0, -20.0)), _obs((30.0, 0.0), velocity=(0.5, 0.0))
    labels = teacher.label([Snapshot(left), Snapshot(right), Snapshot(ahead)])
    assert all(isinstance(lab, Label) for lab in labels)
    assert [FINE_TO_COARSE[lab.action] for lab in labels] == [2, 0, 1]  # Left, Right, Straight (y is left)
    assert labels[2].action == 7  # accelerate towards a goal dead ahead
    assert all(0.0 <= lab.confidence <= 1.0 for lab in labels)
    assert "score" in labels[0].rationale


def test_avoids_an_obstacle_dead_ahead():
    teacher = PlannerTeacher(physics=TERRESTRIAL_PHYSICS)
    obs = _obs((30.0, 0.0), velocity=(2.0, 0.0), obstacles=[(6.0, 0.0, 1.0)])
    action = int(teacher.predict(obs)[0])
    _, _, scores, diag = teacher.decide(obs[None])
    assert action != 7 and scores[0, action] > scores[0, 7] + 1.0  # not "full ahead"
    assert not diag["collides"][0, action]
    # closed loop: the obstacle sits on the straight line to the goal, 6 m ahead; the robot gets round it
    scenario = Scenario(
        starts=np.array([[10.0, 25.0]]),
        goals=np.array([[40.0, 25.0]]),
        headings=np.array([0.0]),
        speeds=np.array([2.0]),
        obstacles=np.array([[16.0, 25.0]]),
        obstacle_radii=np.array([1.0]),
        vortex_centers=np.zeros((0, 2)),
        vortex_edge_speeds=np.zeros(0),
        vortex_clockwise=np.zeros(0, dtype=bool),
    )
    world = BatchedWorld(1, ScenarioConfig(n_robots=1, n_obstacles=1, n_vortices=0), TERRESTRIAL_PHYSICS, max_steps=200)
    world.load_scenario(0, scenario)
    obs = world.observe()
    min_gap = np.inf
    while world.active.any():
        obs = world.step(teacher.predict(obs[0])[0][None]).observations
        min_gap = min(min_gap, abs(world.positions[0, 0] - (16.0 + 25.0j)) - 1.8)
    assert world.reached[0, 0] and not world.collided[0, 0]
    assert min_gap > 0.2
    # a robot coming head-on is not met head-on either
    obs = _obs((30.0, 0.0), velocity=(1.5, 0.0), robots=[(8.0, 0.0, -1.5, 0.0)])
    _, _, scores, diag = teacher.decide(obs[None])
    assert diag["collides"][0, 7] or scores[0, 7] < scores.max() - 1.0
    assert not diag["collides"][0, int(scores.argmax())]


def test_drives_robots_to_goals_better_than_random():
    scenario = ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=0, min_start_goal=20.0)
    planner = drive_fleet(
        PlannerTeacher(physics=TERRESTRIAL_PHYSICS), scenario, TERRESTRIAL_PHYSICS, n_episodes=3, max_steps=150
    )
    rand = drive_fleet(RandomPolicy(0), scenario, TERRESTRIAL_PHYSICS, n_episodes=3, max_steps=150)
    assert planner["success_rate"] >= 0.75
    assert planner["success_rate"] > rand["success_rate"] + 0.5
    assert planner["collision_rate"] <= 0.15
