"""The benchmark file's schema, read and checked once, and the data source it names.

A benchmark file (shipped: ``lio/configs/benchmarks/<name>.yaml``, named ``<name>``; configurations are
paths or shipped names, the data ``source`` a path relative to the working folder; an unknown key is an
error naming the key and the file)::

    name: pyshoe
    description: foot-mounted IMU walks in a Vicon room
    data:
      convert: {format: pyshoe, source: ../shared/data/pyshoe_vicon}   # or
      # simulate: {sequences: 60, duration_s: 30, seed: 0, imu: phone}
      licence: MIT (...)                 # goes into the model card
    split: null                          # null: the converter's / simulator's seeded split, or
                                         #   {train: [...], val: [...], test: [...]} (sequence names)
    models:                              # every model at the same budget (recipe, epochs)
      - {name: ionext, model: ionext}    #   init_from: NAME|CKPT fine-tunes a (pretrained) model
      - {name: resnet_tlio, model: resnet_tlio}
      - {name: ctin, model: ctin, budget_options: {small: {d_model: 32}}}   # options at one budget
      # space: FILE: this model's lio tune --space, in place of filter.space
    budgets:
      small: {train: small, max_epochs: 8}
      full: {train: ionext}
    filter: {tune_trials: 16, tune_methods: [ekf], config: null}   # lio tune on val, or a fixed file
                                         #   tune_each: true: one study per method, in order;
                                         #   space: FILE: lio tune --space (default tune/default);
                                         #   select: one_se: lio tune --select (keep the base within 1 SE);
                                         #   switches: [ekf.scale_states]: boolean options tried flipped
                                         #   at the tuned settings, each kept when it lowers the val ATE;
                                         #   folds: K: calibrate and tune out-of-fold (lio crossval) for
                                         #   folds_models (default the pretrained one) instead of on val
    methods: [network, network_ekf_att, ekf, smoother]
    pretrained: ionext                   # the model written to OUT/pretrained/<name>/ (small budget)
    published: {source: ..., ate_m: {LABEL: {SEQUENCE: METRES}}, note: ...}   # another work's figures,
                                         #   printed beside lio's ATE per test sequence on the page
"""

from __future__ import annotations

import os
from dataclasses import field
from pathlib import Path
from typing import Any, Literal

from lio.config import PositiveInt, from_dict, lio_config, load_yaml
from lio.errors import LioError
from lio.resources import config_file, configs_dir

BENCHMARKS_DIR = configs_dir() / "benchmarks"
BUDGETS = ("small", "full")


@lio_config
class SimulateSpec:
    """``lio simulate`` arguments."""

    sequences: PositiveInt = 60
    duration_s: float = 30.0
    seed: int = 0
    imu: Literal["phone", "consumer", "ideal"] = "phone"
    imu_rate_hz: float = 200.0


@lio_config
class ConvertSpec:
    """``lio convert`` arguments; ``source`` is relative to the repository root (or ``--data-root``)."""

    format: str
    source: Path
    imu_rate_hz: float = 200.0
    seed: int = 0


@lio_config
class DataSpec:
    """Where the benchmark's sequences come from: exactly one of ``simulate`` and ``convert``."""

    simulate: SimulateSpec | None = None
    convert: ConvertSpec | None = None
    licence: str = ""


@lio_config
class SplitSpec:
    """Fixed sequence lists (replacing the converter's split)."""

    train: tuple[str, ...]
    val: tuple[str, ...]
    test: tuple[str, ...]


@lio_config
class BudgetSpec:
    """A training budget: a ``lio train`` config (relative to the repository root) and its overrides."""

    train: Path
    max_epochs: PositiveInt | None = None
    options: dict[str, Any] = field(default_factory=dict)


@lio_config
class BenchModel:
    """A model of the benchmark: a registry name, trained at the benchmark's budget."""

    name: str
    model: str
    options: dict[str, Any] = field(default_factory=dict)  # merged over the budget's options
    budget_options: dict[str, dict[str, Any]] = field(default_factory=dict)  # {budget: options}, over options
    init_from: str | None = None  # fine-tune: start from a pretrained model's name or a checkpoint path
    space: Path | None = None  # this model's lio tune --space, in place of filter.space (e.g. its own detector)


@lio_config
class FilterSpec:
    """The filter configuration: ``lio tune`` on val with ``tune_trials`` trials over ``config``, or
    ``config`` as it is (``tune_trials: null``); ``config: null`` is the built-in defaults."""

    tune_trials: PositiveInt | None = None
    tune_methods: tuple[str, ...] = ("ekf",)
    tune_each: bool = False  # one study per method, in order, each from the config the one before tuned
    config: Path | None = None
    space: Path | None = None  # lio tune --space: a search space in place of configs/tune/default.yaml's lists
    select: Literal["best", "one_se"] = "best"  # lio tune --select: which trial a study's tuned.yaml takes
    switches: tuple[str, ...] = ()
    """Boolean config paths (e.g. ``ekf.scale_states``) tried flipped at the tuned settings after the
    studies, in order; each flip is kept when it lowers its method's val objective."""
    folds: PositiveInt | None = None
    """Cross-validation (``lio crossval``): the filter of each model of ``folds_models`` is calibrated
    (``lio calibrate``) and tuned on every non-test sequence, each predicted by the network of one of
    ``folds`` folds that never trained on it, instead of on val."""
    folds_models: tuple[str, ...] = ()
    """The models selected on the folds (default: the pretrained one); the others are tuned on val."""


