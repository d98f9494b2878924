import json

import pytest

from sb3_guider.cli import main
from sb3_guider.experiments.distillation import PAPER_VALIDATION, format_summary
from sb3_guider.guidance import PolicyGuidanceModel

FILES = ("snapshots.npz", "labels.sqlite", "pgm.pt", "validation.json", "reliability.png", "stages.json")


def _distill(out, capsys, *extra):
    code = main(
        ["distill", "--env", "terrestrial", "--out", str(out), "--snapshots", "300", "--epochs", "2", "--no-progress", *extra]
    )
    text = capsys.readouterr().out
    return code, json.loads(text.strip().splitlines()[-1]), text


def test_distill_end_to_end_skips_finished_stages_and_reruns_changed_ones(tmp_path, capsys):
    code, result, text = _distill(tmp_path, capsys)
    assert code == 0 and result["ran"] == ["collect", "label", "train", "validate"]
    assert all((tmp_path / f).is_file() for f in FILES)
    assert "paper" in text and "rejection" in text and f"{PAPER_VALIDATION['fine_accuracy']:.2f} %" in text
    report = json.loads((tmp_path / "validation.json").read_text())
    assert report["n"] == 60  # 20 % of 300 labelled snapshots held out
    assert abs(report["fine_coverage"] + report["coarse_coverage"] + report["rejection_rate"] - 1) < 1e-9
    assert set(report["inference_ms"]["torch"]) == {"1", "12"}
    stages = json.loads((tmp_path / "stages.json").read_text())
    assert list(stages) == ["collect", "label", "train", "validate"]
    assert stages["train"]["n_train"] == 240 and len(stages["train"]["losses"]) == 2
    mtimes = {f: (tmp_path / f).stat().st_mtime_ns for f in ("snapshots.npz", "pgm.pt", "validation.json")}

    code, result, text = _distill(tmp_path, capsys)  # same config: everything skipped
    assert code == 0 and result["ran"] == [] and text.count(", skipped") == 4
    assert {f: (tmp_path / f).stat().st_mtime_ns for f in mtimes} == mtimes
    assert json.loads((tmp_path / "stages.json").read_text()) == stages

    code, result, _ = _distill(tmp_path, capsys, "--epochs", "3", "--d-model", "16", "--n-layers", "2")  # train + validate
    assert code == 0 and result["ran"] == ["train", "validate"]
    config = PolicyGuidanceModel.load(tmp_path / "pgm.pt").config
    assert (config.d_model, config.n_layers, config.d_ff) == (16, 2, 64)

    code, result, _ = _distill(tmp_path, capsys, "--epochs", "3")  # training changed: train + validate only
    assert code == 0 and result["ran"] == ["train", "validate"]
    assert (tmp_path / "snapshots.npz").stat().st_mtime_ns == mtimes["snapshots.npz"]
    again = json.loads((tmp_path / "stages.json").read_text())
    assert again["label"] == stages["label"] and len(again["train"]["losses"]) == 3

    code, result, _ = _distill(tmp_path, capsys, "--epochs", "3", "--tau-fine", "0.3", "--tau-coarse", "0.4")
    assert code == 0 and result["ran"] == ["validate"]  # thresholds only gate the model
    config = PolicyGuidanceModel.load(tmp_path / "pgm.pt").config
    assert (config.tau_fine, config.tau_coarse) == (0.3, 0.4)  # stored for guider train --guidance
    assert json.loads((tmp_path / "validation.json").read_text())["tau_fine"] == 0.3


def test_summary_handles_empty_branches():
    report = {
        "n": 5,
        "teacher": "t",
        "tau_fine": 0.8,
        "tau_coarse": 0.8,
        "fine_coverage": 0.0,
        "fine_accuracy": float("nan"),
        "coarse_coverage": 0.0,
        "coarse_accuracy": float("nan"),
        "rejection_rate": 1.0,
        "inference_ms": {"torch": {"1": 0.5, "12": 0.9}},
    }
    text = format_summary(report)
    assert "n/a" in text and "100.00 %" in text and "25.15 %" in text


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--behaviour", "missing.zip"], "behaviour must be one of"),
        (["--snapshots", "5"], "snapshots must be >= 10"),
        (["--epochs", "0"], "epochs must be >= 1"),
        (["--tau-fine", "1.5"], "tau_fine must be in [0, 1]"),
        (["--d-model", "30"], "d_model must be a multiple of its 4 attention heads, got 30"),
        (["--teacher", "simulator", "--d-ff", "0"], "d_ff must be a positive integer, got 0"),
    ],
)
def test_distill_bad_arguments_exit_2(tmp_path, capsys, extra, message):
    assert main(["distill", "--out", str(tmp_path / "d"), *extra]) == 2
    err = capsys.readouterr().err
    assert "guider distill: error:" in err and message in err
    assert not (tmp_path / "d" / "stages.json").exists()


def test_distill_with_an_unreachable_llm_fails_at_once_and_a_stage_of_only_failures_is_not_finished(tmp_path, capsys):
    from tests.guidance.test_llm import GOOD, ChatServer, _dead_url

    def distill(url):
        argv = ["distill", "--env", "terrestrial", "--out", str(tmp_path), "--snapshots", "10", "--epochs", "1"]
        code = main([*argv, "--no-progress", "--teacher", "llm", "--llm-model", "m", "--llm-base-url", url])
        return code, capsys.readouterr()

    url = _dead_url()
    code, captured = distill(url)
    assert code == 2 and f"cannot reach the LLM endpoint {url}" in captured.err
    assert "not recorded as finished" in captured.err
    stages = json.loads((tmp_path / "stages.json").read_text())
    assert "finished" in stages["collect"] and "label" not in stages

    with ChatServer(lambda body, n: (200, "no idea", 0)) as server:  # answers, but never in the format
        code, captured = distill(server.url)
    assert code == 2 and "got no label for any of the" in captured.err and "unparseable reply" in captured.err
    assert "label" not in json.loads((tmp_path / "stages.json").read_text())

    with ChatServer(lambda body, n: (200, GOOD, 0)) as server:  # fixed: the rerun asks the failed snapshots again
        code, captured = distill(server.url)
    assert code == 0, captured.err
    stages = json.loads((tmp_path / "stages.json").read_text())
    assert "finished" in stages["label"] and stages["label"]["counts"]["failures"] == 0
    assert stages["label"]["counts"]["labels"] == stages["collect"]["n_snapshots"]


def test_the_distillation_runs_from_python_with_typed_settings(tmp_path):
    from sb3_guider.experiments.distillation import DistillSettings, run_distill

    with pytest.raises(ValueError, match="teacher must be 'planner' or 'llm'"):
        DistillSettings(out=str(tmp_path), teacher="oracle")
    settings = DistillSettings(out=str(tmp_path / "d"), env="terrestrial", snapshots=40, epochs=1, progress=False)
    result = run_distill(settings)
    assert result["ran"] == ["collect", "label", "train", "validate"] and (tmp_path / "d" / "pgm.pt").is_file()
    assert run_distill(settings)["ran"] == []  # resumes: every stage up to date
