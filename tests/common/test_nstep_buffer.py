"""n-step returns on the multi-robot (flat) replay buffers: MultiRobotNStepReplayBuffer and its Dict variant."""

import pickle
import warnings

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback

from guider_envs import Curriculum, CurriculumStage, ScenarioConfig
from sb3_guider import (
    IEQN,
    IQN,
    MultiRobotDictReplayBuffer,
    MultiRobotNStepDictReplayBuffer,
    MultiRobotNStepReplayBuffer,
    MultiRobotReplayBuffer,
    MultiRobotVecEnv,
)
from sb3_guider.common.buffers import multi_robot_n_step_buffer

OBS = spaces.Box(-np.inf, np.inf, (3,), np.float32)
DICT_OBS = spaces.Dict({"ego": spaces.Box(-np.inf, np.inf, (2,), np.float32), "t": spaces.Box(0, np.inf, (1,), np.float32)})
ACT = spaces.Discrete(9)
G = 0.9
SCENARIO = ScenarioConfig(n_robots=3, n_obstacles=0, n_vortices=0, min_start_goal=15, map_size=30)


def reward(slot: int, episode: int, t: int) -> float:
    return 1.0 + t + 10 * episode + 100 * slot


class Feed:
    """
    Feeds buffers as SB3's collect_rollouts does with a MultiRobotVecEnv. Slot ``s`` observes ``(s + 1, episode, t)``
    (so a real observation is never the zero placeholder) and gets ``reward(s, episode, t)``; a done slot's next
    observation is its terminal observation (SB3 puts ``info["terminal_observation"]`` there before ``add()``) and its
    next episode starts at its next active step. Events, one character per slot: ``.`` runs, ``T`` terminates, ``X`` is
    truncated (``TimeLimit.truncated``), ``-`` is inactive (zero observation, reward 0, ``info["active"] = False``).
    """

    def __init__(self, *buffers, as_dict: bool = False):
        self.buffers, self.as_dict = buffers, as_dict
        self.episode: dict[int, int] = {}
        self.t: dict[int, int] = {}
        self.log: dict[int, list[list[tuple]]] = {}  # per slot, per episode: (obs, action, reward, next_obs, done, timeout)

    def observation(self, slot: int, episode: int, t: int) -> list[float]:
        return [slot + 1.0, float(episode), float(t)]

    def restart(self) -> None:
        """Every slot starts a new episode without a done (what a VecEnv reset in a new learn() looks like)."""
        for slot in self.episode:
            if self.t[slot] > 0:
                self.episode[slot] += 1
                self.t[slot] = 0

    def step(self, events: str) -> None:
        n = len(events)
        obs, next_obs = np.zeros((n, 3), np.float32), np.zeros((n, 3), np.float32)
        actions, rewards, dones = np.zeros(n, np.int64), np.zeros(n), np.zeros(n, bool)
        infos: list[dict] = []
        for slot, event in enumerate(events):
            if event == "-":
                infos.append({"active": False})
                continue
            e, t = self.episode.setdefault(slot, 0), self.t.setdefault(slot, 0)
            if t == 0:
                self.log.setdefault(slot, []).append([])
            obs[slot], next_obs[slot] = self.observation(slot, e, t), self.observation(slot, e, t + 1)
            actions[slot], rewards[slot], dones[slot] = (slot + t) % 9, reward(slot, e, t), event in "TX"
            infos.append({"active": True})
            if dones[slot]:
                infos[slot]["TimeLimit.truncated"] = event == "X"
                infos[slot]["terminal_observation"] = next_obs[slot].copy()
                self.episode[slot], self.t[slot] = e + 1, 0
            else:
                self.t[slot] = t + 1
            step = (obs[slot].copy(), actions[slot], rewards[slot], next_obs[slot].copy(), dones[slot], event == "X")
            self.log[slot][-1].append(step)
        for buffer in self.buffers:
            if self.as_dict:
                buffer.add(self.split(obs), self.split(next_obs), actions, rewards, dones, infos)
            else:
                buffer.add(obs.copy(), next_obs.copy(), actions, rewards, dones, infos)

    @staticmethod
    def split(obs: np.ndarray) -> dict[str, np.ndarray]:
        return {"ego": obs[:, :2].copy(), "t": obs[:, 2:].copy()}


