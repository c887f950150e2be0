"""``lio ablate``: the comparisons an experiment file names, in one table and radar plots.

Every (model, data set) pair gets a checkpoint, given or trained (in this process, one device) on
that data set's train/val splits, and is evaluated on the data set's ``split`` with every method by
:func:`lio.evaluation.evaluate` (scores are that command's: ``m_bar = sum_i m_i / sum_j L_j``).

The experiment file (all keys optional but ``datasets`` and ``models``; relative paths resolve
against the file's folder; an unknown key is an error naming the key and the file)::

    datasets:                    # canonical data folders with splits.json
      - {name: sim, dir: data/sim, split: test}
    methods: [network, ekf, smoother]     # any of lio.pipeline.METHODS
    models:
      - name: ionext             # a given checkpoint: one path, or {data-set name: path}; a pretrained
                                 #   model's name (lio models --pretrained) works as a path
        checkpoint: runs/ionext/checkpoints/best.ckpt
      - name: ionext_no_agu      # trained on each data set where no checkpoint is given
        train: ionext.yaml       #   a `lio train` config; data.dir becomes the data set
        model: ionext_no_agu     #   registry name [default: the train config's model.name]
        options: {}              #   merged over the train config's model.options the model defines
        max_epochs: 20           #   [default: the train config's optim.max_epochs]
    workers: 2                   # evaluation worker processes
    init: gt                     # filter start: gt, static or device
    filter_config: null          # YAML with ekf: / smoother: sections (as lio filter --config)
    runs_dir: null               # keep trained runs here; a run whose config.yaml matches is reused
                                 #   (finished) or resumed (killed); null: inside the output folder,
                                 #   so lost when the ablation fails

Outputs in the new folder ``--out``: ``ablation.json`` (per data set: ``sequences``,
``total_length_m`` and, per model and method, ``ate_norm``, ``rte_norm``, ``ale_norm`` as plain
ratios), ``ablation.md`` (rows model x method, columns ATE/RTE/ALE x100 per data set, best in
bold), ``radar_<dataset>.png`` (axes ATE, RTE, ALE; one polygon per model x method), with three or
more data sets also ``radar_ate.png``, ``radar_rte.png``, ``radar_ale.png`` (axes = data sets, the
IONext paper's Fig. 6), ``evaluate/<dataset>/<model>/`` (each ``lio evaluate`` output) and, without
``runs_dir``, ``runs/<model>__<dataset>/`` (the trained runs). Radar axes are each scaled by their
largest value (labelled), so a smaller polygon is better on every axis.
"""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, NoReturn

import numpy as np

from lio.config import PositiveInt, from_dict, lio_config, load_yaml
from lio.errors import LioError
from lio.outputs import atomic_output_dir, atomic_write_json, atomic_write_text, check_new_output_dir
from lio.plots import radar_chart
from lio.resources import config_file
from lio.results import NormalisedErrors
from lio.run_folders import TRAIN_SUMMARY, find_run_dir

METRICS = ("ate_norm", "rte_norm", "ale_norm")
_LABEL = {"ate_norm": "ATE", "rte_norm": "RTE", "ale_norm": "ALE"}
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


@lio_config
class DatasetSpec:
    """One canonical data folder and the split that is evaluated."""

    name: str
    dir: Path
    split: str = "test"


@lio_config
class ModelSpec:
    """A model variant: given checkpoint(s), a training recipe for the data sets without one, or both."""

    name: str
    checkpoint: Any = None  # one path for every data set, or {data-set name: path}
    train: Path | None = None  # lio train YAML
    model: str | None = None  # registry name; default: the train YAML's model.name
    options: dict[str, Any] = field(default_factory=dict)  # merged over the train YAML's model.options it defines
    max_epochs: PositiveInt | None = None


@lio_config
class AblationConfig:
    """An experiment: data sets x model variants x estimators."""

    datasets: tuple[DatasetSpec, ...] = ()
    models: tuple[ModelSpec, ...] = ()
    methods: tuple[str, ...] = ("network", "ekf", "smoother")
    workers: PositiveInt = 2
    init: Literal["gt", "static", "device"] = "gt"
    filter_config: Path | None = None
    runs_dir: Path | None = None


