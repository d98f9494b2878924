"""The files shipped inside the package: presets, protocols, prompts and seed programs (``sb3_guider/configs/``).

The repository's ``zoo_configs/`` is a link to that folder, so ``zoo_configs/train/iqn_maritime.yml`` and the like
work from a checkout, and :func:`shipped` finds the same files in any install (``pip install .`` or a wheel).
"""

from __future__ import annotations

import importlib.resources
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

#: The shipped folders, by what they hold.
KINDS = ("eval", "evolution", "guidance", "reproduce", "train", "tune", "zoo")


def config_root() -> Path:
    """The ``configs`` folder of the installed package (a real folder: pip installs unpack the wheel)."""
    return Path(str(importlib.resources.files("sb3_guider").joinpath("configs")))


def shipped(*parts: str) -> Path:
    """
    A path inside the shipped configs, e.g. ``shipped("eval", "maritime.yml")``.

    :param parts: Path components below ``configs/``.
    :return: The path (it need not exist).
    """
    return config_root().joinpath(*parts)


def shipped_names(kind: str) -> list[str]:
    """The names (file stems) of the shipped YAML files of one kind, e.g. ``["maritime", "quick", ...]``."""
    folder = shipped(kind)
    return sorted(p.stem for p in folder.glob("*.yml")) if folder.is_dir() else []


def resolve_config(value: str, kind: str, option: str) -> Path:
    """
    The file a ``--preset``/``--protocol``/``--config`` value means: an existing file path as given, else a
    shipped name (``quick`` -> ``configs/<kind>/quick.yml``), from any working folder.

    :param value: What the user typed.
    :param kind: The shipped folder to look names up in (one of :data:`KINDS`).
    :param option: The option's name, for the error message.
    :raises ValueError: neither a file nor a shipped name (the message lists the shipped names).
    """
    path = Path(value)
    if path.is_file():
        return path
    if not path.suffix and path.name == value:
        candidate = shipped(kind, f"{value}.yml")
        if candidate.is_file():
            return candidate
    names = ", ".join(shipped_names(kind)) or "none found"
    if path.suffix:
        raise ValueError(f"{option} {value} not found (or give a shipped name: {names})")
    raise ValueError(f"{option}: no shipped {kind} file named {value!r} (shipped: {names}; or give a YAML path)")


def read_yaml_mapping(path: Path, where: str) -> dict[str, Any]:
    """
    The mapping at the top of a YAML file (an empty file is an empty mapping).

    :param path: The file.
    :param where: What names it in an error (``--config PATH``).
    :raises ValueError: not valid YAML, or not a mapping.
    """
    import yaml

    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ValueError(f"{where}: not valid YAML: {error}") from error
    return check_keys(where, {} if data is None else data, None)


def check_keys(where: str, mapping: Any, allowed: Iterable[str] | None = None, section: str | None = None) -> dict[str, Any]:
    """
    Refuse what is not a mapping, and keys outside ``allowed``, in the one error style of every config file.

    :param where: What names the file (``--preset PATH``).
    :param mapping: The value read.
    :param allowed: The keys it may hold (``None``: any).
    :param section: The section the mapping is (named in the message), if any.
    :return: The mapping.
    :raises ValueError: ``"{where}: unknown key(s) [...] in 'section'; allowed: [...]"`` or ``"expected a mapping"``.
    """
    inside = f" in {section!r}" if section is not None else ""
    if not isinstance(mapping, Mapping):
        raise ValueError(f"{where}: expected a mapping{inside}, got {type(mapping).__name__}")
    if allowed is not None:
        allowed = set(allowed)
        unknown = sorted(set(map(str, mapping)) - allowed)
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {unknown}{inside}; allowed: {sorted(allowed)}")
    return dict(mapping)
