"""
The whole GUIDER pipeline as resumable units: the preset, the plan of work units and the report of
``guider reproduce`` (whose docstring describes the stages, the resuming and the presets; the command runs the
units, each an ordinary ``guider`` sub-command).
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import subprocess
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from sb3_guider.common.resources import check_keys, read_yaml_mapping, resolve_config, shipped
from sb3_guider.common.stages import config_hash, file_digest
from sb3_guider.experiments.distillation import PGM_SIZE_KEYS, check_pgm_size
from sb3_guider.guidance.privileged import SAFETY_TARGETS, PrivilegedDistillConfig

STAGES = ("distill", "train", "safety", "evolve", "evaluate", "report")
#: The evolve stage's search: ``ga`` (the paper's, ``guider evolve`` on one checkpoint) or ``mix`` (the low-noise
#: search, ``guider risk-search search``: the test's mix of conditions, >= 2 checkpoints, constants tuned by Optuna,
#: the finalists re-scored on held-out scenarios).
EVOLVE_SEARCHES = ("ga", "mix")
ALGORITHMS = ("iqn", "pgm_iqn", "ieqn")
ENVS = ("maritime", "terrestrial")
#: The shipped presets (``quick``, ``laptop``, ``paper``), inside the package so that any install finds them.
PRESET_DIR = shipped("reproduce")
PRESET_SECTIONS: dict[str, set[str]] = {
    "distill": {"snapshots", "epochs", "behaviour", "seed"},
    "train": {"algos", "config", "timesteps", "stage_steps", "n_slots", "percentile", "checkpoint_every", "curve_every"},
    # search: mix (the low-noise search of `guider risk-search search`) instead of the paper's GA takes the last keys
    "evolve": {
        "population",
        "generations",
        "trials",
        "max_steps",
        "workers",
        "seed",
        "checkpoint_seed",
        "compare_trials",
        "search",
        "checkpoint_seeds",
        "tuning_trials",
        "min_trials",
        "max_trials",
        "heldout_trials",
        "finalists",
        "veto",
    },
    "evaluate": {"protocol", "trials", "workers", "chunk_size"},
}
#: Optional sections: ``safety`` distils the privileged simulator teacher into a PGM with a safety head on the
#: Phase-1 policy's own states (``guider distill --teacher simulator``); GUIDER then deploys its collision veto.
OPTIONAL_SECTIONS: dict[str, set[str]] = {
    "safety": {
        "snapshots",
        "rounds",
        "epochs",
        "alpha",
        "pos_weight",
        "target",
        "seed",
        "checkpoint_seed",
        "veto_threshold",
        "veto_penalty",
        *PGM_SIZE_KEYS,
    },
}
#: Table 3 rows and the ablations: label -> (evaluation registry name, the training run it needs or None).
EVALUATED_METHODS: dict[str, tuple[str, str | None]] = {
    "IAPF": ("iapf", None),
    "RVO": ("rvo", None),
    "IQN": ("iqn", "iqn"),
    "IEQN": ("ieqn", "ieqn"),
    "Ada-IQN": ("ada-iqn", "iqn"),
    "ART-IQN": ("art-iqn", "iqn"),
    "GUIDER": ("guider", "pgm_iqn"),
    "GUIDER (w/o RA)": ("guider-wo-ra", "pgm_iqn"),
    "GUIDER-Ada": ("guider-ada", "pgm_iqn"),
    "GUIDER-ART": ("guider-art", "pgm_iqn"),
}
#: With a ``safety`` section, GUIDER acts under the veto and these rows show what each part adds (Table 3 / Fig. 8).
VETO_ABLATIONS: dict[str, tuple[str, str, bool]] = {  # label -> (registry name, training run, with the veto)
    "GUIDER (w/o veto)": ("guider", "pgm_iqn", False),
    "IQN + veto": ("iqn", "iqn", True),
    "Ada-IQN + veto": ("ada-iqn", "iqn", True),
}


def load_reproduce_preset(preset: str) -> tuple[dict[str, Any], Path]:
    """
    Read and check a reproduce preset.

    :param preset: ``quick``, ``paper`` (files in ``zoo_configs/reproduce/``) or the path of a YAML file.
    :return: ``(preset, the file it came from)``; relative paths in it are resolved against that file's folder.
    """
    path = resolve_config(preset, "reproduce", "--preset")
    data = read_yaml_mapping(path, f"--preset {path}")
    _check_preset(data, path)
    return data, path


def _check_safety(safety: dict[str, Any] | None, path: Path) -> None:
    """The safety PGM's size keys and target, checked before any stage runs (a wrong one would fail hours in)."""
    try:
        check_pgm_size({k: v for k, v in (safety or {}).items() if k in PGM_SIZE_KEYS})
    except ValueError as error:
        raise ValueError(f"--preset {path}: safety: {error}") from None
    target = (safety or {}).get("target", PrivilegedDistillConfig.safety_target)
    if target not in SAFETY_TARGETS:
        raise ValueError(f"--preset {path}: safety.target must be one of {list(SAFETY_TARGETS)}, got {target!r}")
    penalty = (safety or {}).get("veto_penalty", 0.0)
    per_world = penalty if isinstance(penalty, dict) else {"": penalty}
    for world, value in per_world.items():
        key = f"safety.veto_penalty.{world}" if world else "safety.veto_penalty"
        if world and world not in ("maritime", "terrestrial"):
            raise ValueError(f"--preset {path}: safety.veto_penalty names an unknown world {world!r}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value < float("inf"):
            raise ValueError(f"--preset {path}: {key} must be a number >= 0 (or one per world), got {value!r}")


def _check_evolve(data: dict[str, Any], seeds: list[int], path: Path) -> None:
    """The evolve section's search, its checkpoints and whether it plays under the safety stage's veto."""
    search = data["evolve"].setdefault("search", "ga")
    if search not in EVOLVE_SEARCHES:
        raise ValueError(f"--preset {path}: evolve.search must be one of {list(EVOLVE_SEARCHES)}, got {search!r}")
    if search == "mix":  # the search plays >= 2 training seeds, by default the first two
        searched = data["evolve"].setdefault("checkpoint_seeds", seeds[:2])
        if not isinstance(searched, list) or len(set(searched)) < 2 or not set(searched) <= set(seeds):
            raise ValueError(
                f"--preset {path}: evolve.search: mix needs checkpoint_seeds, >= 2 of the seeds {seeds}; got {searched!r}"
            )
    veto = data["evolve"].setdefault("veto", False)
    if not isinstance(veto, bool):
        raise ValueError(f"--preset {path}: evolve.veto must be true or false, got {veto!r}")
    if veto and (search != "mix" or "safety" not in data):
        raise ValueError(
            f"--preset {path}: evolve.veto plays the search under the safety stage's veto: it needs evolve.search: mix"
            " and a safety section"
        )


def _check_preset(data: dict[str, Any], path: Path) -> None:
    """Check the sections and keys of a preset; resolve its per-environment files against ``path``'s folder."""
    where = f"--preset {path}"
    check_keys(where, data, {"name", "seeds", "envs", *PRESET_SECTIONS, *OPTIONAL_SECTIONS})
    for section, keys in {**PRESET_SECTIONS, **OPTIONAL_SECTIONS}.items():
        if section in OPTIONAL_SECTIONS and section not in data:
            continue
        if section not in data:
            raise ValueError(f"{where}: missing section {section!r} (a mapping)")
        check_keys(where, data[section], keys, section)
    seeds = data.get("seeds")
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and s >= 0 for s in seeds):
        raise ValueError(f"--preset {path}: seeds must be a non-empty list of non-negative integers, got {seeds!r}")
    algos = data["train"].get("algos", list(ALGORITHMS))
    if not isinstance(algos, list) or not set(algos) <= set(ALGORITHMS) or not algos:
        raise ValueError(f"--preset {path}: train.algos must be a list drawn from {list(ALGORITHMS)}, got {algos!r}")
    data["train"]["algos"] = algos
    _check_evolve(data, seeds, path)
    if "safety" in data and "pgm_iqn" not in algos:
        raise ValueError(f"--preset {path}: the safety stage distils on PGM-IQN's states: train.algos needs pgm_iqn")
    _check_safety(data.get("safety"), path)
    for section, key in (("train", "config"), ("evaluate", "protocol")):
        per_env = data[section].get(key)
        if not isinstance(per_env, dict) or not set(per_env) <= set(ENVS) or not per_env:
            raise ValueError(f"--preset {path}: {section}.{key} must map environments ({', '.join(ENVS)}) to files")
        for env, file in per_env.items():
            resolved = (path.parent / file).resolve()
            if not resolved.is_file():
                raise ValueError(f"--preset {path}: {section}.{key}.{env} file {str(resolved)!r} does not exist")
            per_env[env] = str(resolved)


