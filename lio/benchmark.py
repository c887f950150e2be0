"""``lio benchmark``: one named benchmark end to end, from raw data to a published table and model.

The benchmark file's schema: :mod:`lio.benchmark_config`; its pages and model: :mod:`lio.benchmark_report`.

Stages (each timed): data (``lio convert`` / ``lio simulate`` into ``OUT/data``, skipped when present),
train (every model on the train/val split, through :mod:`lio.ablation`'s run reuse in ``OUT/runs``),
tune (``lio tune`` on val per model), evaluate (``lio evaluate`` on test per model). ``OUT/benchmark.json``
and ``.md`` hold the result and, at the small budget, ``OUT/pretrained/<name>/`` the model as it would ship
(``model.ckpt``, ``filter.yaml``, ``MODEL_CARD.md``). The library writes only into ``OUT``;
:func:`lio.benchmark_report.publish` copies a finished benchmark to a results folder and a pretrained folder
(``tools/publish_benchmark.py`` gives it the repository's ``docs/results`` and ``lio/pretrained``).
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
from pathlib import Path
from typing import Any

from lio.benchmark_config import BenchmarkConfig, data_source, load_benchmark
from lio.benchmark_report import benchmark_table, write_pretrained_candidate
from lio.config import load_yaml, to_dict
from lio.errors import LioError
from lio.outputs import atomic_write_json, atomic_write_text
from lio.resources import config_file, configs_dir

#: Where the git commit of a run is read (a checkout of lio; an installed wheel has none: "unknown").
SOURCE_ROOT = Path(__file__).resolve().parents[1]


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
            train=config_file(b.train),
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
    """Mean ATE / RTE / ALE (and the 5 s RTE, where every sequence has it) in metres over the sequences where
    ``method`` ran to a usable end."""
    import numpy as np

    from lio.status import RunStatus

    per = [s["methods"][method] for s in summary["per_sequence"]]
    rows = [r for r in per if RunStatus.from_text(str(r["status"])).usable]
    keys = ("ate_m", "rte_m", "ale_m") + (("rte_5s_m",) if all("rte_5s_m" in r for r in per) else ())
    return {k: float(np.mean([r[k] for r in rows])) if rows else float("nan") for k in keys}


def _real_time_factor(summary: dict[str, Any], method: str) -> float | None:
    """Sequence time over wall time of ``method`` (its own run in an evaluation worker) over the split; ``None``
    where its wall time rounds to 0 (``motionless``: no computation to speak of)."""
    wall = sum(float(s["methods"][method]["wall_s"]) for s in summary["per_sequence"])
    return sum(float(s["duration_s"]) for s in summary["per_sequence"]) / wall if wall > 0 else None


def _model_result(summary: dict[str, Any], methods: tuple[str, ...]) -> dict[str, Any]:
    """Per method: x100 normalised errors (``rte_5s_x100`` where the summary has ``rte_5s_norm``), mean metres,
    orientation source, real-time factor and failed runs."""
    out = {}
    short, ci = summary.get("rte_5s_norm", {}), summary.get("ate_norm_ci95", {})
    for m in methods:
        e = summary["methods"][m]
        out[m] = {
            "real_time_factor": _real_time_factor(summary, m),
            "ate_x100": 100 * e["ate_norm"],
            **({"ate_x100_ci95": [100 * x for x in ci[m]]} if m in ci else {}),
            "rte_x100": 100 * e["rte_norm"],
            **({"rte_5s_x100": 100 * short[m]} if m in short else {}),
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
        "published": None if cfg.published is None else to_dict(cfg.published),
        "wall_s": {**timings, "total": round(sum(timings.values()), 1)},
    }
    atomic_write_json(out / "benchmark.json", result)
    atomic_write_text(out / "benchmark.md", benchmark_table(result))
    if cfg.pretrained is not None and budget == "small":  # a full IONext (42 MB) is over MAX_MODEL_BYTES
        write_pretrained_candidate(cfg, result, out, budget, log)
    return result


def _command(name: str, budget: str, data_root: Path | None) -> str:
    """The command that reproduces a benchmark's result on a fresh clone."""
    return f"lio benchmark {name} --budget {budget}" + ("" if data_root is None else f" --data-root {data_root}")


