import configparser
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_directory_is_listed_in_setup_cfg():
    """A non-editable install only ships the packages setup.cfg lists; a forgotten one breaks user installs."""
    config = configparser.ConfigParser()
    config.read(ROOT / "setup.cfg")
    listed = set(config["options"]["packages"].split())
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "sb3_guider").rglob("__init__.py")}
    assert found - listed == set()
    assert "guider_envs" in listed and config["options"]["package_dir"].split().count("guider_envs") == 1
