import csv
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sb3_guider.cli import main
from sb3_guider.evaluation import EvaluationResults, MethodSpec, Summary, evaluate, markdown_table, write_report
from sb3_guider.evaluation.report import _ranks, format_summary
from tests.evaluation.helpers import tiny_protocol, tiny_protocol_dict


def test_cells_are_formatted_like_the_paper():
    assert format_summary("tsr", Summary(0.722, 0.0, 1)) == "72.20%"
    assert format_summary("tsr", Summary(0.722, 0.013, 5)) == "72.20 ± 1.30%"
    assert format_summary("act", Summary(28.534, 0.0, 1)) == "28.53"
    assert format_summary("ec", Summary(float("nan"), float("nan"), 0)) == "–"


def test_ranking_is_direction_aware_and_ties_share_a_mark():
    values = [Summary(v, 0.0, 1) for v in (0.5, 0.9, 0.7, 0.9)]
    assert _ranks("tsr", values) == [2, 0, 1, 0]  # higher is better
    assert _ranks("cr", values) == [0, 2, 1, 2]  # lower is better


def test_a_mark_singles_something_out():
    tied = [Summary(v, 0.0, 1) for v in (0.8, 0.0, 0.0)]
    assert _ranks("tsr", tied) == [0, 2, 2]  # the two 0 % are the worst, not "second best"
    assert _ranks("tsr", [Summary(0.0, 0.0, 1)] * 3) == [2, 2, 2]  # all tied: nothing stands out
    assert _ranks("tsr", [Summary(v, 0.0, 1) for v in (0.8, 0.0, 0.0, 0.5)]) == [0, 2, 2, 1]
    assert _ranks("cr", [Summary(v, 0.0, 1) for v in (0.0, 0.0, 0.1)]) == [0, 0, 1]


def test_fig5_draws_every_method_in_any_case_and_an_empty_act_panel(tmp_path, monkeypatch):
    import sb3_guider.evaluation.report as report

    methods = [MethodSpec("iapf"), MethodSpec("rvo"), MethodSpec("iapf", {"k_rep": 50.0}, label="GUIDER")]
    results = evaluate(methods, tiny_protocol().with_trials(1), progress=False)
    assert report.figure_order(results.labels) == ["iapf", "rvo", "GUIDER"]  # lowercase labels are the paper's
    assert report.figure_order(["mine", "guider", "IQN"]) == ["IQN", "guider", "mine"]
    real_summary = EvaluationResults.summary

    def never_arrives(self, label, condition=None):  # ACT of a method none of whose robots reached its goal
        summary = dict(real_summary(self, label, condition))
        if label == "rvo":
            summary["act"] = Summary(float("nan"), float("nan"), 0)
        return summary

    monkeypatch.setattr(EvaluationResults, "summary", never_arrives)
    captured = {}
    savefig = report.Figure.savefig

    def keep(fig, path, *args, **kwargs):
        captured["fig"] = fig
        return savefig(fig, path, *args, **kwargs)

    monkeypatch.setattr(report.Figure, "savefig", keep)
    report.plot_metrics_vs_robots(results, tmp_path / "fig5.png", labels=report.figure_order(results.labels))
    tsr, _, act = captured["fig"].axes
    assert tsr.get_legend_handles_labels()[1] == results.labels  # every method, lowercase ones included
    assert act.get_legend_handles_labels()[1] == ["iapf", "GUIDER"]
    assert "no robot arrived: rvo" in [t.get_text() for t in act.texts]
    assert sorted(act.get_xticks()) == [2.0, 3.0]


def test_report_files_and_figures(tmp_path):
    protocol = tiny_protocol().with_trials(2)
    results = evaluate(["iapf", "rvo", MethodSpec("iapf", {"k_rep": 50.0}, label="weak-iapf")], protocol, progress=False)
    assert isinstance(results, EvaluationResults)
    table = markdown_table(results)
    assert table.startswith("| Method | TSR ↑ | ISR ↑ | CR ↓ | ACT(s) ↓ | EC ↓ | Time(ms) ↓ |")
    assert "**" in table and "<u>" in table
    paths = write_report(results, tmp_path, trajectories=("robots=3", 1))
    rows = list(csv.DictReader(paths["episodes"].open()))
    assert len(rows) == 3 * 2 * 2
    conditions = list(csv.DictReader(paths["conditions"].open()))
    assert {r["condition"] for r in conditions} == {"robots=2", "robots=3", "all"}
    payload = json.loads(paths["json"].read_text())
    assert payload["complete"] and len(payload["episodes"]) == 12
    assert "## robots=3" in paths["markdown"].read_text()
    for key in ("fig5", "fig7"):
        image = np.asarray(Image.open(paths[key]))
        assert image.ndim == 3 and image.shape[1] > image.shape[0]  # panels side by side
    assert "fig8" not in paths  # none of the paper's ablation methods


