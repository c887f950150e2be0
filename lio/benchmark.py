"""``lio benchmark``: one named benchmark end to end, from raw data to a published table and model.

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
                                         #   at the tuned settings, each kept when it lowers the val ATE
    methods: [network, network_ekf_att, ekf, smoother]
    pretrained: ionext                   # the model written to OUT/pretrained/<name>/ (small budget)

Stages (each timed): data (``lio convert`` / ``lio simulate`` into ``OUT/data``, skipped when present),
train (every model on the train/val split, through :mod:`lio.ablation`'s run reuse in ``OUT/runs``),
tune (``lio tune`` on val per model), evaluate (``lio evaluate`` on test per model). ``OUT/benchmark.json``
and ``.md`` hold the result and, at the small budget, ``OUT/pretrained/<name>/`` the model as it would ship
(``model.ckpt``, ``filter.yaml``, ``MODEL_CARD.md``). The library writes only into ``OUT``; :func:`publish`
copies a finished benchmark to a results folder and a pretrained folder (``tools/publish_benchmark.py``
gives it the repository's ``docs/results`` and ``lio/pretrained``).
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import field
from pathlib import Path
from typing import Any, Literal

from lio.config import PositiveInt, from_dict, lio_config, load_yaml
from lio.errors import LioError
from lio.outputs import atomic_write_json, atomic_write_text
from lio.resources import config_file, configs_dir

#: Where the git commit of a run is read (a checkout of lio; an installed wheel has none: "unknown").
SOURCE_ROOT = Path(__file__).resolve().parents[1]
BENCHMARKS_DIR = configs_dir() / "benchmarks"
BUDGETS = ("small", "full")
#: A pretrained model file that ships in the repository is at most this large.
MAX_MODEL_BYTES = 5_000_000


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
        if m.space is not None and not _config_path(m.space).is_file():
            fail(f"no such search space file {str(m.space)!r}", f"models[{i}].space")
    for i, sw in enumerate(cfg.filter.switches):
        if cfg.filter.tune_trials is None or sw.split(".")[0] not in cfg.filter.tune_methods:
            fail(
                f"{sw!r} is not an option of a tuned method ({', '.join(cfg.filter.tune_methods)})",
                f"filter.switches[{i}]",
            )
    if len(set(names)) != len(names):
        fail("a model name is listed twice", "models")
    if cfg.pretrained is not None and cfg.pretrained not in names:
        fail(f"no model named {cfg.pretrained!r}; models: {', '.join(names)}", "pretrained")
    if cfg.split is not None:
        lists = [set(getattr(cfg.split, k)) for k in ("train", "val", "test")]
        if not all(lists) or lists[0] & lists[1] or lists[0] & lists[2] or lists[1] & lists[2]:
            fail("train, val and test must be non-empty and disjoint", "split")
    return cfg, path


def _config_path(p: Path) -> Path:
    """A configuration named in a benchmark file: a path, or a shipped configuration's name (``small``)."""
    return config_file(p)


def data_source(cfg: BenchmarkConfig, data_root: Path | None) -> Path | None:
    """The raw data folder of a ``convert`` benchmark: ``source`` under the repository root, or its last
    component under ``data_root`` (``--data-root``)."""
    conv = cfg.data.convert
    if conv is None:
        return None
    return Path(data_root) / conv.source.name if data_root is not None else Path(os.path.abspath(conv.source))


def prepare_data(cfg: BenchmarkConfig, data_dir: Path, data_root: Path | None, path: Path) -> str:
    """Convert or simulate into ``data_dir`` unless it holds ``splits.json``; apply a fixed split.
    Returns what was done (``"reused"``, ``"simulated"``, ``"converted"``)."""
    from lio.data.splits import read_splits, write_splits

    done = "reused"
    if not (data_dir / "splits.json").is_file():
        if data_dir.exists():
            shutil.rmtree(data_dir)
        if cfg.data.simulate is not None:
            from lio.data.simulator import simulate_dataset

            s = cfg.data.simulate
            simulate_dataset(data_dir, s.sequences, s.duration_s, s.seed, s.imu, s.imu_rate_hz)
            done = "simulated"
        else:
            from lio.data.converters import convert

            c, src = cfg.data.convert, data_source(cfg, data_root)
            assert c is not None and src is not None
            if not src.exists():
                raise LioError("raw data not found (give --data-root DIR)", path=src, field="data.convert.source")
            convert(c.format, src, data_dir, imu_rate_hz=c.imu_rate_hz, seed=c.seed)
            done = "converted"
    if cfg.split is not None:
        want = {k: list(getattr(cfg.split, k)) for k in ("train", "val", "test")}
        if read_splits(data_dir) != want:
            have = {p.stem for p in data_dir.glob("*.h5")}
            missing = sorted(n for v in want.values() for n in v if n not in have)
            if missing:
                raise LioError(f"the data has no sequence {missing[0]!r}", path=path, field="split")
            write_splits(data_dir, want, f"fixed lists of benchmark {cfg.name}")
    return done


