import json

from sb3_guider.common.stages import StageLog


def test_two_logs_on_one_file_keep_each_others_entries(tmp_path):
    path = tmp_path / "stages.json"
    first, second = StageLog(path), StageLog(path)  # two pieces of a run, started side by side
    first.begin("maritime/train/iqn_s0", "aaa")
    second.begin("maritime/evolve", "bbb")
    first.mark("maritime/train/iqn_s0", "aaa", {"argv": ["train"]}, 1.0, {})
    second.mark("maritime/evolve", "bbb", {"argv": ["evolve"]}, 2.0, {})
    entries = json.loads(path.read_text())
    assert set(entries) == {"maritime/train/iqn_s0", "maritime/evolve"}
    assert all("finished" in entry for entry in entries.values())
    assert StageLog(path).finished("maritime/train/iqn_s0", "aaa") and first.finished("maritime/evolve", "bbb")
    second.start("maritime/train/iqn_s0")  # forgetting one unit leaves the other
    assert set(json.loads(path.read_text())) == {"maritime/evolve"}
    assert not list(tmp_path.glob("*.tmp"))


def test_start_forgets_the_later_stages_of_an_order(tmp_path):
    path = tmp_path / "stages.json"
    log = StageLog(path, order=["snapshots", "labels", "pgm"])
    for stage in ("snapshots", "labels", "pgm"):
        log.mark(stage, "h", {}, 0.0, {})
    log.start("labels")
    assert set(json.loads(path.read_text())) == {"snapshots"}
