import numpy as np
import pytest

from guider_envs import ScenarioConfig, Situation
from sb3_guider.baselines import IAPFController
from sb3_guider.guidance import (
    Label,
    LabelFailure,
    LabelStore,
    PlannerTeacher,
    RandomPolicy,
    Snapshot,
    collect_snapshots,
    label_snapshots,
    load_snapshots,
    save_snapshots,
)


def test_collect_deduplicated_and_sized():
    stages = [ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=2), ScenarioConfig(n_robots=5, n_obstacles=2, n_vortices=2)]
    snaps = collect_snapshots(RandomPolicy(3), 200, curriculum=stages, n_worlds=2, record_prob=1.0, seed=3)
    assert len(snaps) == 200
    assert len({s.key for s in snaps}) == 200
    assert {s.meta["stage"] for s in snaps} == {0, 1}
    assert isinstance(snaps[0].situation, Situation)
    assert snaps[0].obs.shape == (39,)
    again = collect_snapshots(RandomPolicy(3), 200, curriculum=stages, n_worlds=2, record_prob=1.0, seed=3)
    assert [s.key for s in again] == [s.key for s in snaps]  # reproducible


def test_snapshot_key_rounding():
    obs = np.zeros(39, dtype=np.float32)
    obs[0] = 10.0
    other = obs.copy()
    other[0] += 1e-5
    assert Snapshot(obs).key == Snapshot(other).key
    other[0] += 0.01
    assert Snapshot(obs).key != Snapshot(other).key


def test_save_load_snapshots(tmp_path):
    snaps = collect_snapshots(IAPFController(), 30, curriculum=[ScenarioConfig()], n_worlds=1, seed=0)
    back = load_snapshots(save_snapshots(snaps, tmp_path / "s.npz"))
    assert [s.key for s in back] == [s.key for s in snaps]
    assert back[0].meta == snaps[0].meta


class CountingTeacher:
    """Labels action = robot slot count; crashes after ``crash_after`` batches; fails every 7th snapshot."""

    identity = "counting-v1"

    def __init__(self, crash_after=None):
        self.crash_after = crash_after
        self.calls = 0
        self.seen = []

    def label(self, snapshots):
        if self.crash_after is not None and self.calls >= self.crash_after:
            raise KeyboardInterrupt  # a Ctrl-C in the middle of a run
        self.calls += 1
        self.seen.extend(s.key for s in snapshots)
        out = []
        for s in snapshots:
            if int(abs(s.obs[0]) * 1000) % 7 == 0:
                out.append(LabelFailure("unparseable reply", raw="???"))
            else:
                out.append(Label(int(abs(s.obs[0]) * 1000) % 9, 0.5, "because"))
        return out


def _snaps(n):
    rng = np.random.default_rng(0)
    return [Snapshot(rng.normal(size=39).astype(np.float32)) for _ in range(n)]


def test_store_resume_after_crash(tmp_path):
    path = tmp_path / "labels.sqlite"
    snaps = _snaps(100)
    crashing = CountingTeacher(crash_after=3)
    with pytest.raises(KeyboardInterrupt):
        label_snapshots(crashing, snaps, path, batch_size=10, progress=False)
    with LabelStore(path) as store:
        counts = store.counts("counting-v1")
    assert counts["labels"] + counts["failures"] == 30  # the three finished batches survived

    resumed = CountingTeacher()
    stats = label_snapshots(resumed, snaps, path, batch_size=10, progress=True)
    assert stats["skipped"] == 30
    assert len(resumed.seen) == 70
    assert not set(resumed.seen) & set(crashing.seen)  # nothing labelled twice
    with LabelStore(path) as store:
        counts = store.counts("counting-v1")
        assert counts["labels"] + counts["failures"] == 100
        assert counts["failures"] == len(list(store.failures("counting-v1"))) > 0
        data = store.load("counting-v1")
        assert len(data) == counts["labels"]
        assert data.obs.shape == (counts["labels"], 39)
        assert store.rationale(data.keys[0], "counting-v1") == "because"
    # a third run has nothing to do; failures are retried only on request
    assert label_snapshots(CountingTeacher(), snaps, path, progress=False)["skipped"] == 100
    retry = CountingTeacher()
    stats = label_snapshots(retry, snaps, path, retry_failures=True, progress=False)
    assert len(retry.seen) == counts["failures"]


def test_store_separates_teachers(tmp_path):
    snaps = _snaps(5)

    class Other(CountingTeacher):
        identity = "other-v1"

    with LabelStore(tmp_path / "l.sqlite") as store:
        label_snapshots(CountingTeacher(), snaps, store, progress=False)
        label_snapshots(Other(), snaps, store, progress=False)
        assert store.teachers() == ["counting-v1", "other-v1"]


def test_label_validation():
    with pytest.raises(ValueError, match="action"):
        Label(9, 0.5)
    with pytest.raises(ValueError, match="confidence"):
        Label(1, 1.5)
    assert Label(5, 1.0).coarse == 2


def test_behaviour_names_resolve_through_the_method_registry(tmp_path):
    from sb3_guider.baselines import IAPFController
    from sb3_guider.evaluation import build_behaviour
    from sb3_guider.guidance import RandomPolicy

    assert isinstance(build_behaviour("random", 0), RandomPolicy)
    assert isinstance(build_behaviour("iapf"), IAPFController)
    assert build_behaviour("planner", world="terrestrial").physics.currents is False
    policy = RandomPolicy(1)
    assert build_behaviour(policy) is policy
    with pytest.raises(ValueError, match=r"unknown behaviour policy 'nope'.*iapf"):
        build_behaviour("nope")
    with pytest.raises(ValueError, match="needs arguments"):
        build_behaviour("iqn")  # a method that needs a checkpoint
    snaps = collect_snapshots(
        PlannerTeacher(), 20, curriculum=[ScenarioConfig()], n_worlds=1, seed=0, behaviour_name="planner"
    )
    assert len(snaps) == 20 and snaps[0].meta["behaviour"] == "planner"
    assert collect_snapshots(RandomPolicy(0), 5, n_worlds=1, seed=0)[0].meta["behaviour"] == "RandomPolicy"


def test_snapshot_collection_shows_a_progress_bar(capsys):
    from sb3_guider.guidance import collect_snapshots

    snaps = collect_snapshots(RandomPolicy(0), 30, n_worlds=2, seed=0, progress=True)
    assert len(snaps) == 30
    err = capsys.readouterr().err
    assert "snapshots" in err and "30/30" in err
    collect_snapshots(RandomPolicy(0), 10, n_worlds=2, seed=0)
    assert capsys.readouterr().err == ""
