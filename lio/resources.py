"""Files that ship inside the ``lio`` package: configurations and pretrained models.

They are package data (``lio/configs/``, ``lio/pretrained/``), found with :mod:`importlib.resources`, so an
installed wheel finds them wherever it is run from. A shipped configuration is named by its path under
``lio/configs/`` without the suffix (``small``, ``tune/stance``, ``benchmarks/euroc``, ``models/ctin``);
wherever lio reads a YAML configuration, a file path or such a name may be given.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

YAML_SUFFIXES = (".yaml", ".yml")


def package_dir(name: str) -> Path:
    """The folder ``lio/<name>`` of the installed package, as a file-system path."""
    return Path(str(files("lio") / name))


def configs_dir() -> Path:
    """``lio/configs``: the shipped training, filter, tuning, benchmark and demo configurations."""
    return package_dir("configs")


def pretrained_dir() -> Path:
    """``lio/pretrained``: one folder per pretrained model (``model.ckpt``, ``filter.yaml``, ``MODEL_CARD.md``)."""
    return package_dir("pretrained")


def shipped_config(name: str) -> Path | None:
    """The shipped configuration called ``name`` (``tune/stance`` -> ``lio/configs/tune/stance.yaml``), or None."""
    if not name or name.startswith(("/", ".")) or ".." in Path(name).parts or "\\" in name:
        return None
    stem = name[: -len(Path(name).suffix)] if name.endswith(YAML_SUFFIXES) else name
    path = configs_dir() / f"{stem}.yaml"
    return path if path.is_file() else None


def shipped_config_names(folder: str = "") -> list[str]:
    """The names of the shipped configurations under ``lio/configs/<folder>``, sorted."""
    root = configs_dir()
    return sorted(str(p.relative_to(root).with_suffix("")) for p in (root / folder).rglob("*.yaml"))


def config_file(ref: str | Path) -> Path:
    """A configuration file: ``ref`` itself where it is a file, else the shipped configuration of that name.

    Neither: ``ref`` as a path (the loader then says that no such file exists)."""
    path = Path(ref)
    if path.is_file() or path.is_dir():
        return path
    shipped = shipped_config(str(ref))
    return shipped if shipped is not None else path