@dataclass
class _Job:
    """One (model, data set) pair: where its checkpoint comes from."""

    model: ModelSpec
    dataset: DatasetSpec
    checkpoint: Path | None = None  # given
    train_cfg: Any = None  # network.train.TrainConfig when it is trained
    run_dir: Path | None = None  # persistent run folder (runs_dir) or None: inside the output
    run_state: str = "new"  # "new", "resume" or "done" (only a run_dir can hold an earlier run)


def load_ablation_config(path: str | Path) -> AblationConfig:
    """Read and type-check an experiment YAML (a file or a shipped name); relative paths resolve against its
    folder, a ``train:`` that is no file there may name a shipped training configuration (``ionext``)."""
    path = config_file(path)
    cfg = from_dict(AblationConfig, load_yaml(path), path=path)
    base = path.resolve().parent

    def res(p: str | Path) -> Path:
        return Path(os.path.normpath(base / Path(p).expanduser()))

    def res_optional(p: str | Path | None) -> Path | None:
        return None if p is None else res(p)

    def res_train(p: str | Path | None) -> Path | None:
        if p is None:
            return None
        shipped = config_file(p)
        return shipped if not res(p).is_file() and shipped.is_file() else res(p)

    def res_checkpoint(p: str, where: str) -> Path:
        """A path against the file's folder, or a pretrained model's name (lio models --pretrained)."""
        from lio.zoo import is_model_name, resolve_checkpoint

        if not is_model_name(p) or res(p).is_file():
            return res(p)
        try:
            return resolve_checkpoint(p)
        except LioError as exc:
            raise LioError(_message(exc), path=path, field=where) from None

    models = []
    for i, m in enumerate(cfg.models):
        ckpt, where = m.checkpoint, f"models[{i}].checkpoint"
        if isinstance(ckpt, dict):
            for k, v in ckpt.items():
                if not isinstance(v, str):
                    raise LioError(f"expected a path, got {v!r}", path=path, field=f"{where}.{k}")
            ckpt = {str(k): res_checkpoint(v, f"{where}.{k}") for k, v in ckpt.items()}
        elif isinstance(ckpt, str):
            ckpt = res_checkpoint(ckpt, where)
        elif ckpt is not None:
            raise LioError(f"expected a path or a mapping data-set name -> path, got {ckpt!r}", path=path, field=where)
        models.append(replace(m, checkpoint=ckpt, train=res_train(m.train)))
    return replace(
        cfg,
        datasets=tuple(replace(d, dir=res(d.dir)) for d in cfg.datasets),
        models=tuple(models),
        filter_config=res_optional(cfg.filter_config),
        runs_dir=res_optional(cfg.runs_dir),
    )


def _message(exc: LioError) -> str:
    """The message of a registry error without its ``field:`` prefix (re-raised under the experiment's key)."""
    text = str(exc)
    return text.removeprefix(f"{exc.field}: ") if exc.path is None and exc.field else text


def _carried_options(train_model: str, options: dict[str, Any], model: str) -> dict[str, Any]:
    """The train YAML's ``model.options`` (written for ``train_model``) that ``model`` also defines:
    a swapped-in model keeps the widths it shares with the recipe's model and drops the rest."""
    if model == train_model:
        return dict(options)
    from network.registry import get_config

    defined = {f.name for f in dataclasses.fields(get_config(model))}
    return {k: v for k, v in options.items() if k in defined}


