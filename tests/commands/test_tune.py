import json
import os
import subprocess
import sys
import uuid
from itertools import combinations
from pathlib import Path

import optuna
import pytest
import yaml
from optuna.trial import TrialState

from sb3_guider.cli import main
from sb3_guider.evaluation import protocol_from_dict
from sb3_guider.evaluation.metrics import paper_fitness
from sb3_guider.evaluation.seeds import ALL_SEED_RANGES, TUNING_HELDOUT_SEEDS, TUNING_SEEDS
from sb3_guider.experiments.tuning import (
    TrialSeededSampler,
    claim_trial,
    default_params,
    fail_running,
    issue_tickets,
    load_tune_preset,
    open_storage,
    score_episodes,
)
from sb3_guider.guidance import PGMConfig, PolicyGuidanceModel

ROOT = Path(__file__).resolve().parents[2]
PRESETS = ROOT / "zoo_configs" / "tune"
FINISHED = (TrialState.COMPLETE, TrialState.PRUNED)
#: A tiny IQN: 20 VecEnv steps of 7 slots per trial, a few updates.
TRAIN = {"buffer_size": 2000, "learning_starts": 50, "target_update_interval": 100, "train_freq": 7, "batch_size": 16}
#: A tiny study: terrestrial (no vortex field), one 3-robot stage, 25-step episodes, 2 chunks of 2 episodes.
TUNE = {
    "env": "terrestrial",
    "train_config": "train.yml",
    "n_timesteps": 140,
    "n_slots": 7,
    "stage_steps": 100000,
    "n_trials": 3,
    "scenario": {"robots": 3, "obstacles": 2, "min_start_goal": 30.0, "max_steps": 25},
    "chunks": 2,
    "trials_per_chunk": 2,
    "heldout_trials": 2,
    "top_k": 1,
    "sampler": {"n_startup_trials": 10},
    "pruner": {"type": "median", "n_startup_trials": 1},
    "search_space": {
        "percentile": {"low": 75.0, "high": 97.0},
        "tau_fine": {"low": 0.5, "high": 0.95},
        "tau_coarse": {"low": 0.5, "high": 0.95},
        "lam_start": {"low": 0.5, "high": 1.0},
        "lam_end": {"low": 0.0, "high": 0.3},
        "lam_end_fraction": {"low": 0.25, "high": 1.0},
    },
}
#: The PGM's own gate thresholds: the defaults trial must take these, not PGMConfig's 0.8.
PGM_TAUS = {"tau_fine": 0.7, "tau_coarse": 0.6}
DEFAULTS = {"percentile": 90.0, **PGM_TAUS, "lam_start": 1.0, "lam_end": 0.1, "lam_end_fraction": 1.0}


@pytest.fixture(autouse=True)
def _quiet_optuna():
    verbosity = optuna.logging.get_verbosity()
    yield
    optuna.logging.set_verbosity(verbosity)


@pytest.fixture(scope="module")
def pgm(tmp_path_factory):
    path = tmp_path_factory.mktemp("pgm") / "pgm.pt"
    return PolicyGuidanceModel(PGMConfig(d_model=16, n_heads=2, n_layers=1, d_ff=32, **PGM_TAUS)).save(path)


def write_preset(folder, **changes):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "train.yml").write_text(yaml.safe_dump(TRAIN))
    path = folder / "tiny.yml"
    path.write_text(yaml.safe_dump({**TUNE, **changes}))
    return path


def tune(capsys, preset, pgm, out, *extra):
    code = main(["tune", "--config", str(preset), "--pgm", str(pgm), "--out", str(out), *extra])
    captured = capsys.readouterr()
    if code != 0:
        return code, captured.err
    return code, json.loads(captured.out[captured.out.rindex("\n{") :])


def load(out, name="tiny"):
    return opened(out, name)[0]


def opened(out, name="tiny"):
    """The study and the storage it is on (claim_trial takes its lock there)."""
    storage, _ = open_storage(None, Path(out))
    return optuna.load_study(study_name=name, storage=storage), storage


def in_memory():
    storage = optuna.storages.InMemoryStorage()
    return optuna.create_study(storage=storage), storage


