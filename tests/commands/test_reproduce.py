import importlib.util
import json
import re
from pathlib import Path

import pytest
import torch as th
import yaml

from sb3_guider.cli import main
from sb3_guider.experiments.records import collect_run, restore_run
from sb3_guider.experiments.reproduction import load_reproduce_preset, plan

TINY_TRAIN = "buffer_size: 5000\nlearning_starts: 100\ntarget_update_interval: 200\ntrain_freq: 20\n"
# one condition of the quick protocol's seeds, short episodes
TINY_PROTOCOL = """
name: tiny
world: maritime
defaults: {obstacles: 4, vortices: 4, min_start_goal: 40.0, max_steps: 40, trials: 1}
conditions:
  - {robots: 3, seeds: [2903000, 2904000]}
"""


def _preset(tmp_path, **changes):
    (tmp_path / "tiny_train.yml").write_text(TINY_TRAIN)
    (tmp_path / "tiny_eval.yml").write_text(TINY_PROTOCOL)
    preset = {
        "name": "tiny",
        "seeds": [0],
        "distill": {"snapshots": 40, "epochs": 1, "behaviour": "iapf", "seed": 0},
        "train": {
            "algos": ["pgm_iqn"],  # IQN rows need their own run; one run keeps the test short
            "config": {"maritime": "tiny_train.yml"},
            "timesteps": 420,
            "stage_steps": 60,
            "n_slots": 21,
            "checkpoint_every": 210,
            "curve_every": 2,
        },
        "evolve": {"population": 2, "generations": 1, "trials": 1, "max_steps": 20, "workers": 1, "compare_trials": 1},
        "evaluate": {"protocol": {"maritime": "tiny_eval.yml"}, "trials": 1, "workers": 1},
    }
    for section, values in changes.items():
        preset[section] = {**preset.get(section, {}), **values} if isinstance(values, dict) else values
    path = tmp_path / "tiny.yml"
    path.write_text(yaml.safe_dump(preset))
    return path


def _report_script(name):
    """A script of ``reports/`` as a module."""
    path = Path(__file__).resolve().parents[2] / "reports" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _reproduce(preset, out, capsys, *extra):
    code = main(["reproduce", "--env", "maritime", "--preset", str(preset), "--out", str(out), *extra])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_reproduce_runs_every_stage_then_skips_and_reruns_only_what_changed(tmp_path, capsys):
    preset, out = _preset(tmp_path), tmp_path / "run"
    code, stdout, err = _reproduce(preset, out, capsys)
    assert code == 0, err
    report = (out / "report.md").read_text()
    headings = ("Policy Guidance Model", "Training curves", "Evolved risk function", "Table 3: this run", "Table 3: the paper")
    assert all(heading in report for heading in headings)
    assert "not run" not in report  # every stage produced its section
    # this run's rows (only the trained algorithm's methods) and the paper's beside them
    assert "| GUIDER |" in report and "| IQN |" not in report and "| IAPF | 25.70%" in report
    assert (out / "figures" / "maritime_fig4_training.png").is_file()
    data = json.loads((out / "report.json").read_text())
    assert set(data["maritime"]["training"]) == {"PGM-IQN"}
    stages = data["maritime"]["training"]["PGM-IQN"]["stages"]  # the curriculum's stages, each in the table
    assert len(stages) >= 2 and all(f"| PGM-IQN | {int(stage) + 1} | " in report for stage in stages)
    assert data["versions"]["torch"] == th.__version__
    comparison = json.loads((out / "maritime" / "evolve" / "comparison.json").read_text())
    assert {"evolved", "ada", "alpha=0.25", "alpha=0.5", "alpha=1.0"} == set(comparison["fitness_same_scenarios"])

    # a rerun skips every finished unit (the report is rebuilt)
    code, stdout, _ = _reproduce(preset, out, capsys)
    assert code == 0 and stdout.count("done, skipped") == 4
    assert json.loads(stdout.strip().splitlines()[-1])["ran"] == 1

    # a changed evaluation setting reruns the evaluation only; its old results are moved aside, not deleted
    changed = _preset(tmp_path, evaluate={"trials": 2})
    code, stdout, _ = _reproduce(changed, out, capsys, "--stages", "evaluate")
    assert code == 0 and "configuration changed" in stdout
    assert (out / "maritime" / "eval.stale-1" / "table.md").is_file() and (out / "maritime" / "eval" / "table.md").is_file()
    # the old evaluation's finished units are offered to the new one (units it shares are not played again)
    assert "offered for reuse" in stdout
    old_units = (out / "maritime" / "eval.stale-1" / "results.jsonl").read_text().splitlines()
    assert (out / "maritime" / "eval" / "results.jsonl").read_text().splitlines()[: len(old_units)] == old_units
    log = json.loads((out / "stages.json").read_text())
    assert all("finished" in entry for entry in log.values())

    # what gets committed (guider collect) brings the run back on another machine (guider restore):
    # every unit is done there, the evaluation's finished units included
    committed, elsewhere = tmp_path / "committed", tmp_path / "elsewhere"
    assert main(["collect", str(out), str(committed), "--models"]) == 0
    assert " files, " in capsys.readouterr().out
    assert not list(committed.rglob("results.jsonl"))
    assert list((committed / "maritime" / "eval" / "results.jsonl.parts").glob("*.jsonl.gz"))
    assert not list(committed.rglob("checkpoints"))
    assert list(committed.rglob("final_model.zip"))
    assert main(["restore", str(committed), str(elsewhere)]) == 0
    assert "files written into" in capsys.readouterr().out
    restored = (elsewhere / "maritime" / "eval" / "results.jsonl").read_text()
    assert restored == (out / "maritime" / "eval" / "results.jsonl").read_text()
    code, stdout, _ = _reproduce(changed, elsewhere, capsys)
    assert code == 0 and stdout.count("done, skipped") == 4