def _train_config(spec: ModelSpec, ds: DatasetSpec, where: str, path: Path) -> Any:
    """``network.train.TrainConfig`` of ``spec``'s train YAML on data set ``ds``, overrides applied."""
    from network.registry import get_config
    from network.train import ModelConfig, load_train_config

    assert spec.train is not None  # called only for a model with a train config
    cfg = load_train_config(spec.train, data=ds.dir.resolve())
    name = spec.model or cfg.model.name
    model = ModelConfig(
        name=name, options={**_carried_options(cfg.model.name, cfg.model.options, name), **spec.options}
    )
    try:
        get_config(model.name, **model.options)
    except LioError as exc:
        raise LioError(_message(exc), path=path, field=where) from None
    optim = cfg.optim if spec.max_epochs is None else replace(cfg.optim, max_epochs=spec.max_epochs)
    t = cfg.trainer
    if t.devices == "auto":
        t = replace(t, devices=1)
    if str(t.devices) != "1" or t.num_nodes != 1:
        raise LioError(
            "ablate trains in one process: set trainer.devices: 1 and num_nodes: 1 (train multi-device "
            "runs with lio train and give the checkpoint)",
            path=spec.train,
            field="trainer",
        )
    return replace(cfg, model=model, optim=optim, trainer=t)


def _fail(path: Path, msg: str, where: str) -> NoReturn:
    raise LioError(msg, path=path, field=where)


def _check_lists(cfg: AblationConfig, path: Path) -> None:
    """The experiment names data sets, models and methods once each, with usable names."""
    from lio.pipeline import check_run_args

    if not cfg.datasets:
        _fail(path, "name at least one data set", "datasets")
    if not cfg.models:
        _fail(path, "name at least one model", "models")
    try:
        check_run_args(list(cfg.methods), oracle=False, init=cfg.init)
    except LioError as exc:
        _fail(path, _message(exc), "methods")
    if len(set(cfg.methods)) != len(cfg.methods):
        _fail(path, "a method is listed twice", "methods")
    if cfg.workers < 1:
        _fail(path, f"must be >= 1, got {cfg.workers}", "workers")
    for kind, names in (("datasets", [d.name for d in cfg.datasets]), ("models", [m.name for m in cfg.models])):
        seen: set[str] = set()
        for i, name in enumerate(names):
            if not _NAME.fullmatch(name):
                _fail(path, f"{name!r} is not a usable name (letters, digits, _ . -)", f"{kind}[{i}].name")
            if name in seen:
                _fail(path, f"duplicate name {name!r}", f"{kind}[{i}].name")
            seen.add(name)


def _dataset_rates(cfg: AblationConfig, given: list[dict[str, Path]], path: Path) -> dict[str, set[float]]:
    """Data-set name -> the IMU rates [Hz] of its evaluated split; checks the splits used exist and
    the evaluated files have ground truth."""
    from lio.data.sequence import read_header
    from lio.data.splits import split_files

    rates: dict[str, set[float]] = {d.name: set() for d in cfg.datasets}
    for i, d in enumerate(cfg.datasets):
        if not d.dir.is_dir():
            _fail(path, f"data folder {d.dir} does not exist", f"datasets[{i}].dir")
        trained_here = any(m.train is not None and d.name not in g for m, g in zip(cfg.models, given, strict=True))
        for s in dict.fromkeys([d.split, *(("train", "val") if trained_here else ())]):
            try:
                files = split_files(d.dir, s)
            except LioError as exc:
                _fail(path, str(exc), f"datasets[{i}]")
            if s == d.split:
                for f in files:
                    head = read_header(f)
                    if not head["has_gt"]:
                        _fail(path, f"{f.name} has no ground truth to evaluate against", f"datasets[{i}]")
                    rates[d.name].add(head["imu_rate_hz"])
    return rates


def _check_model_spec(m: ModelSpec, ckpts: dict[str, Path], ds_names: list[str], where: str, path: Path) -> None:
    """One model entry's own fields: registry name, epochs, training config, checkpoint keys."""
    from network.registry import get_config

    if m.model is not None:
        try:
            get_config(m.model)
        except LioError as exc:
            _fail(path, _message(exc), f"{where}.model")
    if m.max_epochs is not None and m.max_epochs < 1:
        _fail(path, f"must be >= 1, got {m.max_epochs}", f"{where}.max_epochs")
    if m.train is not None and not m.train.is_file():
        _fail(path, f"no such training config: {m.train}", f"{where}.train")
    if m.train is None and (m.options or m.max_epochs is not None):
        _fail(path, "options and max_epochs need train: (a training config)", where)
    for k in ckpts:
        if k not in ds_names:
            _fail(path, f"no data set named {k!r}; data sets: {', '.join(ds_names)}", f"{where}.checkpoint")


