"""Long jobs show progress: guider reproduce lets a unit run alone draw its own bar (its --no-progress, part of the
unit's hash, is dropped at run time) and keeps bars out of the log files of units run side by side."""

from pathlib import Path

from sb3_guider.commands import reproduce as rep
from sb3_guider.common.stages import StageLog


def test_a_unit_run_alone_shows_its_own_bar(tmp_path, capsys):
    seen = []
    out = tmp_path / "run"
    argv = ["evaluate", "--protocol", "p.yml", "--out", str(out / "eval"), "--no-progress"]
    unit = rep.Unit("maritime/evaluate", "evaluate", argv, out=out)
    digest = unit.digest()
    assert rep.run_unit(unit, StageLog(tmp_path / "stages.json"), 1, 1, lambda argv: seen.append(argv) or 0) == "ran"
    assert seen == [argv[:-1]]  # no --no-progress: the bar goes to this terminal's stderr
    assert unit.digest() == digest and "--no-progress" in unit.argv  # the hash (and the resume) is unchanged
    assert "[reproduce 1/1] maritime/evaluate" in capsys.readouterr().out
    assert rep._with_progress(["evolve", "--no-progress"]) == ["evolve", "--no-progress"]  # other commands: untouched


def test_units_side_by_side_draw_no_bars_in_their_logs(tmp_path, monkeypatch):
    class Pool:  # runs the submitted work in this process
        def __init__(self, *args, **kwargs):
            pass

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return False

        def submit(self, fn, *args):
            from concurrent.futures import Future

            future = Future()
            future.set_result(fn(*args))
            return future

    seen = []
    monkeypatch.setattr(rep, "ProcessPoolExecutor", Pool)
    out = tmp_path / "run"
    units = [rep.Unit(f"maritime/train/iqn_s{s}", "train", ["train", "--seed", str(s)], out=out) for s in (0, 1)]

    def dispatch(argv):  # what the parser hands the runner
        seen.append(argv)
        return 0

    rep.run_units_side_by_side(units, StageLog(tmp_path / "stages.json"), 1, 2, 2, Path(tmp_path / "logs"), dispatch)
    assert sorted(seen) == [["train", "--seed", "0", "--no-progress"], ["train", "--seed", "1", "--no-progress"]]