def script(*columns: str) -> list[str]:
    """Per-slot event strings (spaces ignored) -> per-step event strings."""
    columns = tuple(c.replace(" ", "") for c in columns)
    assert len({len(c) for c in columns}) == 1
    return ["".join(step) for step in zip(*columns, strict=True)]


def stored(buffer) -> list[tuple]:
    """The stored rows, oldest first: (obs, action, return, next_obs, done, timeout, discount)."""
    order = np.arange(buffer.pos) if not buffer.full else (buffer.pos + np.arange(buffer.buffer_size)) % buffer.buffer_size
    return [
        (
            tuple(buffer.observations[i, 0].astype(int)),
            int(buffer.actions[i, 0, 0]),
            float(buffer.rewards[i, 0]),
            tuple(buffer.next_observations[i, 0].astype(int)),
            bool(buffer.dones[i, 0]),
            bool(buffer.timeouts[i, 0]),
            float(buffer.discounts[i, 0]),
        )
        for i in order
    ]


def make(n_slots: int = 2, n_steps: int = 3, size: int = 100, **kwargs) -> MultiRobotNStepReplayBuffer:
    return MultiRobotNStepReplayBuffer(size, OBS, ACT, device="cpu", n_envs=n_slots, n_steps=n_steps, gamma=G, **kwargs)


def assert_rows(rows: list[tuple], expected: list[tuple]) -> None:
    assert len(rows) == len(expected)
    for row, want in zip(rows, expected, strict=True):
        assert row[:2] == want[:2] and row[3:6] == want[3:6], (row, want)
        assert row[2] == pytest.approx(want[2], rel=1e-6) and row[6] == pytest.approx(want[6], rel=1e-6), (row, want)


def test_long_episode_writes_full_windows_and_keeps_the_last_steps_pending():
    buffer = make()
    feed = Feed(buffer)
    for _ in range(6):
        feed.step(".-")
    # Step t is written once r_{t+2} is known: R = r_t + γ r_{t+1} + γ² r_{t+2}, next obs = obs_{t+3}, discount γ³
    assert_rows(
        stored(buffer),
        [((1, 0, t), t % 9, (t + 1) + G * (t + 2) + G**2 * (t + 3), (1, 0, t + 3), False, False, G**3) for t in range(4)],
    )
    np.testing.assert_array_equal(buffer.pending_steps, [2, 0])  # steps 4 and 5 wait for their rewards


def test_termination_inside_the_window_flushes_shortened_returns_without_bootstrap():
    buffer = make()
    feed = Feed(buffer)
    for events in [".-"] * 4 + ["T-", "--", ".-", "T-"]:
        feed.step(events)
    terminal = (1, 0, 5)
    assert_rows(
        stored(buffer),
        [
            ((1, 0, 0), 0, 1 + G * 2 + G**2 * 3, (1, 0, 3), False, False, G**3),
            ((1, 0, 1), 1, 2 + G * 3 + G**2 * 4, (1, 0, 4), False, False, G**3),
            ((1, 0, 2), 2, 3 + G * 4 + G**2 * 5, terminal, True, False, G**3),
            ((1, 0, 3), 3, 4 + G * 5, terminal, True, False, G**2),
            ((1, 0, 4), 4, 5, terminal, True, False, G),
            # The next (2-step) episode: shorter than the window, never mixed with the previous one
            ((1, 1, 0), 0, 11 + G * 12, (1, 1, 2), True, False, G**2),
            ((1, 1, 1), 1, 12, (1, 1, 2), True, False, G),
        ],
    )
    np.testing.assert_array_equal(buffer.pending_steps, [0, 0])
    batch = buffer._get_samples(np.arange(buffer.pos))
    np.testing.assert_array_equal(batch.dones.flatten().numpy(), [0, 0, 1, 1, 1, 1, 1])
    np.testing.assert_allclose(batch.discounts.flatten().numpy(), [G**3] * 3 + [G**2, G, G**2, G], rtol=1e-6)