# ---------------------------------------------------------------------- work units


@dataclass
class Unit:
    """
    One resumable piece of work.

    :param key: ``"<env>/<stage>/<name>"``, the entry in ``stages.json``.
    :param stage: One of :data:`STAGES`.
    :param argv: The ``guider`` sub-command it runs (``None`` for in-process work).
    :param inputs: Files whose contents enter the hash (they must exist when the unit runs).
    :param outputs: Files that must exist for the unit to count as finished.
    :param folder: The unit's output folder (moved aside when its configuration changes).
    :param action: In-process work run after ``argv`` (if any).
    :param always: Rerun every time (cheap units such as the report).
    :param run_flags: Flags that change how ``argv`` runs, not what it computes (``--learner-process``): passed to the
        command, left out of the hash, so that a finished unit stays finished without them.
    :param out: The run's output folder: paths inside it enter the hash relative to it.
    """

    key: str
    stage: str
    argv: list[str] | None
    inputs: list[Path] = field(default_factory=list)
    outputs: list[Path] = field(default_factory=list)
    folder: Path | None = None
    action: Callable[[], Any] | None = None
    always: bool = False
    run_flags: list[str] = field(default_factory=list)
    out: Path | None = None

    def digest(self) -> str:
        """
        Hash of the command and the input files' contents, the same wherever the run folder and the checkout lie:
        paths inside ``out`` count relative to it, other input files (configs, protocols) by name and content. A run
        folder moved elsewhere, or resumed from another checkout, keeps its finished units; an edited config reruns.
        """
        outside = {str(p): f"<{p.name}>" for p in self.inputs if self.out is None or not p.is_relative_to(self.out)}
        prefix = f"{self.out}{os.sep}" if self.out is not None else None

        def portable(text: str) -> str:
            if text in outside:
                return outside[text]
            return text.replace(prefix, f"<out>{os.sep}") if prefix else text  # also inside --method-json values

        argv = None if self.argv is None else [portable(arg) for arg in self.argv]
        return config_hash({"argv": argv, "inputs": [[portable(str(p)), file_digest(str(p))] for p in self.inputs]})

    def missing_inputs(self) -> list[Path]:
        """Inputs not (yet) on disk."""
        return [p for p in self.inputs if not p.is_file()]