def _checkpoint_job(
    m: ModelSpec, d: DatasetSpec, ckpt: Path, nets: dict[Path, Any], rates: set[float], where: str, path: Path
) -> _Job:
    """The job evaluating a given checkpoint (loaded once into ``nets``): its model and IMU rate must
    match the entry and the data set's ``rates`` [Hz]."""
    from lio.inference import load_velocity_net

    if ckpt not in nets:
        if not ckpt.is_file():
            _fail(path, f"no such checkpoint: {ckpt}", f"{where}.checkpoint")
        nets[ckpt] = load_velocity_net(ckpt)
    held = str(nets[ckpt].meta.get("model", {}).get("name"))
    if m.model is not None and held != m.model:
        _fail(path, f"checkpoint {ckpt} holds model {held!r}, not {m.model!r}", f"{where}.model")
    bad = [r for r in rates if abs(r - nets[ckpt].imu_rate_hz) > 1e-6]
    if bad:
        _fail(
            path,
            f"data set {d.name!r} has IMU rate {bad[0]:g} Hz, checkpoint {ckpt} was trained at "
            f"{nets[ckpt].imu_rate_hz:g} Hz",
            f"{where}.checkpoint",
        )
    return _Job(m, d, checkpoint=ckpt)


def plan_ablation(cfg: AblationConfig, path: Path) -> list[_Job]:
    """Validate the experiment (files, names, methods, models) and list its jobs; no heavy work."""
    from lio.settings import load_filter_settings

    _check_lists(cfg, path)
    ds_names = [d.name for d in cfg.datasets]
    given = [_given_checkpoints(m, ds_names) for m in cfg.models]
    rates = _dataset_rates(cfg, given, path)
    if cfg.filter_config is not None:
        if not cfg.filter_config.is_file():
            _fail(path, f"no such filter config: {cfg.filter_config}", "filter_config")
        load_filter_settings(cfg.filter_config, oracle=False)

    nets: dict[Path, Any] = {}
    jobs = []
    for i, (m, ckpts) in enumerate(zip(cfg.models, given, strict=True)):
        where = f"models[{i}]"
        _check_model_spec(m, ckpts, ds_names, where, path)
        for d in cfg.datasets:
            ckpt = ckpts.get(d.name)
            if ckpt is not None:
                jobs.append(_checkpoint_job(m, d, ckpt, nets, rates[d.name], where, path))
            elif m.train is not None:
                tc = _train_config(m, d, where, path)
                job = _Job(m, d, train_cfg=tc)
                if cfg.runs_dir is not None:
                    job.run_dir, job.run_state = find_run_dir(cfg.runs_dir, f"{m.name}__{d.name}", tc)
                jobs.append(job)
            else:
                _fail(path, f"no checkpoint for data set {d.name!r} and no train: config to make one", where)
    return jobs


def _given_checkpoints(m: ModelSpec, ds_names: list[str]) -> dict[str, Path]:
    """Data-set name -> the checkpoint ``m`` names for it (a single path serves every data set)."""
    if isinstance(m.checkpoint, dict):
        return dict(m.checkpoint)
    return {} if m.checkpoint is None else dict.fromkeys(ds_names, m.checkpoint)