def test_reproduce_dry_run_prints_the_plan_without_running(tmp_path, capsys):
    preset, out = _preset(tmp_path), tmp_path / "run"
    code, stdout, _ = _reproduce(preset, out, capsys, "--dry-run")
    assert code == 0 and not out.exists()
    assert "maritime/distill: run" in stdout and "maritime/train/pgm_iqn_s0: waits for" in stdout
    assert "guider train --algo iqn --env maritime" in stdout and "--guidance" in stdout
    assert stdout.count("\n- ") == 5  # distill, train, evolve, evaluate, report


def test_the_learner_process_flag_reaches_training_and_leaves_the_hashes_alone(tmp_path):
    preset, _ = load_reproduce_preset(str(_preset(tmp_path)))
    plain = {unit.key: unit for unit in plan(preset, tmp_path, ["maritime"], [0], None)}
    split = {unit.key: unit for unit in plan(preset, tmp_path, ["maritime"], [0], None, learner_process=True)}
    trains = [key for key in split if "/train/" in key]
    assert trains and all(split[key].run_flags == ["--learner-process"] for key in trains)
    assert all(not unit.run_flags for key, unit in split.items() if key not in trains)
    assert all(split[key].argv == plain[key].argv for key in split)  # the hash covers argv and the inputs' contents
    assert split["maritime/distill"].digest() == plain["maritime/distill"].digest()


def _fake_inputs(units):
    """Every input file of ``units`` that lies in the run folder, with content that names only its place in it."""
    for unit in units:
        for path in unit.inputs:
            if unit.out in path.parents:
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(str(path.relative_to(unit.out)))


def test_unit_hashes_follow_contents_not_the_places_of_the_run_folder_and_checkout(tmp_path):
    preset, _ = load_reproduce_preset(str(_preset(tmp_path, seeds=[0, 1])))
    here = plan(preset, tmp_path / "run", ["maritime"], [0, 1], None)
    _fake_inputs(here)
    moved_checkout = tmp_path / "clone"  # the preset and its files in another checkout, the run folder moved too
    moved_checkout.mkdir()
    for name in ("tiny.yml", "tiny_train.yml", "tiny_eval.yml"):
        (moved_checkout / name).write_text((tmp_path / name).read_text())
    preset_there, _ = load_reproduce_preset(str(moved_checkout / "tiny.yml"))
    there = plan(preset_there, tmp_path / "moved" / "run", ["maritime"], [0, 1], None)
    _fake_inputs(there)
    assert [unit.argv for unit in here] != [unit.argv for unit in there]
    digests = [unit.digest() for unit in there]
    assert [unit.digest() for unit in here] == digests

    (moved_checkout / "tiny_train.yml").write_text(TINY_TRAIN + "gamma: 0.9\n")  # an edited training config
    changed = {unit.key for unit, before in zip(there, digests, strict=True) if unit.digest() != before}
    assert changed == {"maritime/train/pgm_iqn_s0", "maritime/train/pgm_iqn_s1"}