@pytest.mark.parametrize("handle_timeout_termination", [True, False])
def test_truncation_inside_the_window_bootstraps_from_the_terminal_observation(handle_timeout_termination: bool):
    buffer = make(handle_timeout_termination=handle_timeout_termination)
    feed = Feed(buffer)
    for events in ["..", "..", "..", "X."]:
        feed.step(events)
    slot_0 = [row for row in stored(buffer) if row[0][0] == 1]
    terminal = (1, 0, 4)
    assert_rows(
        slot_0,
        [
            ((1, 0, 0), 0, 1 + G * 2 + G**2 * 3, (1, 0, 3), False, False, G**3),
            ((1, 0, 1), 1, 2 + G * 3 + G**2 * 4, terminal, True, handle_timeout_termination, G**3),
            ((1, 0, 2), 2, 3 + G * 4, terminal, True, handle_timeout_termination, G**2),
            ((1, 0, 3), 3, 4, terminal, True, handle_timeout_termination, G),
        ],
    )
    np.testing.assert_array_equal(buffer.pending_steps, [0, 2])
    batch = buffer._get_samples(np.arange(buffer.pos))
    from_slot_0 = batch.observations[:, 0].numpy() == 1
    # Sampled as SB3 does: a timeout is not a termination (target r + γ^k Z(terminal obs)), unless not handled
    expected_done = [0, 0, 0, 0] if handle_timeout_termination else [0, 1, 1, 1]
    np.testing.assert_array_equal(batch.dones[from_slot_0].flatten().numpy(), expected_done)
    np.testing.assert_allclose(batch.discounts[from_slot_0].flatten().numpy(), [G**3, G**3, G**2, G], rtol=1e-6)
    np.testing.assert_array_equal(batch.next_observations[from_slot_0][1:].numpy(), [terminal] * 3)


def test_inactive_and_padding_slots_are_never_written():
    buffer = make(n_slots=3)
    feed = Feed(buffer)
    # slot 1 finishes early and idles until its world resets; slot 2 is padding
    for events in script(".......T", "..T-----", "--------") + script("..", "..", "--"):
        feed.step(events)
    rows = stored(buffer)
    assert {row[0][0] for row in rows} == {1, 2} and {row[3][0] for row in rows} == {1, 2}
    assert len(rows) + buffer.pending_steps.sum() == 8 + 3 + 2 + 2  # every active step, once
    slot_1 = [row for row in rows if row[0][0] == 2]
    assert [row[0] for row in slot_1] == [(2, 0, 0), (2, 0, 1), (2, 0, 2)]
    assert slot_1[0][2] == pytest.approx(101 + G * 102 + G**2 * 103)


def expected_transitions(log: dict[int, list[list[tuple]]], n_steps: int) -> dict[int, list[tuple]]:
    """Reference n-step transitions from per-slot episode logs (ended episodes fully, running ones up to len - n)."""
    out: dict[int, list[tuple]] = {}
    for slot, episodes in log.items():
        out[slot] = []
        for steps in episodes:
            ended = bool(steps) and steps[-1][4]
            for t in range(len(steps)):
                k = min(n_steps, len(steps) - t)
                if k < n_steps and not ended:
                    break
                last = steps[t + k - 1]
                ret = sum(G**j * steps[t + j][2] for j in range(k))
                out[slot].append(
                    (tuple(steps[t][0].astype(int)), int(steps[t][1]), ret, tuple(last[3].astype(int)), last[4], last[5], G**k)
                )
    return out