def _run_folder(out: Path, env: str, algo: str, seed: int) -> Path:
    return out / env / "train" / f"{algo}_s{seed}"


def plan(
    preset: dict[str, Any],
    out: Path,
    envs: Sequence[str],
    seeds: Sequence[int],
    workers: int | None,
    learner_process: bool = False,
    trials: int | None = None,
) -> list[Unit]:
    """
    The work units of a run, in execution order.

    :param preset: A checked preset (:func:`load_reproduce_preset`).
    :param out: The output folder.
    :param envs: Environments to run.
    :param seeds: Training seeds (a subset of the preset's).
    :param workers: Override of the evolution and evaluation worker counts.
    :param learner_process: Train with the learner process.
    :param trials: Override of the evaluation's trials per condition.
    """
    if trials is not None and trials < 1:
        raise ValueError(f"--trials must be >= 1, got {trials}")
    units: list[Unit] = []
    distill, train, evolve, evaluate = (preset[s] for s in ("distill", "train", "evolve", "evaluate"))
    for env in envs:
        root = out / env
        pgm = root / "distill" / "pgm.pt"
        argv = ["distill", "--env", env, "--out", str(root / "distill"), "--no-progress"]
        argv += _flags(
            distill, {"snapshots": "--snapshots", "epochs": "--epochs", "behaviour": "--behaviour", "seed": "--seed"}
        )
        outputs = [pgm, root / "distill" / "validation.json"]
        units.append(Unit(f"{env}/distill", "distill", argv, outputs=outputs, out=out))

        for seed in seeds:
            for algo in train["algos"]:
                folder = _run_folder(out, env, algo, seed)
                argv = ["train", "--algo", "ieqn" if algo == "ieqn" else "iqn", "--env", env, "--out", str(folder)]
                argv += ["--config", train["config"][env], "--seed", str(seed), "--tensorboard", str(root / "tensorboard")]
                argv += _flags(
                    train,
                    {
                        "timesteps": "--timesteps",
                        "stage_steps": "--stage-steps",
                        "n_slots": "--n-slots",
                        "checkpoint_every": "--checkpoint-every",
                        "curve_every": "--curve-every",
                    },
                )
                inputs = [Path(train["config"][env])]
                if algo == "pgm_iqn":
                    argv += ["--guidance", str(pgm), "--percentile", str(train.get("percentile", 90.0))]
                    inputs.append(pgm)
                outputs = [folder / "final_model.zip", folder / "curve.csv"]
                run_flags = ["--learner-process"] if learner_process else []
                key = f"{env}/train/{algo}_s{seed}"
                units.append(Unit(key, "train", argv, inputs, outputs, folder, run_flags=run_flags, out=out))

        safety = preset.get("safety")
        veto: dict[str, Any] = {}
        if safety is not None:
            behaviour = _run_folder(out, env, "pgm_iqn", safety.get("checkpoint_seed", preset["seeds"][0])) / "final_model.zip"
            folder = root / "safety"
            argv = ["distill", "--teacher", "simulator", "--env", env, "--behaviour", str(behaviour), "--out", str(folder)]
            flags = {
                "snapshots": "--snapshots",
                "rounds": "--rounds",
                "epochs": "--epochs",
                "alpha": "--alpha",
                "pos_weight": "--safety-pos-weight",
                "target": "--safety-target",
                "seed": "--seed",
                **{key: "--" + key.replace("_", "-") for key in PGM_SIZE_KEYS},
            }
            argv += ["--no-progress", *_flags(safety, flags)]
            outputs = [folder / "pgm.pt", folder / "validation.json"]
            units.append(Unit(f"{env}/safety", "safety", argv, [behaviour], outputs, folder, out=out))
            veto = _veto_kwargs(folder / "pgm.pt", safety, env)

        phase1_algo = "pgm_iqn" if "pgm_iqn" in train["algos"] else "iqn"
        folder = root / "evolve"
        if evolve["search"] == "mix":
            program = folder / "winner" / "best_risk_alpha.py"
            models = [_run_folder(out, env, phase1_algo, s) / "final_model.zip" for s in evolve["checkpoint_seeds"]]
            units.append(_search_unit(env, folder, program, evolve, models, out, veto if evolve.get("veto") else {}))
        else:
            program = folder / "best_risk_alpha.py"
            phase1 = _run_folder(out, env, phase1_algo, evolve.get("checkpoint_seed", preset["seeds"][0]))
            units.append(_ga_unit(env, folder, evolve, phase1 / "final_model.zip", workers, out))

        folder = root / "eval"
        argv = ["evaluate", "--protocol", evaluate["protocol"][env], "--out", str(folder), "--no-progress"]
        argv += ["--workers", str(workers or evaluate.get("workers", 1))]
        argv += _flags(
            {**evaluate, "trials": trials or evaluate.get("trials")}, {"trials": "--trials", "chunk_size": "--chunk-size"}
        )
        inputs = [Path(evaluate["protocol"][env])]
        rows = {label: (name, run, label == "GUIDER") for label, (name, run) in EVALUATED_METHODS.items()}
        if veto:
            rows.update(VETO_ABLATIONS)
            inputs.append(Path(veto["veto"]))
        for label, (name, run, vetoed) in rows.items():
            if run is None:
                argv += ["--method-json", json.dumps({"name": name, "label": label})]
                continue
            if run not in train["algos"]:
                continue
            for seed in seeds:
                model = _run_folder(out, env, run, seed) / "final_model.zip"
                kwargs: dict[str, Any] = {"checkpoint": str(model)}
                if name == "guider":
                    kwargs["program"] = str(program)
                if vetoed:
                    kwargs.update(veto)
                argv += ["--method-json", json.dumps({"name": name, "kwargs": kwargs, "label": label, "seed": seed})]
                inputs += [model] + ([Path(kwargs["program"])] if "program" in kwargs else [])
        inputs = list(dict.fromkeys(inputs))
        units.append(Unit(f"{env}/evaluate", "evaluate", argv, inputs, [folder / "table.md"], folder, out=out))

    units.append(
        Unit(
            "report",
            "report",
            None,
            outputs=[out / "report.md"],
            action=lambda: write_reproduce_report(out, envs),
            always=True,
        )
    )
    return units