def train_job(job: _Job, run_dir: Path, state: str, progress: bool, callbacks: list[Any] | None = None) -> Path:
    """Train (or resume, or reuse) ``job``'s run in ``run_dir`` (Lightning ``callbacks`` added); returns the
    checkpoint to evaluate."""
    from network.train import train

    if state == "new" and run_dir.exists() and any(run_dir.iterdir()):
        shutil.rmtree(run_dir)  # this config's run, killed before its first checkpoint: nothing to keep
    if state != "done":
        t0 = time.perf_counter()
        summary = train(job.train_cfg, run_dir, resume=state == "resume", progress=progress, callbacks=callbacks)
        atomic_write_json(run_dir / TRAIN_SUMMARY, {**summary, "wall_s": round(time.perf_counter() - t0, 1)})
    best = run_dir / "checkpoints" / "best.ckpt"
    return best if best.is_file() else run_dir / "checkpoints" / "last.ckpt"


@dataclass
class ModelResult:
    """One model on one data set: where its checkpoint and evaluation are, and the scores."""

    checkpoint: str  # relative to the output folder where it lies inside it
    summary: str  # its lio evaluate summary.json, likewise
    total_length_m: float
    methods: dict[str, NormalisedErrors]
    orientation: dict[str, str] = field(default_factory=dict)  # method -> gt / device / filter

    def to_json(self) -> dict[str, Any]:
        return {
            "checkpoint": self.checkpoint,
            "summary": self.summary,
            "total_length_m": self.total_length_m,
            "methods": {m: e.to_json() for m, e in self.methods.items()},
            "orientation": self.orientation,
        }


@dataclass
class DatasetResult:
    """One data set of the experiment and every model's scores on its ``split``."""

    dir: str
    split: str
    sequences: int
    total_length_m: float
    models: dict[str, ModelResult] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "dir": self.dir,
            "split": self.split,
            "sequences": self.sequences,
            "total_length_m": self.total_length_m,
            "models": {m: r.to_json() for m, r in self.models.items()},
        }


@dataclass
class AblationReport:
    """``lio ablate``'s result; ``to_json()`` is ``ablation.json``."""

    config: str
    methods: list[str]
    models: list[str]
    datasets: dict[str, DatasetResult] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "config": self.config,
            "methods": self.methods,
            "models": self.models,
            "datasets": {d: r.to_json() for d, r in self.datasets.items()},
        }


def run_ablation(
    config: str | Path, out: str | Path, *, progress: bool = True, log: Callable[[str], None] | None = None
) -> AblationReport:
    """Run the experiment ``config`` into the new folder ``out``; ``ablation.json`` is the report's ``to_json()``."""
    from lio.evaluation import evaluate

    log = log or (lambda msg: print(msg, file=sys.stderr))
    config, out = Path(config), Path(out)
    cfg = load_ablation_config(config)
    check_new_output_dir(out)
    jobs = plan_ablation(cfg, config)
    methods = list(cfg.methods)
    for j in jobs:
        how = (
            f"checkpoint {j.checkpoint}"
            if j.checkpoint is not None
            else f"train {j.train_cfg.model.name} ({j.run_state}{', ' + str(j.run_dir) if j.run_dir else ''})"
        )
        log(f"plan: {j.model.name} on {j.dataset.name}: {how}")
    report = AblationReport(str(config.resolve()), methods, [m.name for m in cfg.models])
    with atomic_output_dir(out) as work:

        def shown(p: Path) -> str:
            p = Path(p)
            return str(p.relative_to(work)) if p.is_relative_to(work) else str(p)

        for n, j in enumerate(jobs, 1):
            tag = f"[{n}/{len(jobs)}] {j.model.name} on {j.dataset.name}"
            ckpt = j.checkpoint
            if ckpt is None:
                run_dir = j.run_dir or work / "runs" / f"{j.model.name}__{j.dataset.name}"
                verb = {"new": "training", "resume": "resuming", "done": "reusing"}[j.run_state]
                log(f"{tag}: {verb} {j.train_cfg.model.name} in {shown(run_dir)}")
                ckpt = train_job(j, run_dir, j.run_state, progress)
            ev_dir = work / "evaluate" / j.dataset.name / j.model.name
            log(f"{tag}: evaluating {', '.join(methods)} on split {j.dataset.split!r}")
            ev = evaluate(
                j.dataset.dir,
                ev_dir,
                split=j.dataset.split,
                methods=methods,
                checkpoint=ckpt,
                workers=cfg.workers,
                init=cfg.init,
                config=cfg.filter_config,
                progress=progress,
            )
            entry = report.datasets.setdefault(
                j.dataset.name, DatasetResult(str(j.dataset.dir), j.dataset.split, ev.sequences, ev.total_length_m)
            )
            entry.models[j.model.name] = ModelResult(
                shown(ckpt),
                shown(ev_dir / "summary.json"),
                ev.total_length_m,
                {m: ev.methods[m] for m in methods},
                {m: ev.orientation[m] for m in methods},
            )
        result = report.to_json()
        atomic_write_json(work / "ablation.json", result)
        atomic_write_text(work / "ablation.md", ablation_table(result))
        write_radar_plots(work, result)
    return report