# ---------------------------------------------------------------------- a study in one process


def test_tiny_study_starts_from_the_defaults_and_rechecks_the_best(tmp_path, capsys, pgm):
    preset, out = write_preset(tmp_path), tmp_path / "study"
    code, summary = tune(capsys, preset, pgm, out, "--seed", "3")
    assert code == 0, summary
    assert [r["trial"] for r in summary["ran"]] == [0, 1, 2]
    study = load(out)
    trials = study.get_trials()
    assert [t.number for t in trials] == [0, 1, 2] and all(t.state in FINISHED for t in trials)
    # the first trial is exactly the current defaults, its gate thresholds read from the PGM file
    assert trials[0].params == DEFAULTS and trials[0].user_attrs["defaults"] is True
    assert all(t.params != DEFAULTS for t in trials[1:])
    for t in trials:
        assert (out / t.user_attrs["model"]).is_file() and (out / "trials" / f"{t.number:04d}" / "curve.csv").is_file()
        reported = sorted(t.intermediate_values)
        # one report per chunk; a pruned trial stopped after one of them
        assert reported == [0, 1] if t.state == TrialState.COMPLETE else reported in ([0], [0, 1])
        tuning = t.user_attrs["tuning"]
        assert tuning["fitness"] == pytest.approx(paper_fitness(tuning["tsr"], tuning["cr"], tuning["act"]))
        if t.state == TrialState.COMPLETE:
            assert t.value == tuning["fitness"] == t.intermediate_values[1] and tuning["episodes"] == 4

    best = json.loads((out / "best.json").read_text())
    complete = sorted((t for t in trials if t.state == TrialState.COMPLETE), key=lambda t: (-t.value, t.number))
    # top_k = 1 plus the defaults trial as the baseline, ranked by their held-out fitness
    assert best["checked"] == sorted({complete[0].number} | ({0} if trials[0].state == TrialState.COMPLETE else set()))
    heldout = [e["heldout"]["fitness"] for e in best["ranking"]]
    assert heldout == sorted(heldout, reverse=True) and best["best"] == best["ranking"][0]
    assert best["heldout_seeds"] == [TUNING_HELDOUT_SEEDS.start, TUNING_HELDOUT_SEEDS.start + 2]
    assert best["tuning_seeds"] == [TUNING_SEEDS.start, TUNING_SEEDS.start + 4]
    assert best["best"]["params"] == study.trials[best["best"]["trial"]].params
    assert best["defaults"]["params"] == DEFAULTS and best["best"]["heldout"]["episodes"] == 2
    assert "held-out fitness" in (out / "best.md").read_text()
    assert summary["best"] == best["best"]

    # the same command again: nothing left to run, the study is not extended and best.json is reused
    code, again = tune(capsys, preset, pgm, out, "--seed", "3")
    assert code == 0 and again["ran"] == [] and len(load(out).trials) == 3 and again["best"] == best["best"]
    # another seed or preset is another study: refused before any training
    code, err = tune(capsys, preset, pgm, out, "--seed", "4")
    assert code == 2 and "another configuration" in err
    storage = f"sqlite:///{out / 'study.db'}"
    code, err = tune(capsys, preset, pgm, tmp_path / "elsewhere", "--seed", "4", "--storage", storage)
    assert code == 2 and "exists with a different seed" in err and not (tmp_path / "elsewhere" / "trials").exists()


def test_pruned_trials_stop_early_and_leave_nothing_to_recheck(tmp_path, capsys, pgm):
    # Eq. 5 is at most 1, so a threshold of 10 prunes every trial at its first check after the warm-up chunk
    preset = write_preset(tmp_path, chunks=3, n_trials=2, pruner={"type": "threshold", "lower": 10.0, "n_warmup_steps": 1})
    code, summary = tune(capsys, preset, pgm, tmp_path / "study")
    assert code == 0 and [r["state"] for r in summary["ran"]] == ["PRUNED", "PRUNED"]
    trials = load(tmp_path / "study").get_trials()
    assert [t.state for t in trials] == [TrialState.PRUNED] * 2
    assert all(sorted(t.intermediate_values) == [0, 1] for t in trials)  # chunk 3 of 3 never ran
    assert all(t.user_attrs["tuning"]["episodes"] == 4 for t in trials)
    best = json.loads((tmp_path / "study" / "best.json").read_text())
    assert best["best"] is None and best["ranking"] == [] and best["trials"] == {"pruned": 2}
    assert "No trial completed" in (tmp_path / "study" / "best.md").read_text()