def _run_model(
    cfg: BenchmarkConfig, job: Any, out: Path, budget: str, timings: dict[str, float], progress: bool, log: Any
) -> dict[str, Any]:
    """Train (or reuse), tune on val and evaluate on test one model; its part of ``benchmark.json``."""
    from lio.ablation import train_job
    from lio.evaluation import evaluate
    from lio.run_folders import TRAIN_SUMMARY

    name = job.model.name
    t0 = time.perf_counter()
    reused = job.run_state == "done"
    log(f"{name}: {'reusing' if reused else 'training'} {job.train_cfg.model.name} in {job.run_dir}")
    spec = next(m for m in cfg.models if m.name == name)
    callbacks = None if spec.init_from is None else [_init_weights(_init_checkpoint(spec.init_from))]
    ckpt = train_job(job, job.run_dir, job.run_state, progress, callbacks=callbacks)
    _stage(timings, f"train {name}", t0)
    config = None if cfg.filter.config is None else config_file(cfg.filter.config)
    tuned: dict[str, Any] | None = None
    folds = None
    if name in _fold_models(cfg):
        t0 = time.perf_counter()
        folds, config = _crossval(cfg, job, out, budget, name, config, progress, log)
        _stage(timings, f"crossval {name}", t0)
    if cfg.filter.tune_trials is not None:
        t0 = time.perf_counter()
        config, tuned = _tune_model(cfg, out, budget, name, ckpt, config, progress, log, spec.space, folds)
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
        "selection": None if folds is None else _fold_record(folds, out),
        "test_sequences": summary["sequences"],
        "test_length_m": summary["total_length_m"],
        "methods": _model_result(summary, cfg.methods),
        "ate_m_per_sequence": {
            s["sequence"]: {m: s["methods"][m]["ate_m"] for m in cfg.methods} for s in summary["per_sequence"]
        },
    }


def _fold_models(cfg: BenchmarkConfig) -> tuple[str, ...]:
    """The models whose filter is selected on cross-validation folds (``filter.folds``)."""
    if cfg.filter.folds is None:
        return ()
    return cfg.filter.folds_models or (() if cfg.pretrained is None else (cfg.pretrained,))