def _ga_unit(env: str, folder: Path, evolve: dict[str, Any], phase1_model: Path, workers: int | None, out: Path) -> Unit:
    """The paper's search (``guider evolve`` on one Phase-1 checkpoint), then its comparison with Ada and constants."""
    argv = ["evolve", "--env", env, "--checkpoint", str(phase1_model), "--out", str(folder)]
    flags = {
        "population": "--population",
        "generations": "--generations",
        "trials": "--trials",
        "max_steps": "--max-steps",
        "seed": "--seed",
    }
    argv += [*_flags(evolve, flags), "--workers", str(workers or evolve.get("workers", 1))]
    compare = _comparison_action(env, phase1_model, folder, evolve, workers)
    outputs = [folder / "best_risk_alpha.py", folder / "comparison.json"]
    return Unit(f"{env}/evolve", "evolve", argv, [phase1_model], outputs, folder, compare, out=out)


def _veto_kwargs(pgm: Path, safety: dict[str, Any], env: str) -> dict[str, Any]:
    """The veto's method keywords from the safety section (the penalty, one number or one per world, only where set,
    so earlier runs keep their configuration hashes)."""
    veto: dict[str, Any] = {"veto": str(pgm), "veto_threshold": float(safety.get("veto_threshold", 0.5))}
    penalty = safety.get("veto_penalty", 0.0)
    penalty = penalty.get(env, 0.0) if isinstance(penalty, dict) else penalty
    if penalty:
        veto["veto_penalty"] = float(penalty)
    return veto


