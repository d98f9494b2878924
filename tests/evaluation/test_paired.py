import pytest

from sb3_guider.evaluation import Condition, EpisodeRecord, EvaluationResults, MethodSpec, Protocol, markdown_report
from sb3_guider.evaluation.paired import paired_bootstrap, paired_differences

CONDITIONS = ("robots=3", "robots=4")


def _episode(label, seed, condition, trial, collided):
    return EpisodeRecord(
        method=f"{label}-{seed}", label=label, method_seed=seed, condition=condition, trial=trial, scenario_seed=trial,
        steps=1, success=(not collided, True), collided=(collided, False), timeout=(False, False), times=(1.0, 1.0),
        energies=(1.0, 1.0), path_lengths=(1.0, 1.0), mean_return=0.0, predict_seconds=0.0, decisions=2,
    )  # fmt: skip


def _results(collides):
    """Rows GUIDER (never collides), B (seed 0 collides on even trials), C (no seeds, collides on trial 0)."""
    conditions = tuple(
        Condition(name=name, robots=2, obstacles=0, vortices=0, min_start_goal=40.0, max_steps=10, trials=10,
                  seed_start=2_100_000 + 1000 * k, seed_stop=2_100_000 + 1000 * k + 10)
        for k, name in enumerate(CONDITIONS)
    )  # fmt: skip
    rows = {"GUIDER": (0, 1), "B": (0, 1), "C": (None,)}
    specs = [MethodSpec("iapf", label=label, seed=seed) for label, seeds in rows.items() for seed in seeds]
    episodes = [
        _episode(label, seed, condition, trial, collides(label, seed, trial))
        for label, seeds in rows.items() for seed in seeds for condition in CONDITIONS for trial in range(10)
    ]  # fmt: skip
    keys = tuple(f"{s.display}-{s.seed}" for s in specs)
    return EvaluationResults(Protocol(name="tiny", world="maritime", conditions=conditions), tuple(specs), tuple(episodes),
                             spec_keys=keys)  # fmt: skip


def _collides(label, seed, trial):
    return (label == "B" and seed == 0 and trial % 2 == 0) or (label == "C" and trial == 0)


def test_rows_are_paired_on_the_same_scenarios_and_a_row_without_seeds_pairs_with_every_seed():
    compared = paired_differences(_results(_collides))
    assert list(compared) == ["B", "C"]
    b, c = compared["B"], compared["C"]
    assert b["pairs"] == 2 * 2 * 10 and c["pairs"] == 2 * 2 * 10  # C's 20 episodes, once for each GUIDER seed
    assert b["tsr"]["mean"] == pytest.approx(10 / 40)  # seed 0's five even trials in two conditions
    assert b["cr"]["mean"] == pytest.approx(-0.5 * 10 / 40)  # one robot of two collided there
    assert b["tsr"]["low"] > 0 and b["tsr"]["low"] <= b["tsr"]["mean"] <= b["tsr"]["high"]
    assert c["tsr"]["mean"] == pytest.approx(4 / 40)
    same = paired_differences(_results(lambda label, seed, trial: False))["B"]["tsr"]
    assert (same["mean"], same["low"], same["high"]) == (0.0, 0.0, 0.0)
    only = paired_differences(_results(_collides), labels=["C"], condition="robots=3")
    assert list(only) == ["C"] and only["C"]["pairs"] == 20
    with pytest.raises(ValueError, match="no row 'D' in this evaluation"):
        paired_differences(_results(_collides), reference="D")


def test_the_report_shows_the_paired_differences_of_guider():
    report = markdown_report(_results(_collides))
    section = report.split("## Paired differences: GUIDER minus each row\n")[1].split("##")[0]
    assert "| B | 40 | +25.00 [" in section and "| C | 40 | +10.00 [" in section
    assert "Paired differences" not in markdown_report(_results(_collides), paired_reference=None)


def test_paired_bootstrap_refuses_too_few_pairs():
    with pytest.raises(ValueError, match="at least 2 paired episodes"):
        paired_bootstrap([1.0], [0.0])