def _cells(result: dict[str, Any]) -> tuple[list[tuple[str, str]], list[tuple[str, str]], dict]:
    rows = [(m, k) for m in result["models"] for k in result["methods"]]
    cols = [(d, k) for d in result["datasets"] for k in METRICS]
    val = {(r, c): float(result["datasets"][c[0]]["models"][r[0]]["methods"][r[1]][c[1]]) for r in rows for c in cols}
    return rows, cols, val


def ablation_table(result: dict[str, Any]) -> str:
    """``ablation.md``: rows model x method, columns ATE / RTE / ALE x100 per data set, best in bold."""
    rows, cols, val = _cells(result)
    lines = ["Length-normalised errors x100 (m per 100 m of ground-truth path); best per column in bold", ""]
    for d, e in result["datasets"].items():
        lines.append(f"- {d}: split {e['split']}, {e['sequences']} sequences, {e['total_length_m']:.1f} m ({e['dir']})")
    lines += [
        "",
        "| model | method | " + " | ".join(f"{d} {_LABEL[k]}" for d, k in cols) + " |",
        "|---|---|" + "---:|" * len(cols),
    ]
    best = {c: min((val[r, c] for r in rows if np.isfinite(val[r, c])), default=None) for c in cols}
    for r in rows:
        cells = []
        for c in cols:
            v = val[r, c]
            s = f"{100 * v:.2f}"
            cells.append(f"**{s}**" if best[c] is not None and v == best[c] and len(rows) > 1 else s)
        lines.append(f"| {r[0]} | {r[1]} | " + " | ".join(cells) + " |")
    labels = ", ".join(f"{k}: {_orientation(result, k)}" for k in result["methods"])
    lines += [
        "",
        f"Orientation of each method's network windows, every model (gt / device: given; filter: its own): {labels}",
    ]
    return "\n".join(lines) + "\n"


def _orientation(result: dict[str, Any], method: str) -> str:
    """The orientation source of ``method``'s network windows (one ``filter_config`` serves every evaluation)."""
    labels = {r.get("orientation", {}).get(method) for d in result["datasets"].values() for r in d["models"].values()}
    return " / ".join(sorted(x for x in labels if x)) or "-"


def write_radar_plots(folder: Path, result: dict[str, Any]) -> list[Path]:
    """``radar_<dataset>.png`` per data set and, with >= 3 data sets, ``radar_{ate,rte,ale}.png``."""
    rows, cols, val = _cells(result)
    datasets = list(result["datasets"])
    paths = []
    for d in datasets:
        series = {r: [val[r, (d, k)] for k in METRICS] for r in rows}
        paths.append(
            radar_chart(
                folder / f"radar_{d}.png",
                [_LABEL[k] for k in METRICS],
                series,
                f"{d}: length-normalised errors x100 (axis-scaled; smaller is better)",
            )
        )
    if len(datasets) >= 3:
        for k in METRICS:
            series = {r: [val[r, (d, k)] for d in datasets] for r in rows}
            paths.append(
                radar_chart(
                    folder / f"radar_{_LABEL[k].lower()}.png",
                    datasets,
                    series,
                    f"{_LABEL[k]} x100 per data set (axis-scaled; smaller is better)",
                )
            )
    return paths