def _crossval(
    cfg: BenchmarkConfig, job: Any, out: Path, budget: str, name: str, config: Path | None, progress: bool, log: Any
) -> tuple[Path, Path]:
    """The model's fold networks (:func:`lio.crossval.train_folds`, its training config on each fold) and the
    base config of its tuning: ``config`` with the network's calibration fitted out-of-fold
    (:func:`lio.evaluation.calibrate`: ``network_calibration`` and the EKF's and the smoother's Gauss-Markov
    error) merged in."""
    from lio.crossval import train_folds
    from lio.evaluation import calibrate
    from lio.tuning import write_config

    assert cfg.filter.folds is not None  # _fold_models
    root = out / "crossval" / budget / name
    log(f"{name}: {cfg.filter.folds} cross-validation folds in {root}")
    train_folds(out / "data", job.train_cfg, root, k=cfg.filter.folds, progress=progress, log=log)
    fit = calibrate(out / "data", None, folds=root, out=root / "calibration.yaml", progress=progress)
    doc = load_yaml(config) if config is not None else {}
    sections = fit.config_sections()
    doc["network_calibration"] = sections["network_calibration"]
    for estimator in ("ekf", "smoother"):
        doc[estimator] = {**doc.get(estimator, {}), **sections.get(estimator, {})}
    return root, write_config(root / "base.yaml", doc, "# the filter config calibrated out-of-fold (lio benchmark)\n")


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
    folds: Path | None = None,
) -> tuple[Path, dict[str, Any]]:
    """``lio tune`` on val (or, with ``folds``, out-of-fold) for one model: one study of ``tune_methods``, or
    (``tune_each``) one per method in order, each from the config the one before tuned, over ``model_space``
    or else ``filter.space``. Returns the tuned config and its record."""
    from lio.pipeline import SourceSpec
    from lio.tuning import TuneRequest, run_study

    space = model_space if model_space is not None else cfg.filter.space

    trials = cfg.filter.tune_trials
    assert trials is not None
    methods = list(cfg.filter.tune_methods)
    studies = [[m] for m in methods] if cfg.filter.tune_each else [methods]
    per_method: dict[str, Any] = {}
    for group in studies:
        folder = out / "tune" / budget / name / ("_".join(group) if cfg.filter.tune_each else "")
        log(f"{name}: tuning {', '.join(group)} {'on val' if folds is None else 'out-of-fold'} ({trials} trials)")
        request = TuneRequest(
            out / "data",
            tuple(group),
            SourceSpec(_fold_source(ckpt, folds)),
            split="val",
            trials=trials,
            config=config,
            space=None if space is None else config_file(space),
            select=cfg.filter.select,
            workers=cfg.workers,
            init=cfg.init,
            folds=folds,
        )
        rep = run_study(request, folder, progress=progress, log=log)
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
            cfg, out, out / "tune" / budget / name, ckpt, config, path, progress, log, folds
        )
    if not cfg.filter.tune_each and not cfg.filter.switches:
        return config, next(iter(per_method.values()))
    return config, {"per_method": per_method}


def _fold_record(folds: Path, out: Path) -> dict[str, Any]:
    """``benchmark.json``'s record of a model's cross-validation: folds, sequences, the folds' training."""
    from lio.crossval import load_crossval

    cv = load_crossval(folds)
    return {
        "folds": cv.k,
        "sequences": sum(len(f.held_out) for f in cv.folds),
        "crossval": _shown(folds, out),
        "fold_epochs": [f.epochs for f in cv.folds],
        "fold_train_wall_s": [f.train_wall_s for f in cv.folds],
    }


def _fold_source(ckpt: Path, folds: Path | None) -> Path:
    """The checkpoint a study checks its source with: the model's, or its first fold's (each sequence is then
    scored with its own fold's network)."""
    if folds is None:
        return ckpt
    from lio.crossval import first_checkpoint

    return first_checkpoint(folds)


def _try_switch(
    cfg: BenchmarkConfig,
    out: Path,
    folder: Path,
    ckpt: Path,
    config: Path,
    path: str,
    progress: bool,
    log: Any,
    folds: Path | None = None,
) -> tuple[Path, dict[str, Any]]:
    """The boolean option ``path`` flipped in ``config``: both settings scored on val or out-of-fold (each the
    baseline trial of a one-trial ``lio tune``), the flip kept when its objective is lower. Returns the config
    and its record."""
    from lio.pipeline import SourceSpec
    from lio.settings import load_filter_settings
    from lio.tuning import TuneRequest, run_study, set_path, settings_value, write_config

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
        request = TuneRequest(
            out / "data",
            (method,),
            SourceSpec(_fold_source(ckpt, folds)),
            split="val",
            trials=1,
            config=base,
            space=space,
            workers=cfg.workers,
            init=cfg.init,
            folds=folds,
        )
        rep = run_study(request, folder / f"{path}_{str(value).lower()}", progress=progress, log=log)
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
    from lio.zoo import is_model_name, resolve_checkpoint

    return resolve_checkpoint(init_from) if is_model_name(init_from) else Path(init_from)


def _init_weights(ckpt: Path) -> Any:
    """A Lightning callback that starts a new (not resumed) run from the weights of ``ckpt`` (same model)."""
    import lightning as L

    from network.model_files import load_checkpoint_model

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
    from network.model_files import load_checkpoint_model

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