@pytest.mark.parametrize("n_steps", [2, 3, 5])
def test_slots_interleaving_at_different_speeds_match_a_per_slot_reference(n_steps: int):
    buffer = make(n_slots=3, n_steps=n_steps, size=1000)
    feed = Feed(buffer)
    events = script(
        "......T-- ......T-- ......T-- .....",  # long episodes, idle while the world finishes
        ".X .T .X .T .X .T .X .T .X .T .X .T .X .T ....",  # short episodes, no idling
        "--- ...X - T - ..T -- .......X ...T . ....",  # late start, irregular lengths and gaps
    )
    for step in events:
        feed.step(step)
    rows = stored(buffer)
    reference = expected_transitions(feed.log, n_steps)
    for slot in range(3):
        # each slot's transitions, in its own time order (the buffer interleaves the slots)
        assert_rows([row for row in rows if row[0][0] == slot + 1], reference[slot])
    assert len(rows) == sum(len(v) for v in reference.values())
    active_steps = sum(len(steps) for episodes in feed.log.values() for steps in episodes)
    assert len(rows) + buffer.pending_steps.sum() == active_steps


def test_n_steps_1_equals_multi_robot_replay_buffer():
    rng = np.random.default_rng(0)
    one_step = MultiRobotReplayBuffer(16, OBS, ACT, device="cpu", n_envs=3)
    n_step = make(n_slots=3, n_steps=1, size=16)
    feed = Feed(one_step, n_step)
    for _ in range(40):
        feed.step("".join(rng.choice(list("....TX-"), size=3)))
    assert n_step.full and (n_step.pos, n_step.full) == (one_step.pos, one_step.full)
    for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        np.testing.assert_array_equal(getattr(n_step, name), getattr(one_step, name), err_msg=name)
    np.testing.assert_allclose(n_step.discounts, G)
    np.testing.assert_array_equal(n_step.pending_steps, [0, 0, 0])
    np.random.seed(0)  # noqa: NPY002  (SB3 buffers sample from the legacy global generator)
    a = one_step.sample(32)
    np.random.seed(0)  # noqa: NPY002
    b = n_step.sample(32)
    for name in ("observations", "actions", "next_observations", "dones", "rewards"):
        th.testing.assert_close(getattr(b, name), getattr(a, name))
    assert a.discounts is None and th.allclose(b.discounts, th.full((32, 1), G))


def test_broken_chains_inactive_without_done_and_slot_count_changes_flush_with_bootstrap():
    buffer = make(n_slots=2)
    feed = Feed(buffer)
    for events in ["..", ".."]:
        feed.step(events)
    assert buffer.pos == 0 and list(buffer.pending_steps) == [2, 2]
    # A reset without done (a new learn()): the next observations do not continue the queues
    feed.restart()
    feed.step(".-")  # slot 1 also goes inactive without a done
    assert_rows(
        stored(buffer),
        [
            ((1, 0, 0), 0, 1 + G * 2, (1, 0, 2), False, False, G**2),
            ((1, 0, 1), 1, 2, (1, 0, 2), False, False, G),
            ((2, 0, 0), 1, 101 + G * 102, (2, 0, 2), False, False, G**2),
            ((2, 0, 1), 2, 102, (2, 0, 2), False, False, G),
        ],
    )
    assert list(buffer.pending_steps) == [1, 0]  # the new episode's first step
    # The same buffer on a VecEnv with three slots: the pending step is written first
    feed.step("...")
    assert stored(buffer)[4][0] == (1, 1, 0) and stored(buffer)[4][6] == pytest.approx(G)
    assert list(buffer.pending_steps) == [1, 1, 1]
    buffer.flush()
    assert list(buffer.pending_steps) == [0, 0, 0] and buffer.pos == 8