@lio_config
class PublishedSpec:
    """Figures another work published on this benchmark's test sequences, printed beside lio's on the page:
    ``ate_m`` maps a row label (e.g. ``AirIO network``) to ``{sequence: ATE [m]}``."""

    source: str
    ate_m: dict[str, dict[str, float]]
    note: str = ""


@lio_config
class BenchmarkConfig:
    """One benchmark: data, split, models x budgets, filter configuration and estimators."""

    name: str
    data: DataSpec
    budgets: dict[str, BudgetSpec]
    models: tuple[BenchModel, ...] = ()
    description: str = ""
    split: SplitSpec | None = None
    filter: FilterSpec = field(default_factory=FilterSpec)
    methods: tuple[str, ...] = ("network", "ekf", "smoother")
    workers: PositiveInt = 2
    init: Literal["gt", "static", "device"] = "gt"
    pretrained: str | None = None
    published: PublishedSpec | None = None


def benchmark_file(name_or_file: str | Path) -> Path:
    """``configs/benchmarks/<name>.yaml`` for a name, else the file given."""
    text = str(name_or_file)
    if text.endswith((".yaml", ".yml")) or "/" in text:
        path = Path(text)
        if not path.is_file():
            raise LioError("no such benchmark file", path=path)
        return path
    path = BENCHMARKS_DIR / f"{text}.yaml"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in BENCHMARKS_DIR.glob("*.yaml"))) or "none"
        raise LioError(f"no benchmark named {text!r} (benchmarks: {known})", field="NAME")
    return path


def load_benchmark(name_or_file: str | Path) -> tuple[BenchmarkConfig, Path]:
    """Read and check a benchmark file (:func:`benchmark_file`); returns it and its path."""
    path = benchmark_file(name_or_file)
    cfg = from_dict(BenchmarkConfig, load_yaml(path), path=path)

    def fail(msg: str, where: str) -> None:
        raise LioError(msg, path=path, field=where)

    if (cfg.data.simulate is None) == (cfg.data.convert is None):
        fail("give exactly one of simulate: and convert:", "data")
    for b in cfg.budgets:
        if b not in BUDGETS:
            fail(f"unknown budget {b!r}; budgets: {', '.join(BUDGETS)}", f"budgets.{b}")
    if not cfg.models:
        fail("name at least one model", "models")
    names = [m.name for m in cfg.models]
    for i, m in enumerate(cfg.models):
        for b in m.budget_options:
            if b not in cfg.budgets:
                fail(f"unknown budget {b!r}; budgets: {', '.join(cfg.budgets)}", f"models[{i}].budget_options.{b}")
        if m.space is not None and not config_file(m.space).is_file():
            fail(f"no such search space file {str(m.space)!r}", f"models[{i}].space")
    for i, sw in enumerate(cfg.filter.switches):
        if cfg.filter.tune_trials is None or sw.split(".")[0] not in cfg.filter.tune_methods:
            fail(
                f"{sw!r} is not an option of a tuned method ({', '.join(cfg.filter.tune_methods)})",
                f"filter.switches[{i}]",
            )
    if len(set(names)) != len(names):
        fail("a model name is listed twice", "models")
    if cfg.filter.folds is not None:
        if cfg.filter.folds < 2 or cfg.filter.tune_trials is None:
            fail("cross-validation needs folds >= 2 and tune_trials", "filter.folds")
        for i, fm in enumerate(cfg.filter.folds_models):
            if fm not in names:
                fail(f"no model named {fm!r}; models: {', '.join(names)}", f"filter.folds_models[{i}]")
    if cfg.pretrained is not None and cfg.pretrained not in names:
        fail(f"no model named {cfg.pretrained!r}; models: {', '.join(names)}", "pretrained")
    if cfg.split is not None:
        lists = [set(getattr(cfg.split, k)) for k in ("train", "val", "test")]
        if not all(lists) or lists[0] & lists[1] or lists[0] & lists[2] or lists[1] & lists[2]:
            fail("train, val and test must be non-empty and disjoint", "split")
    return cfg, path


def data_source(cfg: BenchmarkConfig, data_root: Path | None) -> Path | None:
    """The raw data folder of a ``convert`` benchmark: ``source`` under the repository root, or its last
    component under ``data_root`` (``--data-root``)."""
    conv = cfg.data.convert
    if conv is None:
        return None
    return Path(data_root) / conv.source.name if data_root is not None else Path(os.path.abspath(conv.source))
