import configparser
import re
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
    from sb3_guider.common.resources import config_root
    from sb3_guider.evaluation import load_protocol
    from sb3_guider.experiments.reproduction import load_reproduce_preset

    monkeypatch.chdir(tmp_path)
    assert load_protocol("maritime").name == "maritime"
    _, preset = load_reproduce_preset("quick")
    assert preset.is_relative_to(config_root())
    with pytest.raises(ValueError, match=r"no shipped eval file named 'nope' \(shipped: maritime, quick"):
        load_protocol("nope")
    (tmp_path / "mine.yml").write_text((config_root() / "eval" / "quick.yml").read_text())
    assert load_protocol("mine.yml").name  # an explicit file still wins
    from sb3_guider.experiments.training import load_preset
    from sb3_guider.experiments.tuning import load_tune_preset

    assert load_preset("quick", "iqn") == load_preset(config_root() / "train" / "quick.yml", "iqn")
    assert load_tune_preset("quick").n_timesteps == load_tune_preset(config_root() / "tune" / "quick.yml").n_timesteps
    with pytest.raises(
        ValueError, match=r"no shipped train file named 'nope' \(shipped: iqn_maritime, iqn_terrestrial, quick;"
    ):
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


#: Where the README and the docs may link outside the repository: well-known public project pages and the paper's code.
ALLOWED_LINK_PREFIXES = (
    "https://stable-baselines3.readthedocs.io",
    "https://github.com/DLR-RM/rl-baselines3-zoo",
    "https://optuna.org",
    "https://github.com/lixuyang-m/GUIDER",
)
#: Backticked paths that start like this name files of the repository (others are run folders, e.g. ``results/``).
REPOSITORY_PREFIXES = ("reports/", "zoo_configs/", "benchmarks/", "notebooks/", "sb3_guider/", "envs/", "docs/", "tests/")


def _documents():
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _prose(text):
    """the text outside fenced code blocks (commands in them may name files that a run creates)"""
    return re.sub(r"^```.*?^```", "", text, flags=re.M | re.S)


def documented_paths_missing(documents):
    """links, images and backticked repository paths of ``documents`` that do not exist in the checkout"""
    missing = []
    for doc in documents:
        text = doc.read_text()
        targets = re.findall(r"\]\(([^)\s]+)\)", _prose(text)) + re.findall(r"^```\{image\}\s+(\S+)", text, flags=re.M)
        for target in targets:
            if not re.match(r"[a-z]+://", target) and not target.startswith("#"):
                if not (doc.parent / target.split("#")[0]).exists():
                    missing.append(f"{doc.name}: {target}")
        for code in re.findall(r"`([^`\s]+)`", _prose(text)):
            path = code.rstrip(".,;:")
            placeholder = re.search(r"[<>*{}]|NAME|NNNN|\.\.\.|_build", path)
            if path.startswith(REPOSITORY_PREFIXES) and not placeholder and not (ROOT / path).exists():
                missing.append(f"{doc.name}: {path}")
    return missing


def external_links(documents):
    links = []
    for doc in documents:
        for markdown_link, autolink in re.findall(r"\]\((https?://[^)\s]+)\)|<(https?://[^>\s]+)>", _prose(doc.read_text())):
            links.append(f"{doc.name}: {markdown_link or autolink}")
    return links


def test_the_documented_paths_exist():
    """every file the README and docs/ point to (links, images, `reports/...` paths) is in the repository"""
    documents = _documents()
    assert len(documents) >= 10 and (ROOT / "docs" / "index.md") in documents
    assert documented_paths_missing(documents) == []


def test_the_path_check_fails_on_a_missing_path(tmp_path):
    doc = tmp_path / "page.md"
    doc.write_text("See [the log](no_such_file.md) and `reports/no_such_folder/`; `results/x` is a run folder.\n")
    assert documented_paths_missing([doc]) == ["page.md: no_such_file.md", "page.md: reports/no_such_folder/"]


def test_the_docs_link_outside_only_to_public_project_pages(tmp_path):
    outside = [link for link in external_links(_documents()) if not link.split(": ", 1)[1].startswith(ALLOWED_LINK_PREFIXES)]
    assert outside == []
    doc = tmp_path / "page.md"
    doc.write_text("[notes](https://example.org/x) and <https://optuna.org>\n")
    assert external_links([doc]) == ["page.md: https://example.org/x", "page.md: https://optuna.org"]


def test_the_readme_is_short_and_the_docs_build_runs_in_make_test():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 160
    makefile = (ROOT / "Makefile").read_text()
    assert re.search(r"^test:.*\bdocs\b", makefile, flags=re.M)
    assert re.search(r"^docs:.*\n\t.*sphinx-build -W .*docs docs/_build/html", makefile, flags=re.M)