def test_training_units_side_by_side_compute_what_they_compute_one_at_a_time(tmp_path, capsys):
    preset = _preset(tmp_path, seeds=[0, 1], train={"algos": ["iqn"]})
    one, two = tmp_path / "one", tmp_path / "two"
    for out, jobs in ((one, "1"), (two, "2")):
        code, stdout, err = _reproduce(preset, out, capsys, "--stages", "distill", "train", "--jobs", jobs)
        assert code == 0, err
    assert stdout.count("running, output in") == 2 and "finished in" in stdout
    for seed in (0, 1):
        run = f"maritime/train/iqn_s{seed}"
        assert (two / run / "curve.csv").read_text() == (one / run / "curve.csv").read_text()
        assert "[train]" in (two / "logs" / f"maritime_train_iqn_s{seed}.log").read_text()
    log = json.loads((two / "stages.json").read_text())
    assert {"maritime/train/iqn_s0", "maritime/train/iqn_s1"} <= {k for k, v in log.items() if "finished" in v}
    code, stdout, _ = _reproduce(preset, two, capsys, "--stages", "train", "--jobs", "2")  # finished: skipped
    assert code == 0 and stdout.count("done, skipped") == 2

    (tmp_path / "bad_train.yml").write_text(TINY_TRAIN + "learning_rate: fast\n")  # fails inside the command
    broken = _preset(tmp_path, seeds=[0, 1], train={"algos": ["iqn"], "config": {"maritime": "bad_train.yml"}})
    code, _, err = _reproduce(broken, tmp_path / "three", capsys, "--stages", "train", "--jobs", "2")
    assert code != 0 and "maritime/train/iqn_s0" in err and "maritime_train_iqn_s0.log" in err
    assert "learning_rate" in (tmp_path / "three" / "logs" / "maritime_train_iqn_s0.log").read_text()