# ---------------------------------------------------------------------- many processes, one storage


def _storage_url(kind, tmp_path):
    if kind == "journal":
        return str(tmp_path / "study.log")
    if kind == "sqlite":
        return f"sqlite:///{tmp_path / 'shared.db'}"
    url = os.environ.get("GUIDER_TEST_POSTGRES_URL")
    if not url:
        pytest.skip("set GUIDER_TEST_POSTGRES_URL=postgresql://USER:PASS@HOST/DB to run against a PostgreSQL server")
    from sqlalchemy.engine import make_url

    driver = make_url(url).get_dialect().driver  # SQLAlchemy 2.1: postgresql:// is psycopg 3, +psycopg2 the old one
    pytest.importorskip(driver, reason=f"the PostgreSQL test needs the driver {driver} (bash .ci/postgres.sh installs it)")
    return url


@pytest.mark.parametrize("kind", ["journal", "sqlite", "postgresql"])
def test_two_processes_share_one_study_without_losing_or_repeating_trials(tmp_path, pgm, kind):
    url = _storage_url(kind, tmp_path)
    name = f"shared-{uuid.uuid4().hex[:8]}"  # a PostgreSQL server may hold earlier runs' studies
    preset = write_preset(tmp_path)
    # each process may run 3 trials and the study 4: only the total may stop them, and it must not be overshot
    command = [sys.executable, "-m", "sb3_guider.cli", "tune", "--config", str(preset), "--pgm", str(pgm),
               "--out", str(tmp_path / "study"), "--storage", url, "--study-name", name, "--n-trials", "3",
               "--total-trials", "4"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    workers = [subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    outputs = [worker.communicate(timeout=240) for worker in workers]
    assert [w.returncode for w in workers] == [0, 0], [err[-2000:] for _, err in outputs]
    ran = [[r["trial"] for r in json.loads(out[out.rindex("\n{") :])["ran"]] for out, _ in outputs]
    assert not set(ran[0]) & set(ran[1]) and sorted(ran[0] + ran[1]) == [0, 1, 2, 3]

    storage, _ = open_storage(url, tmp_path / "study")
    try:
        study = optuna.load_study(study_name=name, storage=storage)
        trials = study.get_trials()
        assert [t.number for t in trials] == [0, 1, 2, 3]  # none lost, none added, none numbered twice
        assert all(t.state in FINISHED for t in trials)  # nothing left RUNNING, WAITING or FAIL
        assert trials[0].params == DEFAULTS
        # per-trial seeding: two processes with one --seed never propose the same parameters
        assert all(a.params != b.params for a, b in combinations(trials, 2))
        workers_seen = {t.user_attrs["worker"].rsplit(":", 1)[1] for t in trials}
        assert workers_seen <= {str(w.pid) for w in workers}
        assert name + ".guider-setup-lock" not in optuna.get_all_study_names(storage)  # the set-up lock was released
        best = json.loads((tmp_path / "study" / "best.json").read_text())  # written by whichever process finished last
        assert sum(best["trials"].values()) == 4
    finally:
        if kind == "postgresql":
            optuna.delete_study(study_name=name, storage=storage)


# ---------------------------------------------------------------------- seeding, claiming, scoring


def _sample(study, n):
    def objective(trial):
        return trial.suggest_float("x", 0.0, 1.0) + trial.suggest_float("y", 0.0, 1.0)

    study.optimize(objective, n_trials=n)
    return [t.params for t in study.trials]


def test_trial_seeded_sampler_gives_a_trial_the_same_draws_in_any_process():
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    alone = _sample(optuna.create_study(sampler=TrialSeededSampler(7, n_startup_trials=10)), 4)
    assert _sample(optuna.create_study(sampler=TrialSeededSampler(7, n_startup_trials=10)), 4) == alone
    assert _sample(optuna.create_study(sampler=TrialSeededSampler(8, n_startup_trials=10)), 4) != alone
    # two "processes" (study objects with their own sampler) alternating on one storage
    storage = optuna.storages.InMemoryStorage()
    first = optuna.create_study(storage=storage, study_name="s", sampler=TrialSeededSampler(7, n_startup_trials=10))
    second = optuna.load_study(storage=storage, study_name="s", sampler=TrialSeededSampler(7, n_startup_trials=10))
    for study in (first, second, first, second):
        _sample(study, 1)
    assert [t.params for t in first.trials] == alone
    # what the per-trial seeds prevent: plain TPE with one seed in each process repeats its start-up draws
    storage = optuna.storages.InMemoryStorage()
    plain = [optuna.create_study(storage=storage, study_name="p", sampler=optuna.samplers.TPESampler(seed=7))]
    plain.append(optuna.load_study(storage=storage, study_name="p", sampler=optuna.samplers.TPESampler(seed=7)))
    for study in plain:
        _sample(study, 1)
    assert plain[0].trials[0].params == plain[0].trials[1].params


def test_claiming_never_creates_a_trial():
    study, storage = in_memory()
    assert claim_trial(study, storage) is None and study.trials == []
    study.enqueue_trial({"x": 0.5})
    trial = claim_trial(study, storage)
    assert trial is not None and trial.number == 0 and trial.suggest_float("x", 0, 1) == 0.5
    assert claim_trial(study, storage) is None and len(study.trials) == 1 and study.trials[0].state == TrialState.RUNNING
    assert optuna.get_all_study_names(storage) == [study.study_name]  # the claim lock was released


def test_a_claim_that_finds_its_ticket_taken_outside_the_lock_fails_the_trial_ask_made():
    study, storage = in_memory()
    study.enqueue_trial({"x": 0.5})
    real_ask = study.ask

    def ask_after_another_process():  # a plain Optuna process pops the ticket between the claim's look and its ask
        real_ask()
        return real_ask()

    study.ask = ask_after_another_process
    assert claim_trial(study, storage) is None
    assert [t.state for t in study.trials] == [TrialState.RUNNING, TrialState.FAIL]  # the extra trial does not count


def test_tickets_top_up_to_the_total_and_replace_failed_and_stale_trials():
    study, storage = in_memory()
    assert issue_tickets(study, 3, {"x": 0.25}) == 3  # the defaults first, then blank tickets
    assert [t.system_attrs["fixed_params"] for t in study.trials] == [{"x": 0.25}, {}, {}]
    assert issue_tickets(study, 3, {"x": 0.25}) == 0  # topping up again adds nothing
    crashed, killed = claim_trial(study, storage), claim_trial(study, storage)
    study.tell(crashed, state=TrialState.FAIL)
    assert killed.number == 1 and issue_tickets(study, 3, {"x": 0.25}) == 1  # the failed trial is replaced
    assert fail_running(study) == [1] and issue_tickets(study, 3, {"x": 0.25}) == 1  # so is a stale RUNNING one
    alive = [t for t in study.trials if t.state != TrialState.FAIL]
    assert len(study.trials) == 5 and len(alive) == 3 and {t.state for t in alive} == {TrialState.WAITING}


def test_score_takes_the_step_cap_as_act_when_no_robot_arrives():
    from sb3_guider.evaluation import EpisodeRecord

    record = EpisodeRecord(method="m", label="m", method_seed=None, condition="c", trial=0, scenario_seed=0, steps=25,
                           success=(False, False), collided=(True, False), timeout=(False, True), times=(1.0, 12.5),
                           energies=(0.0, 0.0), path_lengths=(0.0, 0.0), mean_return=0.0, predict_seconds=0.0,
                           decisions=1)  # fmt: skip
    scores = score_episodes([record], max_steps=25, decision_period=0.5)
    assert scores["act"] == 12.5 and scores["cr"] == 0.5
    assert scores["fitness"] == pytest.approx(0.0 - 2.0 * 0.5 - 0.5 * 12.5 / 60.0)


# ---------------------------------------------------------------------- seeds and presets


def test_seed_ranges_are_pairwise_disjoint_and_tuning_seeds_are_refused_by_test_protocols():
    for (a, first), (b, second) in combinations(ALL_SEED_RANGES.items(), 2):
        assert first.stop <= second.start or second.stop <= first.start, (a, b)
    for seeds, name in ((TUNING_SEEDS, "tuning"), (TUNING_HELDOUT_SEEDS, "tuning held-out")):
        data = {"name": "t", "world": "terrestrial", "conditions": [
            {"robots": 3, "obstacles": 2, "vortices": 0, "min_start_goal": 30.0, "max_steps": 20, "trials": 1,
             "seeds": [seeds.start, seeds.start + 1]}]}  # fmt: skip
        with pytest.raises(ValueError, match=f"overlaps the {name} seeds"):
            protocol_from_dict(data)


@pytest.mark.parametrize("name", ["quick", "maritime"])
def test_shipped_presets_are_valid_and_contain_the_defaults(name):
    preset = load_tune_preset(PRESETS / f"{name}.yml")
    params = default_params(preset, PGMConfig())
    assert params["percentile"] == 90.0 and (params["lam_start"], params["lam_end"]) == (1.0, 0.1)
    assert preset.env == "maritime" and preset.n_trials and preset.objective == "fitness"
    assert {"percentile", "tau_fine", "tau_coarse", "lam_start", "lam_end", "lam_end_fraction"} <= {
        p.name for p in preset.search_space
    }


@pytest.mark.parametrize(
    ("changes", "extra", "message"),
    [
        ({"n_trail": 3}, [], "unknown key(s) ['n_trail']"),
        ({"search_space": {"percentil": {"low": 75.0, "high": 97.0}}}, [], "unknown parameter 'percentil'"),
        ({"search_space": {"percentile": {"low": 91.0, "high": 97.0}}}, [], "default percentile=90.0"),
        ({"search_space": {"tau_fine": {"low": 0.75, "high": 0.95}}}, [], "default tau_fine=0.7"),  # the PGM's 0.7
        ({"search_space": {"percentile": {"low": 75.0, "high": 120.0}}}, [], "not a valid percentile"),
        ({"search_space": {"window": {"choices": [5, 100]}}}, [], "min_history can reach 10"),
        ({"search_space": {"learning_rate": {"low": 0.0, "high": 1.0e-3, "log": True}}}, [], "search_space.learning_rate"),
        ({"scenario": {"robots": 3, "vortices": 2}}, [], "vortices must be 0"),
        ({"pruner": {"type": "median", "percentile": 50.0}}, [], "unknown key(s) ['percentile']"),
        ({"pruner": {"type": "hyperband"}}, [], "pruner.type"),
        ({"train_config": "missing.yml"}, [], "train_config: no file"),
        ({"n_timesteps": 0}, [], "n_timesteps must be an integer >= 1"),
        ({}, ["--storage", "study.db"], "neither a URL"),
        ({}, ["--storage", "nosuchdialect://host/db"], "not a usable database URL"),
        ({}, ["--storage", "sqlite://"], "in-memory"),
        ({}, ["--total-trials", "0"], "--total-trials"),
    ],
)
def test_bad_presets_and_storages_exit_2_before_training(tmp_path, capsys, pgm, changes, extra, message):
    preset = write_preset(tmp_path, **changes)
    code, err = tune(capsys, preset, pgm, tmp_path / "study", *extra)
    assert code == 2 and "guider tune: error:" in err and message in err
    assert not (tmp_path / "study" / "trials").exists()


def test_a_train_config_with_a_schedule_key_is_refused(tmp_path, capsys, pgm):
    preset = write_preset(tmp_path)
    (tmp_path / "train.yml").write_text(yaml.safe_dump({**TRAIN, "curriculum": "dense"}))
    code, err = tune(capsys, preset, pgm, tmp_path / "study")
    assert code == 2 and "train_config train.yml: curriculum is not supported by tune" in err


def test_missing_pgm_exits_2(tmp_path, capsys):
    code, err = tune(capsys, write_preset(tmp_path), tmp_path / "none.pt", tmp_path / "study")
    assert code == 2 and "--pgm: no PGM file" in err


def _dead_pid():
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()  # gone, and reaped
    return process.pid


def test_a_plain_rerun_after_a_kill_fails_the_dead_trial_reruns_its_parameters_and_finishes(tmp_path, capsys, pgm):
    from sb3_guider.experiments.tuning import WORKER_ATTR, worker_alive

    preset, out = write_preset(tmp_path, n_trials=2), tmp_path / "study"
    code, summary = tune(capsys, preset, pgm, out, "--n-trials", "0")  # the study and its tickets, nothing run
    assert code == 0 and summary["ran"] == [] and summary["best"] is None
    study, storage = opened(out)
    killed = claim_trial(study, storage)  # the defaults trial, claimed (it is RUNNING) by a process then killed
    assert study.trials[0].user_attrs[WORKER_ATTR].endswith(f":{os.getpid()}")
    worker = study.trials[0].user_attrs[WORKER_ATTR].rsplit(":", 1)[0] + f":{_dead_pid()}"
    killed.set_user_attr(WORKER_ATTR, worker)
    assert worker_alive(worker) is False and worker_alive(f"{worker.rsplit(':', 1)[0]}:{os.getpid()}") is True
    assert worker_alive("another-machine:1") is None

    code, summary = tune(capsys, preset, pgm, out)  # plainly, no --fail-running
    assert code == 0, summary
    trials = load(out).get_trials()
    assert [t.state for t in trials] == [TrialState.FAIL] + [t.state for t in trials[1:]]
    assert all(t.state in FINISHED for t in trials[1:]) and len(trials) == 3  # the total of 2 alive trials kept
    retry = next(t for t in trials if t.user_attrs.get("retry_of") == 0)
    assert retry.params == DEFAULTS and retry.user_attrs["defaults"] is True  # its parameters, run again
    assert summary["best"] is not None and (out / "best.json").is_file()


def test_a_trial_of_a_live_process_stays_running_and_the_hint_names_fail_running(tmp_path, capsys, pgm):
    preset, out = write_preset(tmp_path, n_trials=1), tmp_path / "study"
    assert tune(capsys, preset, pgm, out, "--n-trials", "0")[0] == 0
    claim_trial(*opened(out))  # RUNNING, owned by this (live) process
    code = main(["tune", "--config", str(preset), "--pgm", str(pgm), "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0 and load(out).trials[0].state == TrialState.RUNNING and not (out / "best.json").exists()
    assert "--fail-running" in text and "--n-trials 0" not in text and f":{os.getpid()})" in text


def test_only_trials_of_gone_processes_of_this_machine_and_pid_namespace_are_failed_and_enqueued_again():
    from sb3_guider.experiments.tuning import WORKER_ATTR, WORKER_PIDNS_ATTR, fail_dead_running, this_worker

    study, storage = in_memory()
    issue_tickets(study, 4, {"x": 0.25})
    trials = [claim_trial(study, storage) for _ in range(4)]
    host = this_worker().rsplit(":", 1)[0]
    dead = f"{host}:{_dead_pid()}"
    owners = {0: dead, 1: this_worker(), 2: "another-machine:12345", 3: dead}
    for trial in trials:
        trial.set_user_attr(WORKER_ATTR, owners[trial.number])
    trials[3].set_user_attr(WORKER_PIDNS_ATTR, "pid:[1]")  # another container
    assert fail_dead_running(study) == [0]
    states = [t.state for t in study.trials]
    assert states == [TrialState.FAIL, TrialState.RUNNING, TrialState.RUNNING, TrialState.RUNNING, TrialState.WAITING]
    assert study.trials[4].system_attrs["fixed_params"] == {"x": 0.25} and study.trials[4].user_attrs["retry_of"] == 0
    assert issue_tickets(study, 4, {"x": 0.25}) == 0  # the retry keeps the total
