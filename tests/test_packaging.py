import configparser
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_directory_is_listed_in_setup_cfg():
    """A non-editable install only ships the packages setup.cfg lists; a forgotten one breaks user installs."""
    config = configparser.ConfigParser()
    config.read(ROOT / "setup.cfg")
    listed = set(config["options"]["packages"].split())
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "sb3_guider").rglob("__init__.py")}
    assert found - listed == set()
    assert "guider_envs" in listed and config["options"]["package_dir"].split().count("guider_envs") == 1


def _package_data_globs():
    config = configparser.ConfigParser()
    config.read(ROOT / "setup.cfg")
    return config["options.package_data"]["sb3_guider"].split()


def test_every_shipped_config_is_package_data():
    """presets, protocols, prompts and seeds live in sb3_guider/configs/ and a wheel ships every one of them"""
    import fnmatch

    globs = _package_data_globs()
    files = [
        p.relative_to(ROOT / "sb3_guider").as_posix() for p in (ROOT / "sb3_guider" / "configs").rglob("*") if p.is_file()
    ]
    files = [f for f in files if "__pycache__" not in f]
    assert len(files) >= 20
    unshipped = [f for f in files if not any(fnmatch.fnmatch(f, g.replace("**/", "*/")) for g in globs)]
    assert unshipped == []
    # the repository's documented paths (README, reports/*/command.json) still lead there
    assert (ROOT / "zoo_configs").resolve() == (ROOT / "sb3_guider" / "configs").resolve()
    assert (ROOT / "zoo_configs" / "train" / "iqn_maritime.yml").is_file()


def test_no_code_reads_configs_next_to_the_checkout():
    """``Path(__file__).parents[2] / "zoo_configs"`` points outside the package in a non-editable install"""
    import re

    pattern = re.compile(r"parents\[\d\]\s*/\s*[\"']zoo_configs")
    offenders = [str(p) for p in (ROOT / "sb3_guider").rglob("*.py") if pattern.search(p.read_text())]
    assert offenders == []


def test_shipped_names_work_from_any_folder(tmp_path, monkeypatch):
    from sb3_guider.commands.reproduce import load_reproduce_preset
    from sb3_guider.common.resources import config_root
    from sb3_guider.evaluation import load_protocol

    monkeypatch.chdir(tmp_path)
    assert load_protocol("maritime").name == "maritime"
    _, preset = load_reproduce_preset("quick")
    assert preset.is_relative_to(config_root())
    with pytest.raises(ValueError, match=r"no shipped eval file named 'nope' \(shipped: maritime, quick"):
        load_protocol("nope")
    (tmp_path / "mine.yml").write_text((config_root() / "eval" / "quick.yml").read_text())
    assert load_protocol("mine.yml").name  # an explicit file still wins
    from sb3_guider.commands.train import load_preset
    from sb3_guider.commands.tune import load_tune_preset

    assert load_preset("quick", "iqn") == load_preset(config_root() / "train" / "quick.yml", "iqn")
    assert load_tune_preset("quick").n_timesteps == load_tune_preset(config_root() / "tune" / "quick.yml").n_timesteps
    with pytest.raises(ValueError, match=r"no preset file 'nope' \(shipped: iqn_maritime, iqn_terrestrial, quick\)"):
        load_preset("nope", "iqn")


def test_install_requires_are_ranges_and_ci_pins_are_constraints():
    config = configparser.ConfigParser()
    config.read(ROOT / "setup.cfg")
    requirements = [
        r for r in config["options"]["install_requires"].splitlines() if r.strip() and not r.strip().startswith("#")
    ]
    assert requirements and not [r for r in requirements if "==" in r]
    constraints = (ROOT / "constraints.txt").read_text().split()
    assert {"torch==2.13.0", "stable-baselines3==2.9.2", "gymnasium==1.4.0"} <= set(constraints)
    makefile = (ROOT / "Makefile").read_text()
    assert "-c constraints.txt torch==2.13.0" in makefile and '-c constraints.txt -e ".[dev]"' in makefile


@pytest.mark.slow
def test_the_wheel_works_outside_the_checkout():
    """.ci/wheel_smoke.sh: the wheel in a fresh venv runs guider demo and a dry-run reproduce from another folder"""
    import subprocess
    import sys

    result = subprocess.run(
        ["bash", str(ROOT / ".ci" / "wheel_smoke.sh"), sys.executable], capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "wheel smoke: passed" in result.stderr
