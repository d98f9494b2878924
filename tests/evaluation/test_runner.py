import dataclasses
import hashlib
import json
import warnings

import pytest

from sb3_guider.evaluation import (
    RESULTS_FILE,
    MethodSpec,
    evaluate,
    markdown_table,
    read_results,
    register_method,
    registered_methods,
    work_units,
)
from sb3_guider.evaluation.methods import file_fingerprints
from sb3_guider.evaluation.metrics import DETERMINISTIC_METRICS
from sb3_guider.evaluation.results import EvaluationResults
from tests.evaluation import helpers
from tests.evaluation.helpers import tiny_protocol

register_method("counting_iapf", helpers.counting_iapf, overwrite=True)
register_method("noted_iapf", helpers.noted_iapf, overwrite=True)


def without_timing(results):
    return [dataclasses.replace(e, predict_seconds=0.0) for e in results.episodes]


def test_every_method_sees_the_identical_scenarios():
    results = evaluate(["iapf", "rvo"], tiny_protocol(), progress=False)
    by_method = {}
    for e in results.episodes:
        by_method.setdefault(e.label, []).append((e.condition, e.trial, e.scenario_seed))
    assert by_method["iapf"] == by_method["rvo"]
    assert len(by_method["iapf"]) == 6


def test_results_do_not_depend_on_worker_count_or_chunking():
    protocol = tiny_protocol()
    one = evaluate(["iapf", "rvo"], protocol, workers=1, chunk_size=3, progress=False)
    two = evaluate(["iapf", "rvo"], protocol, workers=2, chunk_size=1, progress=False)
    assert without_timing(one) == without_timing(two)
    assert markdown_table(one, metrics=DETERMINISTIC_METRICS) == markdown_table(two, metrics=DETERMINISTIC_METRICS)
    assert all(e.predict_seconds > 0 for e in two.episodes)  # the workers measured their predict calls


def test_resume_after_an_interrupted_run_repeats_no_work(tmp_path):
    protocol = tiny_protocol()
    spec = MethodSpec("counting_iapf", label="IAPF")
    n_units = len(work_units([spec], protocol, chunk_size=2))  # 2 conditions x chunks of (2, 1) trials
    assert n_units == 4

    helpers.CALLS.clear()
    partial = evaluate([spec], protocol, out=tmp_path, chunk_size=2, progress=False, max_units=3)  # "interrupted"
    assert not partial.complete and len(helpers.CALLS) == 3
    assert len((tmp_path / RESULTS_FILE).read_text().splitlines()) == 3
    with (tmp_path / RESULTS_FILE).open("a") as handle:
        handle.write('{"key": "cut off in the mid')  # a crash while writing leaves a partial line

    helpers.CALLS.clear()
    with pytest.warns(UserWarning, match=r"results.jsonl: dropped 1 line\(s\) cut short .*\(line 4\)") as caught:
        resumed = evaluate([spec], protocol, out=tmp_path, chunk_size=2, progress=False)
    assert len([w for w in caught if RESULTS_FILE in str(w.message)]) == 1  # one warning, not one per reader
    assert resumed.complete and len(helpers.CALLS) == 1  # only the missing unit ran
    lines = (tmp_path / RESULTS_FILE).read_text().splitlines()
    assert len(lines) == 4 and all(json.loads(line)["key"] for line in lines)  # the cut line is gone from the file

    helpers.CALLS.clear()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        again = evaluate([spec], protocol, out=tmp_path, chunk_size=2, progress=False)
        assert len(read_results(tmp_path / RESULTS_FILE)) == 4
    assert not [w for w in caught if RESULTS_FILE in str(w.message)]  # reruns are silent
    assert helpers.CALLS == []  # everything was there

    clean = evaluate([spec], protocol, out=tmp_path / "clean", chunk_size=2, progress=False)
    assert without_timing(resumed) == without_timing(clean) == without_timing(again)
    assert markdown_table(resumed, metrics=DETERMINISTIC_METRICS) == markdown_table(clean, metrics=DETERMINISTIC_METRICS)