def test_pickled_buffer_keeps_its_pending_queues(tmp_path):
    reference, buffer = make(), make()
    feed_ref, feed = Feed(reference), Feed(buffer)
    for events in ["..", "..", "X."]:
        feed_ref.step(events)
        feed.step(events)
    path = tmp_path / "buffer.pkl"
    path.write_bytes(pickle.dumps(buffer))
    loaded = pickle.loads(path.read_bytes())
    np.testing.assert_array_equal(loaded.pending_steps, [0, 2])
    feed.buffers = (loaded,)
    for events in ["..", "T."]:  # the chain continues: same transitions as without the round trip
        feed_ref.step(events)
        feed.step(events)
    assert stored(loaded) == stored(reference)


def test_dict_variant():
    buffer = MultiRobotNStepDictReplayBuffer(50, DICT_OBS, ACT, device="cpu", n_envs=2, n_steps=2, gamma=G)
    feed = Feed(buffer, as_dict=True)
    for events in ["..", ".T"]:
        feed.step(events)
    ego, t = buffer.observations["ego"][: buffer.pos, 0], buffer.observations["t"][: buffer.pos, 0, 0]
    # slot 0 writes step 0 when step 1 is known, slot 1 ends at step 1
    np.testing.assert_array_equal(ego, [[1, 0], [2, 0], [2, 0]])
    np.testing.assert_array_equal(t, [0, 0, 1])
    np.testing.assert_allclose(buffer.rewards[: buffer.pos, 0], [1 + G * 2, 101 + G * 102, 102], rtol=1e-6)
    np.testing.assert_array_equal(buffer.next_observations["t"][: buffer.pos, 0, 0], [2, 2, 2])
    np.testing.assert_allclose(buffer.discounts[: buffer.pos, 0], [G**2, G**2, G], rtol=1e-6)
    np.testing.assert_array_equal(buffer.pending_steps, [1, 0])
    batch = buffer.sample(8)
    assert batch.observations["ego"].shape == (8, 2) and batch.discounts.shape == (8, 1)


def test_rejects_bad_settings():
    with pytest.raises(ValueError, match="n_steps"):
        make(n_steps=0)
    with pytest.raises(ValueError, match="gamma"):
        MultiRobotNStepReplayBuffer(10, OBS, ACT, gamma=1.5)
    with pytest.raises(ValueError, match="optimize_memory_usage"):
        MultiRobotNStepReplayBuffer(10, OBS, ACT, optimize_memory_usage=True, handle_timeout_termination=False)


def test_buffer_selection():
    assert multi_robot_n_step_buffer(MultiRobotReplayBuffer, {}, 1, G) == (MultiRobotReplayBuffer, {})
    assert multi_robot_n_step_buffer(None, {}, 3, G) == (None, {})  # SB3 picks its NStepReplayBuffer
    kwargs = {"handle_timeout_termination": False}
    chosen = multi_robot_n_step_buffer(MultiRobotDictReplayBuffer, kwargs, 3, G)
    assert chosen == (MultiRobotNStepDictReplayBuffer, {"handle_timeout_termination": False, "n_steps": 3, "gamma": G})
    assert kwargs == {"handle_timeout_termination": False}  # not modified
    # Given directly: the buffer's own n_steps unless the algorithm sets one, the algorithm's gamma by default
    assert multi_robot_n_step_buffer(MultiRobotNStepReplayBuffer, {"n_steps": 4}, 1, G)[1] == {"n_steps": 4, "gamma": G}
    with pytest.raises(ValueError, match="disagrees"):
        multi_robot_n_step_buffer(MultiRobotNStepReplayBuffer, {"n_steps": 4}, 3, G)


class CountActive(BaseCallback):
    def __init__(self):
        super().__init__()
        self.active = 0

    def _on_step(self) -> bool:
        self.active += sum(info.get("active", True) for info in self.locals["infos"])
        return True