def _search_unit(
    env: str, folder: Path, program: Path, evolve: dict[str, Any], models: list[Path], out: Path, veto: dict[str, Any]
) -> Unit:
    """The low-noise search (``guider risk-search search``) on several Phase-1 checkpoints, under the safety stage's
    veto when ``veto`` names it; its held-out re-score names the winner, so it needs no comparison afterwards."""
    argv = ["risk-search", "search", "--env", env, "--checkpoints", *map(str, models), "--out", str(folder)]
    inputs = list(models)
    if veto:  # the flags only then, so a search without the veto keeps its configuration hash
        argv += ["--veto", veto["veto"], "--veto-threshold", str(veto["veto_threshold"])]
        if "veto_penalty" in veto:
            argv += ["--veto-penalty", str(veto["veto_penalty"])]
        inputs.append(Path(veto["veto"]))
    flags = {
        "population": "--population",
        "generations": "--generations",
        "seed": "--seed",
        "tuning_trials": "--tuning-trials",
        "min_trials": "--min-trials",
        "max_trials": "--max-trials",
        "heldout_trials": "--heldout-trials",
        "finalists": "--finalists",
        "max_steps": "--max-steps",
    }
    outputs = [program, folder / "search.json"]
    return Unit(f"{env}/evolve", "evolve", argv + _flags(evolve, flags), inputs, outputs, folder, out=out)


def _evolution_lines(evolve: Path, out: Path, section: dict[str, Any]) -> list[str]:
    """The report's evolve section (the paper GA's or the low-noise search's); fills ``section`` for report.json."""
    lines: list[str] = []
    if (evolve / "search.json").is_file() and (evolve / "winner" / "best_risk_alpha.py").is_file():
        lines += ["```python", (evolve / "winner" / "best_risk_alpha.py").read_text().rstrip(), "```", ""]
        search = json.loads((evolve / "search.json").read_text())
        section["evolution"] = {k: search.get(k) for k in ("candidates_played", "discarded_share", "search_seconds", "veto")}
        section["finalists"] = search["finalists"]
        lines += [_finalists_table(search), ""]
        if (evolve / "fitness_curve.png").is_file():
            lines += [f"![fitness per generation]({_relative(evolve / 'fitness_curve.png', out)})", ""]
    elif (evolve / "best_risk_alpha.py").is_file():
        lines += ["```python", (evolve / "best_risk_alpha.py").read_text().rstrip(), "```", ""]
        if (evolve / "report.json").is_file():
            evo = json.loads((evolve / "report.json").read_text())
            section["evolution"] = {k: evo.get(k) for k in ("best", "discarded_share")}
            lines += [
                f"Discarded by validation: {100 * float(evo.get('discarded_share') or 0.0):.1f} % (paper: 3.5 %).",
                "",
            ]
        if (evolve / "comparison.md").is_file():
            section["comparison"] = json.loads((evolve / "comparison.json").read_text())
            lines += [(evolve / "comparison.md").read_text().rstrip(), ""]
        if (evolve / "fitness.png").is_file():
            lines += [f"![fitness per generation]({_relative(evolve / 'fitness.png', out)})", ""]
    else:
        lines += ["(evolve stage not run)", ""]
    return lines


