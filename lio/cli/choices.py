"""The names the command line offers, each taken from the registry that defines it, so that none can drift.

An option that takes one of a registry's names is annotated with an Enum of this module (``fmt: choices.Format``):
typer then offers exactly the registry's names, checks the value and lists them in the help. Such an Enum is
made when it is first looked up (a module ``__getattr__``): the annotations stay strings until typer builds the
command (``from __future__ import annotations``), and :mod:`lio.cli` builds a command only when it runs or
shows its help. The registries' modules import numpy, scipy, h5py and pydantic (1.5 s or more together),
which ``lio --help`` thus never pays. Help texts that list a registry's names are built the same way
(:func:`methods_help`, :func:`format_by_suffix_help`, :func:`benchmarks_help`, inside ``Annotated[...]``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from enum import Enum
from typing import TYPE_CHECKING


def _formats() -> Iterable[str]:
    from lio.data.converters import FORMATS

    return FORMATS


def _csv_presets() -> Iterable[str]:
    from lio.data.converters.csv_presets import PRESETS

    return PRESETS


def _alignments() -> Iterable[str]:
    from lio.metrics import ALIGNMENTS

    return ALIGNMENTS


def _runtimes() -> Iterable[str]:
    from lio.inference import RUNTIMES

    return RUNTIMES


def _imu_grades() -> Iterable[str]:
    from lio.data.imu_model import IMU_GRADES

    return IMU_GRADES


def _init_modes() -> Iterable[str]:
    from filter.frontend import INIT_METHODS

    return INIT_METHODS


def _budgets() -> Iterable[str]:
    from lio.benchmark_config import BUDGETS

    return BUDGETS


def _objectives() -> Iterable[str]:
    from lio.tuning import OBJECTIVES

    return OBJECTIVES


def _selections() -> Iterable[str]:
    from lio.tuning import SELECTIONS

    return SELECTIONS


#: Enum name -> the registry whose names it offers.
REGISTRIES: dict[str, Callable[[], Iterable[str]]] = {
    "Format": _formats,  # lio convert FORMAT, lio run --format
    "CsvPreset": _csv_presets,  # --preset
    "Align": _alignments,  # lio metrics --align
    "Runtime": _runtimes,  # --runtime
    "ImuGrade": _imu_grades,  # lio simulate --imu
    "InitMode": _init_modes,  # --init
    "Budget": _budgets,  # lio benchmark --budget
    "Objective": _objectives,  # lio tune --objective
    "Selection": _selections,  # lio tune --select
}

if TYPE_CHECKING:  # what the type checker sees; at run time each is made by __getattr__ below
    from typing import TypeAlias

    Format: TypeAlias = Enum
    CsvPreset: TypeAlias = Enum
    Align: TypeAlias = Enum
    Runtime: TypeAlias = Enum
    ImuGrade: TypeAlias = Enum
    InitMode: TypeAlias = Enum
    Budget: TypeAlias = Enum
    Objective: TypeAlias = Enum
    Selection: TypeAlias = Enum


def __getattr__(name: str) -> type[Enum]:
    """The Enum ``name`` of :data:`REGISTRIES`, made on first use: one member per registry name, in its order."""
    if name not in REGISTRIES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    choice = Enum(name, [(n, n) for n in REGISTRIES[name]()], type=str, module=__name__)  # type: ignore[misc]
    globals()[name] = choice
    return choice


def methods_help(without: str) -> str:
    """``--methods``: the estimator registry's names, and the default sets (``without``: when the short one)."""
    from lio.estimators import ESTIMATORS
    from lio.pipeline import default_methods

    full, short = (",".join(default_methods(oracle=oracle, has_gt=True)) for oracle in (False, True))
    return f"Comma list of {', '.join(ESTIMATORS)} [default: {full}; {short} {without}]."


def format_by_suffix_help() -> str:
    """``lio run --format``: the converter each suffix stands for (:data:`lio.run.FORMAT_BY_SUFFIX`)."""
    from lio.run import FORMAT_BY_SUFFIX

    by_format: dict[str, list[str]] = {}
    for suffix, fmt in FORMAT_BY_SUFFIX.items():
        by_format.setdefault(fmt, []).append(suffix)
    guesses = ", ".join(f"{'/'.join(suffixes)} {fmt}" for fmt, suffixes in by_format.items())
    return f"The recording's format [default: from the suffix: {guesses}, .h5 canonical]."


def benchmarks_help() -> str:
    """``lio benchmark NAME``: the shipped benchmarks (``lio/configs/benchmarks/``)."""
    from lio.resources import shipped_config_names

    names = ", ".join(n.split("/", 1)[1] for n in shipped_config_names("benchmarks"))
    return f"A shipped benchmark ({names}; `lio configs benchmarks`) or a YAML."