def test_a_stage_whose_inputs_are_missing_names_what_to_run_first(tmp_path, capsys):
    code, _, err = _reproduce(_preset(tmp_path), tmp_path / "run", capsys, "--stages", "evolve")
    assert code == 2 and "waits for" in err and "pgm_iqn_s0/final_model.zip" in err


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"seeds": []}, "seeds must be a non-empty list"),
        ({"train": {"algos": ["dqn"]}}, "train.algos"),
        ({"train": {"batch": 3}}, "unknown key(s) ['batch'] in 'train'"),
        ({"evaluate": {"protocol": {"maritime": "missing.yml"}}}, "does not exist"),
        ({"evaluate": {"protocol": {"mars": "x.yml"}}}, "must map environments"),
        ({"evolve": {"search": "random"}}, "evolve.search must be one of ['ga', 'mix']"),
        ({"evolve": {"search": "mix"}}, "evolve.search: mix needs checkpoint_seeds, >= 2 of the seeds [0]"),
        ({"seeds": [0, 1], "evolve": {"search": "mix", "checkpoint_seeds": [0, 3]}}, ">= 2 of the seeds [0, 1]"),
        ({"seeds": [0, 1], "evolve": {"search": "mix", "veto": True}}, "it needs evolve.search: mix and a safety section"),
        ({"evolve": {"veto": True}, "safety": {"rounds": 1}}, "it needs evolve.search: mix and a safety section"),
        ({"evolve": {"veto": "yes"}}, "evolve.veto must be true or false, got 'yes'"),
    ],
)
def test_bad_presets_are_rejected_with_the_problem_named(tmp_path, changes, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        load_reproduce_preset(str(_preset(tmp_path, **changes)))


def test_shipped_presets_load_and_unknown_names_are_listed():
    for name in ("quick", "laptop", "paper", "guider"):
        preset, path = load_reproduce_preset(name)
        assert path.name == f"{name}.yml" and set(preset["train"]["config"]) == {"maritime", "terrestrial"}
    with pytest.raises(ValueError, match="shipped: guider, laptop, paper, quick"):
        load_reproduce_preset("nope")


def test_the_report_leaves_out_training_runs_that_have_not_finished(tmp_path):
    from sb3_guider.experiments.reproduction import write_reproduce_report

    header = "num_timesteps,joint_steps,stage,episodes,successes,collisions,mean_reward,success_rate,collision_rate\n"
    for seed, successes, finished in ((0, 90, True), (1, 5, False)):  # seed 1 is still in its first stage
        run = tmp_path / "maritime" / "train" / f"iqn_s{seed}"
        run.mkdir(parents=True)
        rows = [
            (21 * i, 7 * i, 0 if i < 5 or not finished else 1, 10 * i, successes * i // 10, i, 1.0, 0.8, 0.2)
            for i in range(1, 11)
        ]
        (run / "curve.csv").write_text(header + "".join(",".join(map(str, row)) + "\n" for row in rows))
        if finished:
            (run / "final_model.zip").write_bytes(b"")
    data = write_reproduce_report(tmp_path, ["maritime"])
    assert data["maritime"]["training"]["IQN"]["n_runs"] == 1
    assert data["maritime"]["training"]["IQN"]["successes"]["runs"] == [90]
    assert data["maritime"]["unfinished_training_runs"] == ["iqn_s1"]
    assert "Left out, not finished (no `final_model.zip`): iqn_s1." in (tmp_path / "report.md").read_text()


def test_restoring_a_committed_run_never_overwrites_other_contents(tmp_path):
    committed, run = tmp_path / "committed", tmp_path / "run"
    (committed / "maritime" / "train" / "iqn_s0").mkdir(parents=True)
    (committed / "maritime" / "train" / "iqn_s0" / "curve.csv").write_text("step,success\n1,0.5\n")
    (committed / "stages.json").write_text("{}")
    (committed / "README.md").write_text("notes about the run, not part of it")
    restore = restore_run
    assert restore(committed, run) == 2 and not (run / "README.md").exists()
    assert restore(committed, run) == 0  # the same contents are already there

    (run / "stages.json").write_text('{"maritime/distill": {}}')  # the run went on here
    (committed / "maritime" / "train" / "iqn_s1").mkdir()
    (committed / "maritime" / "train" / "iqn_s1" / "curve.csv").write_text("step,success\n")
    with pytest.raises(FileExistsError, match=r"differ from .*, nothing copied: .*stages\.json"):
        restore(committed, run)
    assert (run / "stages.json").read_text() == '{"maritime/distill": {}}'
    assert not (run / "maritime" / "train" / "iqn_s1").exists()  # nothing copied when anything conflicts


def test_the_evaluations_finished_units_travel_as_parts_that_keep_their_bytes_as_the_file_grows(tmp_path):
    run, committed = tmp_path / "run", tmp_path / "committed"
    results = run / "maritime" / "eval" / "results.jsonl"
    results.parent.mkdir(parents=True)
    results.write_text("".join(f'{{"key": "{n}"}}\n' for n in range(5)))
    parts = committed / "maritime" / "eval" / "results.jsonl.parts"
    assert collect_run(run, committed, part_lines=2) == 3 and len(list(parts.iterdir())) == 3
    before = {part.name: part.read_bytes() for part in parts.iterdir()}

    with results.open("a") as handle:  # the evaluation played more units
        handle.write('{"key": "5"}\n{"key": "6"}\n')
    collect_run(run, committed, part_lines=2)
    after = {part.name: part.read_bytes() for part in parts.iterdir()}
    assert sorted(after) == ["0000.jsonl.gz", "0001.jsonl.gz", "0002.jsonl.gz", "0003.jsonl.gz"]
    assert after["0000.jsonl.gz"] == before["0000.jsonl.gz"] and after["0001.jsonl.gz"] == before["0001.jsonl.gz"]

    elsewhere = tmp_path / "elsewhere"
    assert restore_run(committed, elsewhere) == 1
    assert (elsewhere / "maritime" / "eval" / "results.jsonl").read_text() == results.read_text()


def test_collected_commands_and_reports_carry_no_machine_paths(tmp_path):
    from sb3_guider.experiments.reproduction import PRESET_DIR

    run, committed = tmp_path / "run", tmp_path / "committed"
    (run / "maritime" / "eval").mkdir(parents=True)
    protocol = (Path(PRESET_DIR).parent / "eval" / "maritime.yml").resolve()
    spec = json.dumps({"checkpoint": f"{run}/m.zip"})
    command = f"guider evaluate --protocol {protocol} --out {run}/maritime/eval --method-json '{spec}'"
    (run / "command.json").write_text(json.dumps({"commands": [command]}))
    (run / "stages.json").write_text("{}")
    (run / "maritime" / "eval" / "table.md").write_text(f"made by `{command}`\n")
    (run / "maritime" / "eval" / "results.jsonl").write_text(json.dumps({"checkpoint": f"{run}/m.zip"}) + "\n")
    (run / "maritime" / "eval" / "episodes.csv").write_text(f"path\n{run}/x\n")
    collect_run(run / "maritime" / "eval", tmp_path / "eval_only")  # a folder inside the run: its root still reads RUN
    collect_run(run, committed)
    wanted = (
        "guider evaluate --protocol sb3_guider/configs/eval/maritime.yml --out RUN/maritime/eval "
        '--method-json \'{"checkpoint": "RUN/m.zip"}\''
    )
    assert json.loads((committed / "command.json").read_text()) == {"commands": [wanted]}
    assert (committed / "maritime" / "eval" / "table.md").read_text() == f"made by `{wanted}`\n"
    assert (tmp_path / "eval_only" / "table.md").read_text() == f"made by `{wanted}`\n"
    # the finished units keep their bytes (they are matched by content), data files are copied as they are
    assert restore_run(committed, tmp_path / "back") > 0
    assert (tmp_path / "back" / "maritime" / "eval" / "results.jsonl").read_bytes() == (
        run / "maritime" / "eval" / "results.jsonl"
    ).read_bytes()
    assert (committed / "maritime" / "eval" / "episodes.csv").read_text() == f"path\n{run}/x\n"


def _one_line_error(capsys, command):
    err = capsys.readouterr().err
    assert err.startswith(f"guider {command}: error:") and len(err.strip().splitlines()) == 1, err
    return err


def test_guider_collect_and_restore_refuse_bad_folders_in_one_line(tmp_path, capsys):
    run, report = tmp_path / "run", tmp_path / "report"
    (run / "maritime" / "eval").mkdir(parents=True)
    (run / "maritime" / "eval" / "results.jsonl").write_text('{"key": "0"}\n')
    (run / "stages.json").write_text("{}")
    (tmp_path / "empty").mkdir()
    (tmp_path / "file").write_text("")

    assert main(["collect", str(tmp_path / "none"), str(report)]) == 2
    assert "no such folder" in _one_line_error(capsys, "collect")
    assert main(["collect", str(tmp_path / "file"), str(report)]) == 2
    assert "not a folder" in _one_line_error(capsys, "collect")
    assert main(["collect", str(run), str(run / "report")]) == 2
    assert "overlap" in _one_line_error(capsys, "collect")
    assert main(["collect", str(tmp_path / "empty"), str(report)]) == 2
    assert "nothing to collect" in _one_line_error(capsys, "collect")
    assert main(["collect", str(run), str(report)]) == 0
    assert capsys.readouterr().out.startswith("2 files, ")
    assert main(["collect", str(report), str(tmp_path / "other")]) == 2  # the arguments swapped
    assert "a report folder, not a run folder" in _one_line_error(capsys, "collect")

    assert main(["restore", str(tmp_path / "none"), str(tmp_path / "new")]) == 2
    assert "no such folder" in _one_line_error(capsys, "restore")
    assert main(["restore", str(tmp_path / "empty"), str(tmp_path / "new")]) == 2
    assert "not a report folder" in _one_line_error(capsys, "restore")
    assert main(["restore", str(run), str(tmp_path / "new")]) == 2  # the arguments swapped
    assert "a run folder, not a report folder" in _one_line_error(capsys, "restore")
    assert main(["restore", str(report), str(tmp_path / "file")]) == 2
    assert "not a folder" in _one_line_error(capsys, "restore")
    assert not (tmp_path / "new").exists()
    assert main(["restore", str(report), str(tmp_path / "new")]) == 0
    assert capsys.readouterr().out == f"2 files written into {tmp_path / 'new'}\n"
    (tmp_path / "new" / "stages.json").write_text('{"went": "on"}')
    assert main(["restore", str(report), str(tmp_path / "new")]) == 2
    err = _one_line_error(capsys, "restore")
    assert "differ from" in err and "stages.json" in err and "nothing copied" in err


def test_guider_collect_and_restore_document_their_arguments(capsys):
    texts = {}
    for command in ("collect", "restore"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        texts[command] = capsys.readouterr().out
    assert all(word in texts["collect"] for word in ("RUN", "REPORT_DIR", "--models", "(default: False)"))
    assert "usage: guider restore [-h] [--over] REPORT_DIR RUN" in texts["restore"] and "lay it on top" in texts["restore"]


def test_readme_table3_puts_the_paper_beside_the_run_and_gives_tsr_per_seed(tmp_path):
    script = _report_script("paper/readme_table3")
    folder = tmp_path / "eval"
    folder.mkdir()
    (folder / "table.md").write_text(
        "# Evaluation\n\n## All conditions\n\n"
        "| Method | TSR ↑ | ISR ↑ | CR ↓ | ACT(s) ↓ | EC ↓ | Time(ms) ↓ | Timeout ↓ | Path(m) ↓ |\n"
        "|---|---|---|---|---|---|---|---|---|\n"
        "| IAPF | 22.60% | 76.19% | 12.63% | 60.68 | 200.47 | **0.035** | 11.19% | 81.65 |\n"
        "| IQN | 40.00 ± 10.00% | 79.97% | 19.97% | 32.90 | 112.18 | 0.155 | 0.06% | 60.16 |\n\n"
        "## robots=3\n\n| Method | TSR ↑ |\n|---|---|\n| IAPF | 54.00% |\n"
    )
    header = "label,method_seed,team_success\n"
    rows = ["IAPF,,1", "IAPF,,0", "IQN,0,1", "IQN,0,0", "IQN,1,0", "IQN,1,0", "IQN,1,0", "IQN,1,1"]
    (folder / "episodes.csv").write_text(header + "\n".join(rows) + "\n")
    table = script.readme_table(script.all_conditions_rows(folder / "table.md"), "maritime")
    lines = table.splitlines()
    assert len(lines) == 4  # header, rule, two methods: the per-condition tables are not read
    assert lines[2] == "| IAPF | 22.60% | 25.70% | 12.63% | 11.15% | 60.68 | 54.46 | **0.035** | 0.15 |"
    assert lines[3].startswith("| IQN | 40.00 ± 10.00% | – | 19.97% | – |")  # the paper has no IQN row
    assert script.tsr_per_seed(folder / "episodes.csv") == {"IAPF": {"": 50.0}, "IQN": {"0": 50.0, "1": 25.0}}
    (folder / "table.md").write_text("no table here\n")
    with pytest.raises(ValueError, match="no table"):
        script.all_conditions_rows(folder / "table.md")


def test_a_safety_section_adds_the_privileged_distillation_and_the_veto_rows(tmp_path):
    preset, _ = load_reproduce_preset(
        str(_preset(tmp_path, safety={"snapshots": 300, "rounds": 2, "pos_weight": 5, "veto_threshold": 0.4, "d_model": 32,
                                    "target": "risk"}))
    )  # fmt: skip
    units = {unit.key: unit for unit in plan(preset, tmp_path / "run", ["maritime"], [0], None)}
    safety = units["maritime/safety"]
    assert safety.argv[:3] == ["distill", "--teacher", "simulator"]
    assert str(tmp_path / "run" / "maritime" / "train" / "pgm_iqn_s0" / "final_model.zip") in safety.argv
    assert ["--rounds", "2"] == safety.argv[safety.argv.index("--rounds") : safety.argv.index("--rounds") + 2]
    assert safety.argv[safety.argv.index("--safety-pos-weight") + 1] == "5"
    assert safety.argv[safety.argv.index("--d-model") + 1] == "32" and "--n-layers" not in safety.argv
    assert safety.argv[safety.argv.index("--safety-target") + 1] == "risk"
    argv = units["maritime/evaluate"].argv
    specs = [json.loads(argv[i + 1]) for i, a in enumerate(argv) if a == "--method-json"]
    by_label = {spec["label"]: spec for spec in specs}
    pgm = str(tmp_path / "run" / "maritime" / "safety" / "pgm.pt")
    assert by_label["GUIDER"]["kwargs"]["veto"] == pgm and by_label["GUIDER"]["kwargs"]["veto_threshold"] == 0.4
    assert "veto" not in by_label["GUIDER (w/o veto)"]["kwargs"] and "veto" not in by_label["GUIDER-Ada"]["kwargs"]
    assert "IQN + veto" not in by_label  # the tiny preset trains no plain IQN
    assert Path(pgm) in units["maritime/evaluate"].inputs
    plain, _ = load_reproduce_preset(str(_preset(tmp_path)))
    assert "maritime/safety" not in {unit.key for unit in plan(plain, tmp_path / "run", ["maritime"], [0], None)}


def test_evolve_veto_plays_the_search_under_the_safety_stages_veto(tmp_path):
    def search_unit(veto):
        evolve = {**MIX_SEARCH, "veto": veto}
        preset, _ = load_reproduce_preset(
            str(_preset(tmp_path, seeds=[0, 1], evolve=evolve, safety={"snapshots": 300, "veto_threshold": 0.4}))
        )
        return {unit.key: unit for unit in plan(preset, tmp_path / "run", ["maritime"], [0, 1], None)}["maritime/evolve"]

    vetoed, plain = search_unit(True), search_unit(False)
    pgm = tmp_path / "run" / "maritime" / "safety" / "pgm.pt"
    assert vetoed.argv[vetoed.argv.index("--veto") + 1] == str(pgm)
    assert vetoed.argv[vetoed.argv.index("--veto-threshold") + 1] == "0.4"
    assert "--veto-penalty" not in vetoed.argv  # no penalty set: the argv (and hash) of earlier runs
    assert pgm in vetoed.inputs  # a new safety head is a new search
    assert "--veto" not in plain.argv and pgm not in plain.inputs  # without it the configuration hash is the old one


@pytest.mark.parametrize(
    ("penalty", "maritime"), [(6, 6.0), ({"maritime": 6, "terrestrial": 0}, 6.0), ({"maritime": 0, "terrestrial": 6}, None)]
)
def test_a_veto_penalty_reaches_the_search_and_every_vetoed_row(tmp_path, penalty, maritime):
    safety = {"snapshots": 300, "veto_threshold": 0.4, "veto_penalty": penalty}
    preset, _ = load_reproduce_preset(str(_preset(tmp_path, seeds=[0, 1], evolve={**MIX_SEARCH, "veto": True}, safety=safety)))
    units = {unit.key: unit for unit in plan(preset, tmp_path / "run", ["maritime"], [0, 1], None)}
    search = units["maritime/evolve"].argv
    argv = units["maritime/evaluate"].argv
    specs = [json.loads(argv[i + 1]) for i, a in enumerate(argv) if a == "--method-json"]
    vetoed = [spec for spec in specs if "veto" in spec.get("kwargs", {})]
    assert {spec["label"] for spec in vetoed} >= {"GUIDER"}
    if maritime is None:  # no penalty in this world: the argv (and the hashes) of a run without one
        assert "--veto-penalty" not in search and all("veto_penalty" not in spec["kwargs"] for spec in vetoed)
    else:
        assert search[search.index("--veto-penalty") + 1] == str(maritime)
        assert all(spec["kwargs"]["veto_penalty"] == maritime for spec in vetoed)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"safety": {"horizon": 3}}, "unknown key(s) ['horizon'] in 'safety'"),
        ({"safety": {"rounds": 1}, "train": {"algos": ["iqn"]}}, "train.algos needs pgm_iqn"),
        ({"safety": 3}, "expected a mapping in 'safety'"),
        ({"safety": {"d_model": 30}}, "safety: the PGM's d_model must be a multiple of its 4 attention heads, got 30"),
        ({"safety": {"n_layers": 0}}, "safety: the PGM's n_layers must be a positive integer, got 0"),
        ({"safety": {"target": "collided"}}, "safety.target must be one of ['doomed', 'risk'], got 'collided'"),
        ({"safety": {"veto_penalty": -1}}, "safety.veto_penalty must be a number >= 0 (or one per world), got -1"),
        ({"safety": {"veto_penalty": "high"}}, "safety.veto_penalty must be a number >= 0 (or one per world), got 'high'"),
        ({"safety": {"veto_penalty": {"maritime": -2}}}, "safety.veto_penalty.maritime must be a number >= 0"),
        ({"safety": {"veto_penalty": {"mars": 1}}}, "safety.veto_penalty names an unknown world 'mars'"),
    ],
)
def test_bad_safety_sections_are_rejected(tmp_path, changes, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        load_reproduce_preset(str(_preset(tmp_path, **changes)))


def test_trials_override_shortens_only_the_evaluation(tmp_path):
    preset, _ = load_reproduce_preset(str(_preset(tmp_path)))
    full = {unit.key: unit for unit in plan(preset, tmp_path / "run", ["maritime"], [0], None)}
    short = {unit.key: unit for unit in plan(preset, tmp_path / "run", ["maritime"], [0], None, trials=7)}
    argv = short["maritime/evaluate"].argv
    assert argv[argv.index("--trials") + 1] == "7"
    assert full["maritime/evaluate"].argv[full["maritime/evaluate"].argv.index("--trials") + 1] == "1"
    assert all(short[key].argv == full[key].argv for key in full if key != "maritime/evaluate")
    with pytest.raises(ValueError, match="--trials"):
        plan(preset, tmp_path / "run", ["maritime"], [0], None, trials=0)


def test_a_changed_safety_unit_starts_from_the_old_rounds_and_an_evaluation_does_not_inherit_them(tmp_path, capsys):
    from sb3_guider.commands.reproduce import _begin
    from sb3_guider.common.stages import StageLog
    from sb3_guider.experiments.reproduction import Unit

    log = StageLog(tmp_path / "stages.json")
    for stage in ("safety", "evaluate"):
        folder = tmp_path / stage
        folder.mkdir()
        (folder / "stages.json").write_text("{}")
        (folder / "labels_0.npz").write_bytes(b"round 0")
        (folder / "stages.json.lock").write_text("")
        log.begin(f"maritime/{stage}", "old-hash")
        unit = Unit(f"maritime/{stage}", stage, ["distill", "--rounds", "2"], folder=folder, out=tmp_path)
        assert _begin(unit, log, stage) is not None
        assert (tmp_path / f"{stage}.stale-1" / "labels_0.npz").read_bytes() == b"round 0"  # nothing is deleted
    stdout = capsys.readouterr().out
    # the distillation resumes from its old files (its own stage log decides what still holds), locks excluded
    assert "finished rounds are offered for reuse" in stdout
    assert (tmp_path / "safety" / "labels_0.npz").read_bytes() == b"round 0"
    assert not (tmp_path / "safety" / "stages.json.lock").exists()
    # an evaluation without results.jsonl starts empty
    assert not (tmp_path / "evaluate").exists() or not any((tmp_path / "evaluate").iterdir())


MIX_SEARCH = {
    "search": "mix", "population": 2, "generations": 1, "tuning_trials": 1, "min_trials": 1, "max_trials": 1,
    "heldout_trials": 1, "finalists": 1, "max_steps": 20,
}  # fmt: skip


def test_the_mix_search_replaces_the_paper_ga_and_guider_deploys_its_winner(tmp_path, capsys):
    preset = _preset(tmp_path, seeds=[0, 1], evolve=MIX_SEARCH)
    checked, _ = load_reproduce_preset(str(preset))
    units = {unit.key: unit for unit in plan(checked, tmp_path / "run", ["maritime"], [0, 1], None)}
    search = units["maritime/evolve"]
    runs = tmp_path / "run" / "maritime" / "train"
    assert search.argv[:2] == ["risk-search", "search"]
    assert search.inputs == [runs / f"pgm_iqn_s{seed}" / "final_model.zip" for seed in (0, 1)]  # two training seeds
    assert search.argv[search.argv.index("--tuning-trials") + 1] == "1" and "--workers" not in search.argv
    code, _, err = _reproduce(preset, tmp_path / "run", capsys, "--seeds", "0", "1")
    assert code == 0, err
    folder = tmp_path / "run" / "maritime" / "evolve"
    winner = (folder / "winner" / "best_risk_alpha.py").read_text()
    summary = json.loads((folder / "search.json").read_text())
    assert summary["finalists"]["winner"] in {f["name"] for f in summary["finalists"]["finalists"]}
    assert summary["noise"]["episodes_used"] == 2 * 10  # two checkpoints x robots 3-12 x one seed
    results = (tmp_path / "run" / "maritime" / "eval" / "results.jsonl").read_text()
    records = [json.loads(line) for line in results.splitlines()]
    guider = [r["method"] for r in records if r["method"]["label"] == "GUIDER"]
    assert guider and all(m["kwargs"]["program"] == str(folder / "winner" / "best_risk_alpha.py") for m in guider)
    report = (tmp_path / "run" / "report.md").read_text()
    assert "Low-noise search: " in report and winner.splitlines()[-1].strip() in report


def test_a_report_that_went_on_from_another_is_laid_over_it_without_dropping_finished_work(tmp_path, capsys):
    base, later, run = tmp_path / "paper", tmp_path / "guider", tmp_path / "run"
    for report, units, stages, table in (
        (base, ['{"key": "iqn"}', '{"key": "guider-old"}'], {"train": {"hash": "a"}, "evolve": {"hash": "b"}}, "old"),
        (later, ['{"key": "guider-new"}', '{"key": "iqn"}'], {"evolve": {"hash": "c"}, "safety": {"hash": "d"}}, "new"),
    ):
        made = tmp_path / f"{report.name}_run"
        (made / "maritime" / "eval").mkdir(parents=True)
        (made / "maritime" / "eval" / "table.md").write_text(table)
        (made / "stages.json").write_text(json.dumps(stages))
        (made / "maritime" / "eval" / "results.jsonl").write_text("".join(f"{unit}\n" for unit in units))
        collect_run(made, report)
    assert main(["restore", str(base), str(run)]) == 0
    assert main(["restore", str(later), str(run)]) == 2  # a conflict without --over, nothing copied
    assert "--over" in _one_line_error(capsys, "restore") and (run / "maritime" / "eval" / "table.md").read_text() == "old"
    assert main(["restore", str(later), str(run), "--over"]) == 0
    assert (run / "maritime" / "eval" / "table.md").read_text() == "new"
    results = (run / "maritime" / "eval" / "results.jsonl").read_text().splitlines()
    assert results == ['{"key": "iqn"}', '{"key": "guider-old"}', '{"key": "guider-new"}']  # every unit, once
    stages = json.loads((run / "stages.json").read_text())
    assert stages == {"train": {"hash": "a"}, "evolve": {"hash": "c"}, "safety": {"hash": "d"}}
    assert restore_run(later, run, over=True) == 0  # laid over once, then the same contents


def test_the_report_of_a_run_with_a_safety_stage_is_written_with_its_validation(tmp_path):
    from sb3_guider.experiments.reproduction import write_reproduce_report

    safety = tmp_path / "maritime" / "safety"
    safety.mkdir(parents=True)
    head = {"n_states": 900, "positive_rate": 0.004, "auc": 0.99, "brier": 0.003, "precision": 0.5, "recall": 0.66}
    validation = {"safety": {**head, "threshold": 0.5}, "fine_coverage": 0.887, "fine_accuracy": 0.956}
    (safety / "validation.json").write_text(json.dumps(validation))
    data = write_reproduce_report(tmp_path, ["maritime"])
    assert data["maritime"]["safety_validation"] == validation
    assert json.loads((tmp_path / "report.json").read_text())["maritime"]["safety_validation"] == validation
    assert "AUC 0.990" in (tmp_path / "report.md").read_text()