def _finalists_table(search: dict[str, Any]) -> str:
    """The low-noise search's held-out re-score: every finalist against Ada's rule, paired on the same episodes."""
    finals = search["finalists"]
    paired = finals.get("paired_vs_reference", {})
    veto = search.get("veto")
    played_under = ""
    if veto:
        penalty = f", risk penalty {veto['penalty']:g}" if veto.get("penalty") else ""
        played_under = f" under the collision veto (threshold {veto['threshold']:g}{penalty})"
    rows = [
        f"Low-noise search: {search['candidates_played']} candidates played{played_under} in "
        f"{search['search_seconds']:.0f} s, "
        f"{100 * float(search.get('discarded_share') or 0.0):.1f} % discarded; winner of the held-out re-score: "
        f"**{finals['winner']}**.",
        "",
        "| finalist | search F | held-out F ± SE | TSR | CR | vs Ada: mean [95 % CI] |",
        "|---|---|---|---|---|---|",
    ]
    for final in finals["finalists"]:
        held, vs = final["heldout"], paired.get(final["name"])
        found = "–" if final["search_fitness"] is None else f"{final['search_fitness']:.3f}"
        versus = "reference" if vs is None else f"{vs['mean']:+.3f} [{vs['low']:+.3f}, {vs['high']:+.3f}]"
        rows.append(
            f"| {final['name']} | {found} | {held['fitness']:.3f} ± {held['se']:.3f} | {100 * held['tsr']:.1f}% "
            f"| {100 * held['cr']:.1f}% | {versus} |"
        )
    return "\n".join(rows)


def _flags(section: dict[str, Any], names: dict[str, str]) -> list[str]:
    """Command-line flags for the keys of a preset section that are set (``None`` values are left to the command)."""
    argv: list[str] = []
    for key, flag in names.items():
        if section.get(key) is not None:
            argv += [flag, str(section[key])]
    return argv


def _comparison_action(
    env: str, checkpoint: Path, folder: Path, evolve: dict[str, Any], workers: int | None
) -> Callable[[], dict[str, Any]]:
    """The evolved function against Ada's rule and constant α, written to ``comparison.json`` / ``.md``."""

    def compare() -> dict[str, Any]:
        from sb3_guider.evaluation.compare import compare_risk_functions, comparison_markdown
        from sb3_guider.evaluation.fitness import DeploymentFitness

        fitness = DeploymentFitness(
            str(checkpoint),
            env,
            trials=int(evolve.get("compare_trials") or evolve.get("trials", 10)),
            workers=workers or int(evolve.get("workers", 1)),
            max_steps=int(evolve.get("max_steps", 360)),
        )
        comparison = compare_risk_functions((folder / "best_risk_alpha.py").read_text(), fitness)
        (folder / "comparison.json").write_text(json.dumps(comparison, indent=2))
        (folder / "comparison.md").write_text(comparison_markdown(comparison) + "\n")
        return {"evolved_fitness": comparison["fitness_same_scenarios"]["evolved"]["fitness"]}

    return compare


# ---------------------------------------------------------------------- running


def versions() -> dict[str, str]:
    """Versions of the software that produced a run (and the git commit of the checkout, if any)."""
    import numpy
    import stable_baselines3
    import torch

    import sb3_guider

    found = {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "sb3_guider": sb3_guider.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "numpy": numpy.__version__,
    }
    try:
        root = Path(__file__).resolve().parents[2]
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if commit.returncode == 0:
            found["git_commit"] = commit.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return found