def test_fig5_draws_the_table3_methods_and_fig8_the_ablation(tmp_path, monkeypatch):
    import sb3_guider.evaluation.report as report

    methods = [
        MethodSpec("iapf", label="IAPF"),
        MethodSpec("iapf", {"k_rep": 50.0}, label="IQN"),  # stand-ins under the paper's labels
        MethodSpec("iapf", {"k_rep": 20.0}, label="GUIDER"),
        MethodSpec("rvo", label="RVO"),
    ]
    results = evaluate(methods, tiny_protocol().with_trials(1), progress=False)
    drawn = {}
    plot = report.plot_metrics_vs_robots

    def recording_plot(results, path, **kwargs):
        drawn[Path(path).name] = (kwargs.get("labels"), kwargs.get("metrics", ("tsr", "cr", "act")))
        return plot(results, path, **kwargs)

    monkeypatch.setattr(report, "plot_metrics_vs_robots", recording_plot)
    paths = write_report(results, tmp_path)
    assert drawn["fig5_metrics.png"] == (["IAPF", "RVO", "IQN", "GUIDER"], ("tsr", "cr", "act"))  # all, the paper's order
    assert drawn["fig8_ablation_tsr.png"] == (["IQN", "GUIDER"], ("tsr",))
    assert paths["fig8"].is_file() and paths["fig8"].name == "fig8_ablation_tsr.png"
    with pytest.raises(ValueError, match=r"labels \['ART-IQN'\] are not methods of this run"):
        plot(results, tmp_path / "x.png", labels=["IAPF", "ART-IQN"])


def test_cli_evaluate_writes_everything_and_resumes(tmp_path, capsys):
    import yaml

    protocol_file = tmp_path / "tiny.yml"
    protocol_file.write_text(yaml.safe_dump(tiny_protocol_dict()))
    out = tmp_path / "out"
    argv = ["evaluate", "--methods", "iapf", "--protocol", str(protocol_file), "--trials", "2", "--out", str(out)]
    assert main([*argv, "--no-progress", "--trajectories", "robots=2:0"]) == 0
    printed = capsys.readouterr().out
    assert "| iapf |" in printed
    for name in ("results.jsonl", "episodes.csv", "conditions.csv", "results.json", "table.md", "fig5_metrics.png",
                 "fig7_trajectories.png"):  # fmt: skip
        assert (out / name).exists(), name
    lines = (out / "results.jsonl").read_text().splitlines()
    assert main([*argv, "--no-progress", "--no-trajectories"]) == 0  # a rerun finds everything done
    assert (out / "results.jsonl").read_text().splitlines() == lines


def test_cli_reports_bad_protocols_before_any_work(tmp_path, capsys):
    import yaml

    protocol_file = tmp_path / "bad.yml"
    protocol_file.write_text(yaml.safe_dump(tiny_protocol_dict(speed=3)))
    out = tmp_path / "out"
    assert main(["evaluate", "--methods", "iapf", "--protocol", str(protocol_file), "--out", str(out)]) == 2
    assert "unknown key(s) ['speed']" in capsys.readouterr().err
    assert not out.exists()
    assert main(["evaluate", "--methods", "iapf", "--protocol", str(tmp_path / "missing.yml")]) == 2
    assert "missing.yml not found" in capsys.readouterr().err
    good = tmp_path / "good.yml"
    good.write_text(yaml.safe_dump(tiny_protocol_dict()))
    assert main(["evaluate", "--methods", "nope", "--protocol", str(good), "--out", str(out)]) == 2
    assert "unknown method 'nope'" in capsys.readouterr().err
    assert not (out / "results.jsonl").exists()


def test_cli_checks_method_arguments_and_files_before_writing(tmp_path, capsys):
    import yaml

    good = tmp_path / "good.yml"
    good.write_text(yaml.safe_dump(tiny_protocol_dict()))
    out = tmp_path / "out"
    assert main(["evaluate", "--methods", "iqn", "--protocol", str(good), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert 'method \'iqn\' needs checkpoint: pass it as --method-json \'{"name": "iqn", "kwargs"' in err
    assert not out.exists()  # no results.jsonl of a run that cannot start
    for checkpoint, message in ((tmp_path / "nope.zip", "no such file"), (good, "not a saved model")):
        spec = json.dumps({"name": "iqn", "kwargs": {"checkpoint": str(checkpoint)}})
        assert main(["evaluate", "--method-json", spec, "--protocol", str(good), "--out", str(out)]) == 2
        assert f"checkpoint {checkpoint}: {message}" in capsys.readouterr().err
        assert not out.exists()


def test_cli_method_json(tmp_path, capsys):
    import yaml

    protocol_file = tmp_path / "tiny.yml"
    protocol_file.write_text(yaml.safe_dump(tiny_protocol_dict()))
    spec = '{"name": "iapf", "label": "IAPF", "seed": 3}'
    argv = ["evaluate", "--method-json", spec, "--protocol", str(protocol_file), "--trials", "1", "--out", str(tmp_path / "o")]
    assert main([*argv, "--no-progress", "--no-trajectories"]) == 0
    assert "| IAPF |" in capsys.readouterr().out
    assert main(["evaluate", "--method-json", "{bad", "--protocol", str(protocol_file)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