def test_iqn_learns_with_n_steps_on_a_multi_robot_vec_env(tmp_path):
    th.set_num_threads(1)
    venv = MultiRobotVecEnv("terrestrial", SCENARIO, n_slots=7, max_steps=15, seed=0)  # 2 worlds x 3 robots + 1 padding
    kwargs = {"learning_starts": 140, "buffer_size": 5000, "train_freq": 7, "policy_kwargs": {"net_arch": [16]}, "seed": 0}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = IQN("MlpPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer, n_steps=3, device="cpu", **kwargs)
    assert not [w for w in caught if "is ignored" in str(w.message)]  # SB3's "n_steps is ignored" warning is not due
    buffer = model.replay_buffer
    assert isinstance(buffer, MultiRobotNStepReplayBuffer) and (buffer.n_steps, buffer.gamma) == (3, model.gamma)
    counter = CountActive()
    model.learn(700, callback=counter)
    assert model._n_updates > 0
    assert buffer.size() + buffer.pending_steps.sum() == counter.active  # every active slot step once, padding never
    assert not np.any(np.all(buffer.observations[: buffer.size(), 0] == 0, axis=1))
    np.random.seed(0)  # noqa: NPY002  (SB3 buffers sample from the legacy global generator)
    batch = buffer.sample(256)
    discounts = batch.discounts.flatten().numpy()
    assert np.all((discounts >= model.gamma**3 - 1e-6) & (discounts <= model.gamma + 1e-6))
    assert np.isclose(discounts, model.gamma**3).any() and (discounts > model.gamma**3 + 1e-6).any()
    # The buffer round-trips through save/load_replay_buffer and keeps being filled
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    model.save(tmp_path / "model.zip")
    loaded = IQN.load(tmp_path / "model.zip", env=venv, device="cpu")
    assert isinstance(loaded.replay_buffer, MultiRobotNStepReplayBuffer)  # rebuilt from the saved class and kwargs
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")
    assert loaded.replay_buffer.size() == buffer.size()
    np.testing.assert_array_equal(loaded.replay_buffer.pending_steps, buffer.pending_steps)
    loaded.learn(70)
    assert loaded.replay_buffer.size() > buffer.size()
    # IEQN shares IQN's buffer selection
    ieqn = IEQN("MlpPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer, n_steps=2, device="cpu", **kwargs)
    assert isinstance(ieqn.replay_buffer, MultiRobotNStepReplayBuffer) and ieqn.replay_buffer.n_steps == 2


def test_curriculum_stage_change_flushes_every_queue():
    stages = [CurriculumStage(0, SCENARIO), CurriculumStage(20, ScenarioConfig(n_robots=2, n_obstacles=0, n_vortices=0))]
    venv = MultiRobotVecEnv("terrestrial", n_slots=6, curriculum=Curriculum(stages), max_steps=200, seed=0)
    buffer = MultiRobotNStepReplayBuffer(1000, venv.observation_space, venv.action_space, device="cpu", n_envs=6, n_steps=5)
    obs, rng, changed = venv.reset(), np.random.default_rng(0), False
    for _ in range(12):  # 2 worlds: the stage changes at the 10th step
        actions = rng.integers(0, 9, venv.num_envs)
        new_obs, rewards, dones, infos = venv.step(actions)
        next_obs = new_obs.copy()
        for slot in np.flatnonzero(dones):  # as SB3's _store_transition
            next_obs[slot] = infos[slot]["terminal_observation"]
        buffer.add(obs, next_obs, actions, rewards, dones, infos)
        obs = new_obs
        if venv.joint_steps == 20:
            changed = True
            assert dones.sum() == 6  # every robot under way ends its episode (TimeLimit.truncated)
            np.testing.assert_array_equal(buffer.pending_steps, 0)  # no n-step transition spans two stages
    assert changed and venv.n_robots == 2 and buffer.pending_steps.sum() > 0