def test_units_follow_the_content_of_the_files_a_method_reads(tmp_path):
    notes = tmp_path / "checkpoint.txt"
    notes.write_text("first training")
    spec = MethodSpec("noted_iapf", {"notes": str(notes)}, label="IAPF")
    other = MethodSpec("counting_iapf", label="plain")
    out = tmp_path / "eval"
    protocol = tiny_protocol()
    helpers.CALLS.clear()
    evaluate([spec], protocol, out=out, chunk_size=3, progress=False)
    assert len(helpers.CALLS) == 2  # one unit per condition
    assert file_fingerprints(spec) == {"notes": hashlib.sha1(b"first training").hexdigest()}
    assert file_fingerprints(other) == {}

    helpers.CALLS.clear()  # a run with one more method plays only the new one's units
    evaluate([spec, other], protocol, out=out, chunk_size=3, progress=False)
    assert helpers.CALLS == [{}, {}]

    notes.write_text("retrained")  # same path, new content: evaluated again
    helpers.CALLS.clear()
    results = evaluate([spec, other], protocol, out=out, chunk_size=3, progress=False)
    assert len(helpers.CALLS) == 2 and results.complete
    assert file_fingerprints(spec) == {"notes": hashlib.sha1(b"retrained").hexdigest()}

    key = spec.key
    moved = tmp_path / "elsewhere" / "checkpoint.txt"  # same content at another path (a moved run folder)
    moved.parent.mkdir()
    notes.rename(moved)
    spec_moved = MethodSpec("noted_iapf", {"notes": str(moved)}, label="IAPF")
    helpers.CALLS.clear()
    assert spec_moved.key == key
    again = evaluate([spec_moved, other], protocol, out=out, chunk_size=3, progress=False)
    assert helpers.CALLS == [] and again.complete  # nothing played again
    assert markdown_table(again, metrics=DETERMINISTIC_METRICS) == markdown_table(results, metrics=DETERMINISTIC_METRICS)


def test_episodes_of_a_checkpoint_that_changed_meanwhile_are_refused_by_name(tmp_path):
    notes = tmp_path / "checkpoint.txt"
    notes.write_text("first training")
    spec = MethodSpec("noted_iapf", {"notes": str(notes)}, label="IAPF")
    results = evaluate([spec], tiny_protocol(), chunk_size=3, progress=False)
    notes.write_text("retrained")  # as if a training wrote the checkpoint while the evaluation ran
    with pytest.raises(ValueError, match=r"\['IAPF'\] belong to none of the method specs"):
        EvaluationResults.build(results.protocol, [spec], results.episodes)


def test_seeds_of_one_label_give_mean_and_sd(tmp_path):
    specs = [MethodSpec("iapf", label="IAPF", seed=0), MethodSpec("iapf", {"k_rep": 800.0}, label="IAPF", seed=1)]
    results = evaluate(specs, tiny_protocol().with_trials(2), progress=False)
    summary = results.summary("IAPF")
    assert summary["tsr"].n == 2
    assert results.labels == ["IAPF"]
    assert " ± " in markdown_table(results)


def test_bad_methods_fail_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        evaluate(["nope"], tiny_protocol(), out=tmp_path, progress=False)
    with pytest.raises(ValueError, match="same method spec is given twice"):
        evaluate(["iapf", "iapf"], tiny_protocol(), out=tmp_path, progress=False)
    with pytest.raises(ValueError, match="already registered"):
        register_method("iapf", helpers.counting_iapf)
    with pytest.raises(ValueError, match="JSON-serialisable"):
        MethodSpec("iapf", {"layout": object()})
    assert not (tmp_path / RESULTS_FILE).exists()
    assert {"iapf", "rvo"} <= set(registered_methods())


def test_results_file_lines_name_their_unit(tmp_path):
    evaluate(["iapf"], tiny_protocol().with_trials(1), out=tmp_path, progress=False)
    entries = [json.loads(line) for line in (tmp_path / RESULTS_FILE).read_text().splitlines()]
    assert [e["condition"] for e in entries] == ["robots=2", "robots=3"]
    assert all(e["method"]["name"] == "iapf" and len(e["episodes"]) == 1 for e in entries)


def test_a_dying_worker_is_explained():
    register_method("dying", helpers.dying_method, overwrite=True)
    with pytest.raises(RuntimeError, match=r"a worker process died.*or use workers=1") as caught:
        evaluate(["dying"], tiny_protocol(), workers=2, chunk_size=1, progress=False)
    assert type(caught.value).__name__ == "RuntimeError"  # not the bare BrokenProcessPool


def test_workers_from_a_script_on_stdin_fail_with_the_reason(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    script = (
        "from sb3_guider.evaluation import evaluate\n"
        "from tests.evaluation.helpers import tiny_protocol\n"
        "evaluate(['iapf'], tiny_protocol(), workers=2, chunk_size=1, progress=False)\n"
        "print('EVALUATED')\n"
    )
    root = Path(__file__).resolve().parents[2]
    result = subprocess.run([sys.executable, "-"], input=script, cwd=root, capture_output=True, text=True, timeout=300)
    assert result.returncode != 0 and "EVALUATED" not in result.stdout
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("RuntimeError: evaluate(workers=2) cannot start its workers: the main module is '<stdin>'")
    assert "re-import the main module" in last and "workers=1" in last