def _relative(path: Path, base: Path) -> str:
    return os.path.relpath(path, base)


def _training_curves(train: Path) -> tuple[dict[str, list[Path]], list[str]]:
    """
    The learning curves of the finished training runs under ``train``, by method label, and the names of the runs
    that have not finished (no ``final_model.zip``: still training or killed), which the report leaves out: a partial
    curve's "final" values would be those of an earlier curriculum stage.
    """
    groups: dict[str, list[Path]] = {}
    unfinished: list[str] = []
    for algo, label in (("iqn", "IQN"), ("pgm_iqn", "PGM-IQN"), ("ieqn", "IEQN")):
        curves = sorted(train.glob(f"{algo}_s*/curve.csv")) if train.is_dir() else []
        finished = []
        for curve in (c for c in curves if ".stale-" not in str(c)):
            if (curve.parent / "final_model.zip").is_file():
                finished.append(curve)
            else:
                unfinished.append(curve.parent.name)
        if finished:
            groups[label] = finished
    return groups, unfinished


def write_reproduce_report(out: Path, envs: Sequence[str]) -> dict[str, Any]:
    """
    Write ``OUT/report.md``, ``OUT/report.json`` and ``OUT/figures/`` from whatever stages have finished.

    :param out: The run folder.
    :param envs: Environments to report.
    :return: The content of ``report.json``.
    """
    from sb3_guider.evaluation.curves import curves_summary, plot_learning_curves, stage_starts
    from sb3_guider.evaluation.paper import paper_table3_markdown
    from sb3_guider.experiments.distillation import format_summary

    figures = out / "figures"
    history = out / "command.json"
    runs = json.loads(history.read_text()).get("runs", []) if history.is_file() else []
    report: dict[str, Any] = {"generated": datetime.now(timezone.utc).isoformat(timespec="seconds"), "versions": versions()}
    report["commands"] = [run["argv"] for run in runs]
    lines = ["# GUIDER reproduction report", "", f"Generated {report['generated']}. Made by:", ""]
    for run in runs:
        commit = f", commit {run['git_commit'][:10]}" if run.get("git_commit") else ""
        lines.append(f"- `{shlex.join(run['argv'])}` ({run['started']}, preset `{run['preset']}`{commit})")
    lines += ["", "Versions (at report time): " + ", ".join(f"{k} {v}" for k, v in report["versions"].items()), ""]
    for env in envs:
        root = out / env
        section: dict[str, Any] = {}
        lines += [f"## {env.capitalize()}", ""]

        validation = root / "distill" / "validation.json"
        lines += ["### Policy Guidance Model (held-out teacher labels)", ""]
        if validation.is_file():
            section["pgm_validation"] = json.loads(validation.read_text())
            lines += ["```", format_summary(section["pgm_validation"]), "```", ""]
        else:
            lines += ["(distill stage not run)", ""]

        safety = root / "safety" / "validation.json"
        if safety.is_file():  # the privileged distillation of a preset with a safety section
            safety_validation = json.loads(safety.read_text())  # (`report` is report.json)
            section["safety_validation"] = safety_validation
            head = safety_validation["safety"]
            lines += [
                "### Safety head (simulator teacher, held-out states of the last DAgger round)",
                "",
                f"{head['n_states']} states, {100 * head['positive_rate']:.2f} % of the (state, action) pairs lead to "
                f"an unavoidable collision; AUC {head['auc']:.3f}, Brier {head['brier']:.4f}, precision "
                f"{head['precision']:.3f} / recall {head['recall']:.3f} at the veto threshold {head['threshold']}; "
                f"fine head coverage {100 * safety_validation['fine_coverage']:.1f} % / accuracy "
                f"{100 * safety_validation['fine_accuracy']:.1f} %.",
                "",
            ]
        groups, unfinished = _training_curves(root / "train")
        section["unfinished_training_runs"] = unfinished
        lines += ["### Training curves (Fig. 4 style)", ""]
        if unfinished:
            lines += [f"Left out, not finished (no `final_model.zip`): {', '.join(unfinished)}.", ""]
        if groups:
            section["training"] = curves_summary(groups)
            try:
                starts = stage_starts(next(iter(groups.values()))[0])
                figure = figures / f"{env}_fig4_training.png"
                plot_learning_curves(groups, figure, stage_starts=starts, title=f"{env}: training")
                lines += [f"![training curves]({_relative(figure, out)})", ""]
            except ValueError as error:  # a curve too short to plot: the table still says what there is
                lines += [f"(no figure: {error})", ""]
            lines += [_curves_table(section["training"]), "", _stage_ends_table(section["training"]), ""]
        else:
            lines += ["(train stage not run)", ""]

        lines += ["### Evolved risk function (Table 2 style)", ""]
        lines += _evolution_lines(root / "evolve", out, section)

        lines += ["### Table 3: this run", ""]
        table = root / "eval" / "table.md"
        if table.is_file():
            lines += [
                _all_conditions(table.read_text()),
                "",
                f"Per condition: [{_relative(table, out)}]({_relative(table, out)}).",
                "",
            ]
            for name, caption in (
                ("fig5_metrics.png", "metrics vs robots (Fig. 5 style)"),
                ("fig8_ablation_tsr.png", "component-wise ablation, TSR vs robots (Fig. 8 style)"),
                ("fig7_trajectories.png", "trajectories (Fig. 7 style)"),
            ):
                if (root / "eval" / name).is_file():
                    lines += [f"![{caption}]({_relative(root / 'eval' / name, out)})", ""]
        else:
            lines += ["(evaluate stage not run)", ""]
        lines += [
            "### Table 3: the paper (100 trials per condition, RL rows over 5 seeds)",
            "",
            paper_table3_markdown(env),
            "",
        ]
        report[env] = section
    (out / "report.md").write_text("\n".join(lines))
    (out / "report.json").write_text(json.dumps(report, indent=2, default=str))
    return report