def _ablation(cfg: BenchmarkConfig, budget: str, data_dir: Path, runs_dir: Path, path: Path) -> Any:
    """The benchmark's training as an :class:`lio.ablation.AblationConfig` (one data set, every model)."""
    from lio.ablation import AblationConfig, DatasetSpec, ModelSpec

    if budget not in cfg.budgets:
        raise LioError(f"budget {budget!r} is not defined (defined: {', '.join(cfg.budgets)})", path=path)
    b = cfg.budgets[budget]
    models = tuple(
        ModelSpec(
            name=m.name,
            train=_config_path(b.train),
            model=m.model,
            options={**b.options, **m.options, **m.budget_options.get(budget, {})},
            max_epochs=b.max_epochs,
        )
        for m in cfg.models
    )
    return AblationConfig(
        datasets=(DatasetSpec(cfg.name, data_dir, "test"),),
        models=models,
        methods=cfg.methods,
        workers=cfg.workers,
        init=cfg.init,
        runs_dir=runs_dir,
    )


def machine_info() -> dict[str, Any]:
    """CPU model and count, torch threads, Python and torch versions, the git commit of the checkout."""
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(
            ["git", "-C", str(SOURCE_ROOT), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = bool(
            subprocess.run(
                ["git", "-C", str(SOURCE_ROOT), "status", "--porcelain", "--untracked-files=no"],
                capture_output=True,
                text=True,
                check=True,
            ).stdout.strip()
        )
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = "unknown", False
    return {
        "cpu": cpu,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "matmul_gflops": matmul_gflops(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "git_commit": commit + ("-dirty" if dirty else ""),
    }


def matmul_gflops(n: int = 1024, repeats: int = 10) -> float:
    """GFLOP/s of an ``n x n`` float32 matrix product (``2 n^3`` flops) at torch's thread count, best of ``repeats``."""
    import torch

    a, b = torch.randn(n, n), torch.randn(n, n)
    best = float("inf")
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t0)
    return round(2 * n**3 / best / 1e9, 2)


def _metres(summary: dict[str, Any], method: str) -> dict[str, float]:
    """Mean ATE / RTE / ALE in metres over the sequences where ``method`` ran to a usable end."""
    import numpy as np

    from lio.results import RunStatus

    rows = [
        s["methods"][method]
        for s in summary["per_sequence"]
        if RunStatus.from_text(str(s["methods"][method]["status"])).usable
    ]
    return {k: float(np.mean([r[k] for r in rows])) if rows else float("nan") for k in ("ate_m", "rte_m", "ale_m")}


def _real_time_factor(summary: dict[str, Any], method: str) -> float:
    """Sequence time over wall time of ``method`` (its own run in an evaluation worker) over the split."""
    wall = sum(float(s["methods"][method]["wall_s"]) for s in summary["per_sequence"])
    return sum(float(s["duration_s"]) for s in summary["per_sequence"]) / wall if wall > 0 else float("nan")


def _model_result(summary: dict[str, Any], methods: tuple[str, ...]) -> dict[str, Any]:
    """Per method: x100 normalised errors, mean metres, orientation source, real-time factor and failed runs."""
    out = {}
    for m in methods:
        e = summary["methods"][m]
        out[m] = {
            "real_time_factor": _real_time_factor(summary, m),
            "ate_x100": 100 * e["ate_norm"],
            "rte_x100": 100 * e["rte_norm"],
            "ale_x100": 100 * e["ale_norm"],
            **_metres(summary, m),
            "orientation": summary["orientation"][m],
            "failed": list(e.get("failed", [])),
        }
    return out


def _stage(timings: dict[str, float], key: str, t0: float) -> None:
    timings[key] = round(time.perf_counter() - t0, 1)


def run_benchmark(
    name_or_file: str | Path,
    out: str | Path | None = None,
    *,
    budget: str = "small",
    data_root: str | Path | None = None,
    progress: bool = True,
    command: str | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run a benchmark into ``out`` (default ``lio_benchmark_<name>``; kept between runs, so a rerun
    reuses its data, trained runs and tuning studies); returns ``benchmark.json``'s content."""
    from tqdm import tqdm

    log = log or (lambda msg: print(msg, file=sys.stderr))
    cfg, path = load_benchmark(name_or_file)
    out = Path(out) if out is not None else Path(f"lio_benchmark_{cfg.name}")
    data_root = None if data_root is None else Path(data_root)
    out.mkdir(parents=True, exist_ok=True)
    started, machine = datetime.datetime.now(datetime.timezone.utc), machine_info()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    log(f"{cfg.name}: data into {out / 'data'} ({prepare_data(cfg, out / 'data', data_root, path)})")
    _stage(timings, "data", t0)
    from lio.ablation import plan_ablation

    ab = _ablation(cfg, budget, out / "data", out / "runs" / budget, path)
    jobs = plan_ablation(ab, path)
    models: dict[str, Any] = {}
    bar = tqdm(jobs, desc=f"benchmark {cfg.name}", unit="model", disable=not progress)
    for job in bar:
        bar.set_postfix_str(job.model.name)
        models[job.model.name] = _run_model(cfg, job, out, budget, timings, progress, log)
    result = {
        "benchmark": cfg.name,
        "description": cfg.description,
        "file": _shown(path, configs_dir()),
        "command": command or _command(str(name_or_file), budget, data_root),
        "budget": budget,
        "date": started.strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine,
        "data": _data_info(cfg, out / "data", data_root),
        "methods": list(cfg.methods),
        "models": models,
        "wall_s": {**timings, "total": round(sum(timings.values()), 1)},
    }
    atomic_write_json(out / "benchmark.json", result)
    atomic_write_text(out / "benchmark.md", benchmark_table(result))
    if cfg.pretrained is not None and budget == "small":  # a full IONext (42 MB) is over MAX_MODEL_BYTES
        _write_pretrained_candidate(cfg, result, out, budget, log)
    return result


def _command(name: str, budget: str, data_root: Path | None) -> str:
    """The command that reproduces a benchmark's result on a fresh clone."""
    return f"lio benchmark {name} --budget {budget}" + ("" if data_root is None else f" --data-root {data_root}")


def _run_model(
    cfg: BenchmarkConfig, job: Any, out: Path, budget: str, timings: dict[str, float], progress: bool, log: Any
) -> dict[str, Any]:
    """Train (or reuse), tune on val and evaluate on test one model; its part of ``benchmark.json``."""
    from lio.ablation import TRAIN_SUMMARY, train_job
    from lio.evaluation import evaluate

    name = job.model.name
    t0 = time.perf_counter()
    reused = job.run_state == "done"
    log(f"{name}: {'reusing' if reused else 'training'} {job.train_cfg.model.name} in {job.run_dir}")
    spec = next(m for m in cfg.models if m.name == name)
    callbacks = None if spec.init_from is None else [_init_weights(_init_checkpoint(spec.init_from))]
    ckpt = train_job(job, job.run_dir, job.run_state, progress, callbacks=callbacks)
    _stage(timings, f"train {name}", t0)
    config = None if cfg.filter.config is None else _config_path(cfg.filter.config)
    tuned: dict[str, Any] | None = None
    if cfg.filter.tune_trials is not None:
        t0 = time.perf_counter()
        config, tuned = _tune_model(cfg, out, budget, name, ckpt, config, progress, log, spec.space)
        _stage(timings, f"tune {name}", t0)
    t0 = time.perf_counter()
    ev_dir = out / "evaluate" / budget / name
    if ev_dir.exists():
        shutil.rmtree(ev_dir)
    log(f"{name}: evaluating {', '.join(cfg.methods)} on test")
    evaluate(
        out / "data",
        ev_dir,
        split="test",
        methods=list(cfg.methods),
        checkpoint=ckpt,
        workers=cfg.workers,
        init=cfg.init,
        config=config,
        progress=progress,
    )
    _stage(timings, f"evaluate {name}", t0)
    summary = json.loads((ev_dir / "summary.json").read_text())
    train = json.loads((job.run_dir / TRAIN_SUMMARY).read_text())
    return {
        "model": job.train_cfg.model.name,
        "options": dict(job.train_cfg.model.options),
        "init_from": spec.init_from,
        "parameters": _parameters(ckpt),
        "checkpoint": _shown(ckpt, out),
        "filter_config": None if config is None else _shown(config, out),
        "epochs": train.get("epochs"),
        "train_wall_s": train.get("wall_s"),
        "train_reused": reused,
        "train_windows_per_s": _throughput(train, job.train_cfg.optim.batch_size),
        "global_step": train.get("global_step"),
        "val": train.get("metrics", {}),
        "tuning": tuned,
        "test_sequences": summary["sequences"],
        "test_length_m": summary["total_length_m"],
        "methods": _model_result(summary, cfg.methods),
    }


def _tune_model(
    cfg: BenchmarkConfig,
    out: Path,
    budget: str,
    name: str,
    ckpt: Path,
    config: Path | None,
    progress: bool,
    log: Any,
    model_space: Path | None = None,
) -> tuple[Path, dict[str, Any]]:
    """``lio tune`` on val for one model: one study of ``tune_methods``, or (``tune_each``) one per method in
    order, each from the config the one before tuned, over ``model_space`` or else ``filter.space``. Returns
    the tuned config and its record."""
    from lio.tuning import tune

    space = model_space if model_space is not None else cfg.filter.space

    trials = cfg.filter.tune_trials
    assert trials is not None
    methods = list(cfg.filter.tune_methods)
    studies = [[m] for m in methods] if cfg.filter.tune_each else [methods]
    per_method: dict[str, Any] = {}
    for group in studies:
        folder = out / "tune" / budget / name / ("_".join(group) if cfg.filter.tune_each else "")
        log(f"{name}: tuning {', '.join(group)} on val ({trials} trials)")
        rep = tune(
            out / "data",
            folder,
            methods=group,
            checkpoint=ckpt,
            split="val",
            trials=trials,
            config=config,
            space=None if space is None else _config_path(space),
            select=cfg.filter.select,
            workers=cfg.workers,
            init=cfg.init,
            progress=progress,
            log=log,
        )
        config = folder / "tuned.yaml"
        base = rep.summary["baseline"]
        per_method[", ".join(group)] = {
            "trials": rep.summary["complete_trials"],
            "val_objective": rep.selected["value"],
            "val_objective_base": None if base is None else base["value"],
            "params": rep.selected["params"],
            "selection": rep.summary["selection"]["why"],
        }
    assert config is not None
    for path in cfg.filter.switches:
        config, per_method[path] = _try_switch(
            cfg, out, out / "tune" / budget / name, ckpt, config, path, progress, log
        )
    if not cfg.filter.tune_each and not cfg.filter.switches:
        return config, next(iter(per_method.values()))
    return config, {"per_method": per_method}


def _try_switch(
    cfg: BenchmarkConfig, out: Path, folder: Path, ckpt: Path, config: Path, path: str, progress: bool, log: Any
) -> tuple[Path, dict[str, Any]]:
    """The boolean option ``path`` flipped in ``config``: both settings scored on val (each the baseline trial
    of a one-trial ``lio tune``), the flip kept when its objective is lower. Returns the config and its record."""
    from lio.pipeline import load_filter_settings
    from lio.tuning import set_path, settings_value, tune, write_config

    method = path.split(".")[0]
    current = settings_value(load_filter_settings(config, oracle=False), path)
    if not isinstance(current, bool):
        raise LioError(f"{path} is not a boolean option ({current!r})", field="filter.switches")
    folder.mkdir(parents=True, exist_ok=True)
    flipped = write_config(folder / f"{path}.yaml", set_path(load_yaml(config), path, not current))
    space = write_config(
        folder / f"{path}.space.yaml", {method: [{"path": path, "kind": "categorical", "choices": [False, True]}]}
    )
    values = {}
    for value, base in ((current, config), (not current, flipped)):
        log(f"{folder.name}: val score with {path} = {str(value).lower()}")
        rep = tune(
            out / "data",
            folder / f"{path}_{str(value).lower()}",
            methods=[method],
            checkpoint=ckpt,
            split="val",
            trials=1,
            config=base,
            space=space,
            workers=cfg.workers,
            init=cfg.init,
            progress=progress,
            log=log,
        )
        values[value] = rep.selected["value"]
    keep = values[not current] < values[current]
    return (flipped if keep else config), {
        "trials": 2,
        "val_objective": min(values.values()),
        "val_objective_base": values[current],
        "params": {path: (not current) if keep else current},
        "selection": f"{path} flipped: val {values[not current]:.4g} against {values[current]:.4g}",
    }


def _shown(p: Path, out: Path) -> str:
    """``p`` relative to the working folder ``out`` where it lies inside it (the published JSON names no
    machine's paths), else as it is."""
    p, out = Path(p).resolve(), Path(out).resolve()
    return str(p.relative_to(out)) if p.is_relative_to(out) else str(p)


def _init_checkpoint(init_from: str) -> Path:
    """A pretrained model's name -> its checkpoint; else a path (relative to the working folder)."""
    from lio.pipeline import is_model_name, resolve_checkpoint

    return resolve_checkpoint(init_from) if is_model_name(init_from) else Path(init_from)


def _init_weights(ckpt: Path) -> Any:
    """A Lightning callback that starts a new (not resumed) run from the weights of ``ckpt`` (same model)."""
    import lightning as L

    from network.export import load_checkpoint_model

    class InitWeights(L.Callback):
        def on_fit_start(self, trainer: Any, pl_module: Any) -> None:
            if trainer.ckpt_path is None:
                model, _ = load_checkpoint_model(ckpt)
                try:
                    pl_module.model.load_state_dict(model.state_dict())
                except RuntimeError:
                    raise LioError("weights do not fit the model trained here", path=ckpt, field="init_from") from None

    return InitWeights()


def _throughput(train: dict[str, Any], batch_size: int) -> float | None:
    """Training windows per second (steps x batch over the training's wall time; validation included)."""
    wall = train.get("wall_s")
    return round(train["global_step"] * batch_size / wall, 1) if wall else None


def _parameters(ckpt: Path) -> int:
    from network.export import load_checkpoint_model

    model, _ = load_checkpoint_model(ckpt)
    return int(sum(p.numel() for p in model.parameters()))


def _data_info(cfg: BenchmarkConfig, data_dir: Path, data_root: Path | None) -> dict[str, Any]:
    """The data's origin, licence, split lists and IMU rate."""
    from lio.data.sequence import read_header
    from lio.data.splits import read_splits

    splits = read_splits(data_dir)
    first = data_dir / f"{splits['test'][0]}.h5"
    src = cfg.data.simulate if cfg.data.simulate is not None else cfg.data.convert
    origin = {k: str(v) for k, v in vars(src).items()} if src is not None else {}
    method = json.loads((data_dir / "splits.json").read_text()).get("method", "")
    return {
        "kind": "simulate" if cfg.data.simulate is not None else "convert",
        **origin,
        "licence": cfg.data.licence,
        "split_method": method,
        "split": splits,
        "imu_rate_hz": read_header(first)["imu_rate_hz"],
    }


def benchmark_table(result: dict[str, Any]) -> str:
    """``<name>.md``: the command, the machine, per model and method the x100 errors and metres."""
    m = result["machine"]
    d = result["data"]
    src = (
        f"lio convert {d.get('format')} {d.get('source')}"
        if d["kind"] == "convert"
        else "lio simulate " + ", ".join(f"{k} {d.get(k)}" for k in ("sequences", "duration_s", "seed", "imu"))
    )
    lines = [
        f"# Benchmark {result['benchmark']} ({result['budget']} budget)",
        "",
        result["description"],
        "",
        f"- command: `{result['command']}`",
        f"- date: {result['date']}; git commit {m['git_commit']}",
        f"- machine: {m['cpu']}, {m['cpu_count']} CPUs, torch {m['torch']} with {m['torch_threads']} threads "
        "(training: the train config's trainer.threads)",
        f"- data: {src}; split: {d['split_method']} (val: {', '.join(d['split']['val'])}; test: "
        f"{', '.join(d['split']['test'])})",
        "- wall time [s]: " + ", ".join(_wall_entry(result, k, v) for k, v in result["wall_s"].items()),
        "",
        "| model | parameters | epochs | method | orientation | ATE x100 | RTE x100 | ALE x100 | ATE m | RTE m "
        "| ALE m |",
        "|---|---:|---:|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in result["models"].items():
        for meth, e in r["methods"].items():
            lines.append(
                f"| {name} | {r['parameters']:,} | {r['epochs']} | {meth} | {e['orientation']} | "
                f"{e['ate_x100']:.2f} | {e['rte_x100']:.2f} | {e['ale_x100']:.2f} | {e['ate_m']:.3f} | "
                f"{e['rte_m']:.3f} | {e['ale_m']:.3f} |"
            )
    lines += [
        "",
        "x100: length-normalised (m per 100 m of ground-truth path, sum of errors over sum of lengths); "
        "m: mean over the test sequences. Orientation: where the network's windows take their orientation "
        "(gt: ground truth, the IONext paper's protocol; filter: the estimator's own).",
    ]
    lines += ["", *speed_rows(result)]
    failed = [
        f"{n} {meth}: {', '.join(e['failed'])}"
        for n, r in result["models"].items()
        for meth, e in r["methods"].items()
        if e["failed"]
    ]
    if failed:
        lines += ["", "Failed runs, not in the averages: " + "; ".join(failed)]
    return "\n".join(lines) + "\n"


def _wall_entry(result: dict[str, Any], stage: str, wall_s: float) -> str:
    """``"train ionext 0.2 (reused run, trained in 133.3 s)"``: a stage of this run, and where it reused
    the working folder's trained run, that run's own training time."""
    model = result["models"].get(stage.removeprefix("train "), {}) if stage.startswith("train ") else {}
    if model.get("train_reused"):
        return f"{stage} {wall_s:g} (reused run, trained in {model.get('train_wall_s')} s)"
    return f"{stage} {wall_s:g}"


def speed_rows(result: dict[str, Any]) -> list[str]:
    """The speed table of one benchmark: training throughput and each method's real-time factor."""
    m = result["machine"]
    flops = m.get("matmul_gflops")
    note = m.get("matmul_note", "measured in the same run")
    lines = [
        f"Speed on {m['cpu']} ({m['cpu_count']} CPUs; 1024x1024 fp32 matmul "
        f"{'-' if flops is None else f'{flops:g}'} GFLOP/s at {m['torch_threads']} threads, {note}). "
        "Real-time factor: sequence time / wall time of one run (one evaluation worker each).",
        "",
        "| model | train windows/s | train wall s | "
        + " | ".join(f"{k} x real time" for k in result["methods"])
        + " |",
        "|---|---:|---:|" + "---:|" * len(result["methods"]),
    ]
    for name, r in result["models"].items():
        rtf = [r["methods"][k].get("real_time_factor") for k in result["methods"]]
        lines.append(
            f"| {name} | {r.get('train_windows_per_s') or '-'} | {r.get('train_wall_s') or '-'} | "
            + " | ".join("-" if v is None else f"{v:.1f}" for v in rtf)
            + " |"
        )
    return lines


def slim_checkpoint(src: str | Path, dst: str | Path) -> Path:
    """A training checkpoint without its optimizer and loop state (weights, config without the data
    folder, data rate and window, epoch, step), in fp16 where fp32 would exceed :data:`MAX_MODEL_BYTES`; loads with
    ``weights_only=True`` as any lio checkpoint does."""
    import torch

    state = torch.load(src, map_location="cpu", weights_only=True)
    keep = ("state_dict", "hyper_parameters", "lio_data", "epoch", "global_step", "pytorch-lightning_version")
    slim = {k: state[k] for k in keep if k in state}
    config = slim.get("hyper_parameters", {}).get("config", {})
    if isinstance(config.get("data"), dict):
        config["data"] = {**config["data"], "dir": None}  # the training machine's folder: the card names the data
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    torch.save(slim, dst)
    if dst.stat().st_size > MAX_MODEL_BYTES:
        slim["state_dict"] = {k: v.half() if v.is_floating_point() else v for k, v in slim["state_dict"].items()}
        torch.save(slim, dst)
    if dst.stat().st_size > MAX_MODEL_BYTES:
        raise LioError(
            f"{dst.stat().st_size / 1e6:.1f} MB even in fp16 (at most {MAX_MODEL_BYTES / 1e6:g} MB)", path=src
        )
    return dst


def model_card(name: str, facts: dict[str, Any]) -> str:
    """``MODEL_CARD.md`` of a pretrained model from ``facts``: title, data, licence, split, budget,
    validation and test scores, IMU rate, window, orientation source, filter configuration."""
    split = facts["split"]
    lines = [
        f"# {name}: {facts['title']}",
        "",
        f"- network: `{facts['model']}` {facts.get('options') or ''}, {facts['parameters']:,} parameters",
        f"- data: {facts['data']}",
        f"- licence of the data: {facts['licence']}",
        f"- split ({facts['split_method']}): train {len(split['train'])}, val {len(split['val'])}: "
        f"{', '.join(split['val'])}; test {len(split['test'])}: {', '.join(split['test'])}",
        f"- budget: {facts['budget']}",
        f"- validation (val split, last epoch of training; best.ckpt is the lowest val_nll_cal): {facts['val']}",
        f"- IMU rate {facts['imu_rate_hz']:g} Hz, window {facts['window_samples']} samples "
        f"({facts['window_samples'] / facts['imu_rate_hz']:g} s)",
        f"- orientation source of the training windows: {facts['orientation_source']}",
        f"- filter.yaml: {facts['filter']}",
    ]
    if facts.get("test"):
        lines += ["", "Test split (length-normalised x100; metres: mean over sequences):", "", *facts["test"]]
    lines += [
        "",
        f"Use: `lio filter SEQ.h5 --checkpoint {name}` (also evaluate, tune, calibrate, export, and ablate's "
        "checkpoint:); filter.yaml is then the default --config.",
    ]
    return "\n".join(lines) + "\n"


def write_pretrained(
    name: str, checkpoint: Path, filter_config: Path | None, card: str, models_dir: Path | None = None
) -> Path:
    """``models_dir/<name>/``: the slim ``model.ckpt``, ``filter.yaml`` (copied, or the defaults), ``MODEL_CARD.md``."""
    from lio.pipeline import MODELS_DIR, PRETRAINED_CHECKPOINT, PRETRAINED_FILTER

    folder = (models_dir or MODELS_DIR) / name
    slim_checkpoint(checkpoint, folder / PRETRAINED_CHECKPOINT)
    body = (
        "{}\n"
        if filter_config is None
        else "".join(ln for ln in filter_config.read_text().splitlines(keepends=True) if not ln.startswith("#"))
    )
    header = f"# The filter configuration tuned for the pretrained model {name} (lio filter / evaluate --config;\n"
    header += f"# the default when --checkpoint {name} is given without --config). How it was made: its MODEL_CARD.md\n"
    atomic_write_text(folder / PRETRAINED_FILTER, header + body)
    atomic_write_text(folder / "MODEL_CARD.md", card)
    return folder


def _write_pretrained_candidate(cfg: BenchmarkConfig, result: dict[str, Any], out: Path, budget: str, log: Any) -> None:
    """``OUT/pretrained/<name>/``: the benchmark's model as it would ship (``tools/publish_benchmark.py``)."""
    r = result["models"][cfg.pretrained]
    ckpt = out / r["checkpoint"]
    facts = _card_facts(cfg, result, r, budget, ckpt)
    filter_config = None if r["filter_config"] is None else out / r["filter_config"]
    folder = write_pretrained(cfg.name, ckpt, filter_config, model_card(cfg.name, facts), out / "pretrained")
    log(f"wrote {folder}/")


def publish(out: Path, results_dir: Path, pretrained_dir: Path) -> list[Path]:
    """Copy the finished benchmark in ``out`` into ``results_dir`` (``<name>[-<budget>].json`` / ``.md`` and
    the index ``README.md``) and its model (``out/pretrained/<name>/``, small budget) into ``pretrained_dir``.
    Returns what was written."""
    res_file = out / "benchmark.json"
    if not res_file.is_file():
        raise LioError("no benchmark.json: not a finished lio benchmark folder", path=out)
    result = json.loads(res_file.read_text())
    name, budget = result["benchmark"], result["budget"]
    stem = name if budget == "small" else f"{name}-{budget}"
    results_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(results_dir / f"{stem}.json", result)
    atomic_write_text(results_dir / f"{stem}.md", benchmark_table(result))
    atomic_write_text(results_dir / "README.md", results_index(results_dir))
    written = [results_dir / f"{stem}.json", results_dir / f"{stem}.md", results_dir / "README.md"]
    candidate = out / "pretrained" / name
    if budget == "small" and candidate.is_dir():
        target = pretrained_dir / name
        target.mkdir(parents=True, exist_ok=True)
        for f in sorted(candidate.iterdir()):
            shutil.copyfile(f, target / f.name)
        written.append(target)
    return written


def _card_facts(
    cfg: BenchmarkConfig, result: dict[str, Any], r: dict[str, Any], budget: str, ckpt: Path
) -> dict[str, Any]:
    from lio.pipeline import load_velocity_net

    net = load_velocity_net(ckpt)
    d = result["data"]
    src = f"lio simulate ({d.get('sequences')} x {d.get('duration_s')} s, seed {d.get('seed')}, imu {d.get('imu')})"
    if d["kind"] == "convert":
        src = f"lio convert {d['format']} {d['source']}"
    tuning = r["tuning"]
    filt = "the benchmark's fixed filter configuration"
    if tuning is not None:
        studies = tuning.get("per_method") or {", ".join(cfg.filter.tune_methods): tuning}
        filt = "lio tune on val" + (", one study per method in order" if "per_method" in tuning else "") + ": "
        filt += "; ".join(
            f"{t['trials']} trials of {m}, val ATE {t['val_objective']:.4g} (base config {t['val_objective_base']})"
            for m, t in studies.items()
        )
    b = cfg.budgets[budget]
    return {
        "title": f"{r['model']} {'trained' if not r.get('init_from') else 'fine-tuned from ' + r['init_from']} on "
        f"{cfg.description or cfg.name} (benchmark {cfg.name}, {budget} budget)",
        "model": r["model"],
        "options": r["options"],
        "parameters": r["parameters"],
        "data": src,
        "licence": cfg.data.licence or "see the data set",
        "split": d["split"],
        "split_method": d["split_method"],
        "budget": f"{budget}: {b.train}, {r['epochs']} epochs ({r['global_step']} steps)"
        + (f" starting from the weights of {r['init_from']}" if r.get("init_from") else "")
        + ", "
        f"{r['train_wall_s']} s of training on {result['machine']['cpu']} ({result['machine']['cpu_count']} CPUs); "
        f"`{result['command']}`",
        "val": ", ".join(f"{k} {v:.4g}" for k, v in r["val"].items() if k.startswith("val_")),
        "imu_rate_hz": net.imu_rate_hz,
        "window_samples": net.window_samples,
        "orientation_source": net.meta.get("orientation_source", "gt"),
        "filter": filt,
        "test": [
            f"- {m}: ATE {e['ate_x100']:.2f}, RTE {e['rte_x100']:.2f}, ALE {e['ale_x100']:.2f} "
            f"({e['ate_m']:.3f} / {e['rte_m']:.3f} / {e['ale_m']:.3f} m; orientation {e['orientation']})"
            for m, e in r["methods"].items()
        ],
    }


def _benchmark_results(results_dir: Path) -> list[tuple[Path, dict[str, Any]]]:
    """The benchmark results among ``results_dir``'s JSON files (others there, e.g. the model speed
    table of ``tools/bench_models.py``, have no ``budget`` and ``command``)."""
    out = []
    for f in sorted(results_dir.glob("*.json")):
        res = json.loads(f.read_text())
        if isinstance(res, dict) and {"budget", "command", "models"} <= res.keys():
            out.append((f, res))
    return out


def results_index(results_dir: Path) -> str:
    """``docs/results/README.md``: every published benchmark in one table, each with its command."""
    lines = [
        "# Benchmark results",
        "",
        "Written by `python tools/publish_benchmark.py OUT` after `lio benchmark NAME --out OUT` (the shipped "
        "benchmark configurations: `lio configs benchmarks`); each row's command "
        "reproduces it. x100: length-normalised errors (m per 100 m of ground-truth path); m: mean over "
        "the test sequences.",
        "",
        "| benchmark | budget | model | method | orientation | ATE x100 | RTE x100 | ALE x100 | ATE m | RTE m "
        "| ALE m | command |",
        "|---|---|---|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    published = _benchmark_results(results_dir)
    for f, res in published:
        for name, r in res["models"].items():
            for meth, e in r["methods"].items():
                lines.append(
                    f"| [{f.stem}]({f.stem}.md) | {res['budget']} | {name} | {meth} | {e['orientation']} | "
                    f"{e['ate_x100']:.2f} | {e['rte_x100']:.2f} | {e['ale_x100']:.2f} | {e['ate_m']:.3f} | "
                    f"{e['rte_m']:.3f} | {e['ale_m']:.3f} | `{res['command']}` |"
                )
    lines += [
        "",
        "## Speed",
        "",
        "Per benchmark: training throughput and each estimator's real-time factor, beside the machine's "
        "large-matmul GFLOP/s. Inference latency (batch 1 and 512) and training "
        "throughput of every registered model, IONext included: [docs/models.md](../models.md) "
        "(`python tools/bench_models.py`).",
        "",
    ]
    for f, res in published:
        lines += [f"### {f.stem} (`{res['command']}`)", "", *speed_rows(res), ""]
    return "\n".join(lines).rstrip() + "\n"