def _all_conditions(table: str) -> str:
    """The caption and the "All conditions" table of an evaluation's ``table.md`` (per-condition tables left out)."""
    caption = next((line for line in table.splitlines() if line and not line.startswith(("#", "|"))), "")
    start = table.find("## All conditions")
    if start < 0:
        return table.rstrip()
    body = table[start + len("## All conditions") :]
    end = body.find("\n## ")
    return "\n".join([caption, "", (body if end < 0 else body[:end]).strip()]).strip()


def _stage_ends_table(summary: dict[str, Any]) -> str:
    def cell(entry: dict[str, Any], percent: bool = False, decimals: int = 1) -> str:
        scale, unit = (100.0, " %") if percent else (1.0, "")
        return f"{scale * entry['mean']:.{decimals}f} ± {scale * entry['std']:.{decimals}f}{unit}"

    lines = [
        "| Run | end of stage | success rate | collision rate | mean reward | cumulative successes |",
        "|---|---|---|---|---|---|",
    ]
    for label, entry in summary.items():
        for stage, values in entry["stages"].items():
            cells = [
                cell(values["success_rate"], percent=True),
                cell(values["collision_rate"], percent=True),
                cell(values["mean_reward"]),
                cell(values["successes"], decimals=0),
            ]
            lines.append(f"| {label} | {int(stage) + 1} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("At the end of each curriculum stage: the mean of the stage's last 10 curve rows (the last row for the")
    lines.append("cumulative successes) of each seed, then mean ± SD over the seeds.")
    return "\n".join(lines)


def _curves_table(summary: dict[str, Any]) -> str:
    lines = [
        "| Run | seeds | final mean reward | final success rate | final collision rate | cumulative successes |",
        "|---|---|---|---|---|---|",
    ]
    for label, entry in summary.items():
        cells = [
            f"{entry['mean_reward']['mean']:.2f} ± {entry['mean_reward']['std']:.2f}",
            f"{100 * entry['success_rate']['mean']:.1f} ± {100 * entry['success_rate']['std']:.1f} %",
            f"{100 * entry['collision_rate']['mean']:.1f} ± {100 * entry['collision_rate']['std']:.1f} %",
            f"{entry['successes']['mean']:.0f} ± {entry['successes']['std']:.0f}",
        ]
        lines.append(f"| {label} | {entry['n_runs']} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Final values: mean of the last 10 curve rows of each seed (robot episodes during training, exploration on).")
    return "\n".join(lines)
