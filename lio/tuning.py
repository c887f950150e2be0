"""``lio tune``: a seeded optuna search over the estimators' settings, scored on one split.

A trial is a ``--config`` document: the base config with the trial's values set at the search
space's dotted paths (``ekf.imu.noise_scale``), validated by :func:`lio.settings.load_filter_settings`
as ``lio filter --config`` validates it. The trial runs the chosen methods on every sequence of the
split (:class:`lio.evaluation.WorkerPool`; sequence ``i`` uses the oracle seed ``seed + i``, as
``lio evaluate``) and scores, per method, the length-normalised errors
``m_bar = sum_i m_i / sum_j L_j``; the objective is their mean over the methods of ``ate_norm``
(``ate``) or ``ate_norm + rte_norm`` (``ate+rte``). A run that raises, ends with an unusable status
(diverged, failed) or has a non-finite error scores ``m_i = PENALTY_RATIO * L_i`` on its sequence
(counted and reported). Trial 0 is the base config itself when its values lie inside the space, so the
best trial is never worse than the base on the split.

The search space (:class:`Parameter`, ``configs/tune/default.yaml``) is data; every path is checked
through ``load_filter_settings`` at both ends of its range before any trial runs. The study (TPE,
seeded) lives in ``OUT/study.db`` or in a shared RDB (``storage``); rerunning the same command
continues it up to ``trials`` complete trials, and a study made for other data, methods, space,
source or base config is refused. Outputs: ``tuned.yaml`` (the base config plus the selected trial's
values: the best, or with ``select="one_se"`` the baseline unless the best beats it by more than one
standard error over the split's sequences, :func:`select_trial`), ``tuning.json`` (every trial with its
per-sequence errors, the best, the baseline, the selection), ``tuning.png``.
"""

from __future__ import annotations

import copy
import math
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from lio.config import from_dict, lio_config, load_yaml, to_dict
from lio.errors import LioError
from lio.resources import configs_dir

if TYPE_CHECKING:
    from lio.pipeline import SourceSpec

DEFAULT_SPACE = configs_dir() / "tune" / "default.yaml"
#: A failed run's error on its sequence, as a fraction of the sequence's path length.
PENALTY_RATIO = 1.0
OBJECTIVES = ("ate", "ate+rte")
STUDY_FILE = "study.db"
DEFAULT_STUDY_NAME = "lio_tune"
Choice = bool | int | float | str


@lio_config
class Parameter:
    """One dimension of the search: a dotted path into the ``--config`` document, a kind and its range
    (``low`` / ``high`` for the numeric kinds and ``divisor``, ``choices`` for ``categorical``)."""

    path: str
    kind: Literal["log_float", "float", "int", "categorical", "divisor"]
    low: float | None = None
    high: float | None = None
    choices: tuple[Choice, ...] | None = None

    def __post_init__(self) -> None:
        if self.kind == "categorical":
            if not self.choices:
                raise LioError("a categorical parameter needs choices", field="choices")
            return
        if self.low is None or self.high is None:
            raise LioError(f"a {self.kind} parameter needs low and high", field="low")
        if not self.low < self.high:
            raise LioError(f"low must be < high, got {self.low:g} .. {self.high:g}", field="low")
        if self.kind in ("log_float", "divisor") and not self.low > 0:
            raise LioError(f"low must be > 0 for {self.kind}, got {self.low:g}", field="low")

    def values_to_check(self) -> list[Choice]:
        """The values that bound the range (every choice of a categorical)."""
        if self.choices is not None:
            return list(self.choices)
        assert self.low is not None and self.high is not None
        if self.kind == "int":
            return [math.ceil(self.low), math.floor(self.high)]
        return [self.low, self.high]

    def contains(self, value: Any) -> bool:
        if self.choices is not None:
            return value in self.choices
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        assert self.low is not None and self.high is not None
        return self.low <= value <= self.high and (self.kind != "int" or float(value).is_integer())

    def suggest(self, trial: Any) -> Choice:
        """The trial's value (an optuna ``Trial``)."""
        if self.choices is not None:
            return trial.suggest_categorical(self.path, list(self.choices))
        assert self.low is not None and self.high is not None
        if self.kind == "int":
            return trial.suggest_int(self.path, math.ceil(self.low), math.floor(self.high))
        return trial.suggest_float(self.path, self.low, self.high, log=self.kind == "log_float")


def load_space(path: str | Path | None, methods: list[str]) -> list[Parameter]:
    """The parameters of ``methods``: each method's list from ``path`` when it names the method, else
    from :data:`DEFAULT_SPACE`; a path listed by several methods is tuned once (same range required)."""
    from lio.estimators import ESTIMATORS

    files = [DEFAULT_SPACE] if path is None else [Path(path), DEFAULT_SPACE]
    docs = [(f, load_yaml(f)) for f in files]
    for f, doc in docs:
        for key, entries in doc.items():
            if key not in ESTIMATORS:
                raise LioError(f"unknown method (known: {', '.join(ESTIMATORS)})", path=f, field=key)
            if not isinstance(entries, list):
                raise LioError("expected a list of parameters", path=f, field=key)
    space: dict[str, Parameter] = {}
    for m in methods:
        f, entries = next(((f, d[m]) for f, d in docs if m in d), (DEFAULT_SPACE, []))
        for i, entry in enumerate(entries):
            p = from_dict(Parameter, entry, where=f"{m}[{i}]", path=f)
            if p.path in space and space[p.path] != p:
                raise LioError(f"{p.path} is listed twice with different ranges", path=f, field=f"{m}[{i}]")
            space[p.path] = p
    if not space:
        raise LioError(f"the search space has no parameter for {', '.join(methods)}", path=files[0])
    return list(space.values())


def resolve_divisors(space: list[Parameter], imu_rate_hz: float) -> list[Parameter]:
    """``divisor`` parameters as categoricals over the integer divisors of ``imu_rate_hz`` in their range."""
    out = []
    for p in space:
        if p.kind == "divisor":
            assert p.low is not None and p.high is not None
            rate = round(imu_rate_hz)
            divs = [d for d in range(1, rate + 1) if rate % d == 0 and p.low <= d <= p.high]
            if abs(imu_rate_hz - rate) > 1e-9 or not divs:
                raise LioError(
                    f"no divisor of the IMU rate {imu_rate_hz:g} Hz in {p.low:g} .. {p.high:g}", field=p.path
                )
            p = Parameter(p.path, "categorical", choices=tuple(divs))
        out.append(p)
    return out


def set_path(doc: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    """A copy of the ``--config`` mapping ``doc`` with ``value`` at the dotted ``path`` (mappings made
    where missing)."""
    out = copy.deepcopy(doc)
    node = out
    keys = path.split(".")
    for k in keys[:-1]:
        child = node.get(k)
        if child is None:
            child = node[k] = {}
        elif not isinstance(child, dict):
            raise LioError(f"{k!r} holds a value, not a section", field=path)
        node = child
    node[keys[-1]] = value
    return out


def settings_value(settings: Any, path: str) -> Any:
    """The value at the dotted ``path`` of loaded :class:`lio.settings.FilterSettings`."""
    node = settings
    for k in path.split("."):
        node = getattr(node, k)
    return node


def write_config(path: Path, doc: dict[str, Any], header: str = "") -> Path:
    """A ``--config`` YAML file, atomically."""
    import yaml

    from lio.outputs import atomic_write_text

    return atomic_write_text(path, header + yaml.safe_dump(doc, sort_keys=False))


def check_space(space: list[Parameter], base: dict[str, Any], *, oracle: bool, tmp: Path) -> Any:
    """Every parameter at both ends of its range through :func:`lio.settings.load_filter_settings`;
    :class:`LioError` naming the first bad one. Returns the base config's settings."""
    from lio.settings import load_filter_settings

    for p in space:
        for v in p.values_to_check():
            cfg = write_config(tmp / "check.yaml", set_path(base, p.path, v))
            try:
                load_filter_settings(cfg, oracle=oracle)
            except LioError as exc:
                raise LioError(f"search space: {p.path} = {v!r}: {exc}".replace(f"{cfg}: ", "")) from None
    return load_filter_settings(write_config(tmp / "check.yaml", base), oracle=oracle)


# ------------------------------------------------------------------------------------------------
# one trial: every sequence of the split


_SEQ_CACHE: dict[str, Any] = {}


def _run_one(job: dict[str, Any], seq: Any, net: Any, settings: Any, method: str) -> tuple[Any, str | None]:
    """One method on one sequence: its result, or ``None`` and why it failed."""
    from lio.evaluation import run_job_methods

    try:
        run = run_job_methods(job, seq, [method], net, settings)[method]
    except Exception as exc:  # a failed run is a penalty of the trial, not the end of the search
        return None, f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
    return (run, None) if run.status.usable else (None, str(run.status)[:300])


def _score_sequence(job: dict[str, Any]) -> dict[str, Any]:
    """Worker: the trial's config (``job["config"]``) on one sequence -> ``{"sequence", "length_m",
    "methods": {m: {"ate_m", "rte_m"}}, "failed": {m: why}}``."""
    from lio.data.sequence import read_sequence
    from lio.evaluation import worker_net
    from lio.metrics import path_length_m
    from lio.pipeline import score_runs
    from lio.settings import load_filter_settings

    seq = _SEQ_CACHE.get(job["seq_file"])
    if seq is None:
        seq = _SEQ_CACHE[job["seq_file"]] = read_sequence(job["seq_file"])
    net = worker_net(job["checkpoint"], threads=job["threads"])
    settings = load_filter_settings(Path(job["config"]), oracle=net is None)
    runs, failed = {}, {}
    for m in job["methods"]:
        run, why = _run_one(job, seq, net, settings, m)
        if run is None:
            failed[m] = why
        else:
            runs[m] = run
    gt = seq.gt
    if gt is None:
        raise LioError("has no ground truth to score the trials against", path=job["seq_file"], field="gt")
    scores: dict[str, Any] = {"methods": {}, "length_m": path_length_m(gt.t_s, gt.p_w_m)}
    if runs:
        scores = score_runs(seq, runs)
    methods = {}
    for m, s in scores["methods"].items():
        if math.isfinite(s["ate_m"]) and math.isfinite(s["rte_m"]):
            methods[m] = {"ate_m": s["ate_m"], "rte_m": s["rte_m"]}
        else:
            failed[m] = f"non-finite error (status {s['status']})"
    return {"sequence": seq.name, "length_m": scores["length_m"], "methods": methods, "failed": failed}


def _run_errors(row: dict[str, Any], method: str) -> dict[str, float]:
    """``{"ate_m", "rte_m"}`` of ``method`` on one sequence row; a failed run at :data:`PENALTY_RATIO`."""
    return row["methods"].get(method) or dict.fromkeys(("ate_m", "rte_m"), PENALTY_RATIO * row["length_m"])


def trial_scores(rows: list[dict[str, Any]], methods: list[str], objective: str) -> tuple[float, dict[str, Any]]:
    """The objective and per method ``ate_norm``, ``rte_norm``, ``failed_runs`` of one trial's sequence
    rows (:func:`_score_sequence`), failed runs at :data:`PENALTY_RATIO`."""
    from lio.metrics import length_normalised

    per_method = {}
    for m in methods:
        table = []
        for r in rows:
            table.append({"length_m": r["length_m"], **_run_errors(r, m)})
        n = length_normalised(table, keys=("ate_m", "rte_m"))
        per_method[m] = {
            "ate_norm": n["ate_norm"],
            "rte_norm": n["rte_norm"],
            "failed_runs": sum(m in r["failed"] for r in rows),
        }
    terms = [v["ate_norm"] + (v["rte_norm"] if objective == "ate+rte" else 0.0) for v in per_method.values()]
    return float(sum(terms) / len(terms)), per_method


def sequence_errors(rows: list[dict[str, Any]], methods: list[str], objective: str) -> list[dict[str, Any]]:
    """Per sequence its share of the objective: ``error_m`` = the mean over ``methods`` of ``ate_m`` (plus
    ``rte_m`` for ``ate+rte``), failed runs at :data:`PENALTY_RATIO`; ``sum(error_m) / sum(length_m)`` is
    :func:`trial_scores`' objective."""
    out = []
    for r in rows:
        terms = []
        for m in methods:
            e = _run_errors(r, m)
            terms.append(e["ate_m"] + (e["rte_m"] if objective == "ate+rte" else 0.0))
        out.append({"sequence": r["sequence"], "length_m": r["length_m"], "error_m": float(sum(terms) / len(terms))})
    return out


SELECTIONS = ("best", "one_se")


def select_trial(done: list[dict[str, Any]], rule: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """The trial whose values ``tuned.yaml`` takes, and why. ``best``: the lowest objective. ``one_se``:
    the baseline (the base config) unless the best trial beats it by more than one standard error of
    the difference, paired over the split's sequences: ``D = sum_i d_i / L``, ``SE = sqrt(n) std(d_i) / L``,
    ``d_i`` = baseline minus best error on sequence ``i``, ``L`` the split's length (the one-standard-error
    rule of model selection: a few validation sequences cannot tell a tuned optimum from noise)."""
    best = min(done, key=lambda t: (t["value"], t["number"]))
    record: dict[str, Any] = {"rule": rule, "best": best["number"], "selected": best["number"]}
    base = next((t for t in done if t["baseline"]), None)
    if rule == "best" or base is None or base is best:
        record["why"] = "best" if rule == "best" else ("the baseline is the best" if base is best else "no baseline")
        return best, record
    a, b = base.get("per_sequence") or [], best.get("per_sequence") or []
    if len(a) < 2 or [r["sequence"] for r in a] != [r["sequence"] for r in b]:
        record["why"] = "best: the standard error needs per-sequence errors of at least 2 sequences"
        return best, record
    d = np.array([x["error_m"] - y["error_m"] for x, y in zip(a, b, strict=True)])
    length = sum(r["length_m"] for r in a)
    diff, se = float(d.sum() / length), float(math.sqrt(len(d)) * d.std(ddof=1) / length)
    keep = diff <= se
    record.update(
        baseline=base["number"], difference=diff, standard_error=se, selected=base["number"] if keep else best["number"]
    )
    record["why"] = "the baseline: within one standard error of the best" if keep else "best: beyond one standard error"
    return (base if keep else best), record


# ------------------------------------------------------------------------------------------------
# the study


@dataclass
class TuningReport:
    """``lio tune``'s result: ``tuning.json`` and the best trial's ``--config`` document."""

    out: Path
    summary: dict[str, Any]  # tuning.json
    tuned: dict[str, Any]  # tuned.yaml

    @property
    def best(self) -> dict[str, Any]:
        return self.summary["best"]

    @property
    def selected(self) -> dict[str, Any]:
        """The trial ``tuned.yaml`` holds (the best, or under ``one_se`` possibly the baseline)."""
        return self.summary["selected"]


def _open_study(storage: str, name: str, identity: dict[str, Any], seed: int, *, shared: bool) -> Any:
    """The study ``name`` in ``storage``, created or continued; :class:`LioError` if it was made for
    another tuning problem (``identity``). The TPE sampler is seeded with ``seed`` plus the trials
    already in the study (and the process id for a shared study, so machines do not repeat each other)."""
    import os

    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    try:
        study = optuna.create_study(storage=storage, study_name=name, direction="minimize", load_if_exists=True)
    except Exception as exc:  # a bad URL, a missing driver, an unreachable server
        raise LioError(f"cannot open the optuna storage: {exc}".splitlines()[0], field="--storage") from None
    known = study.user_attrs.get("lio_tune")
    if known is None and study.trials:
        raise LioError(f"study {name!r} was not made by lio tune; choose another --study-name", field="--storage")
    if known is None:
        study.set_user_attr("lio_tune", identity)
    elif known != identity:
        key = next(k for k in sorted(set(known) | set(identity)) if known.get(k) != identity.get(k))
        was, now = (repr(v)[:60] for v in (known.get(key), identity.get(key)))
        raise LioError(
            f"the study {name!r} was made with a different {key} ({was}, now {now}); choose a new --out "
            "(or --study-name)",
            field="--out",
        )
    offset = len(study.trials) + (os.getpid() if shared else 0)
    study.sampler = optuna.samplers.TPESampler(seed=seed + offset, constant_liar=shared)
    return study


def _enqueue_baseline(study: Any, space: list[Parameter], base_settings: Any, log: Any) -> None:
    """The base config's own values as the next trial (trial 0 of a new study), unless the study has it
    (done, running or waiting) or a value lies outside the space."""
    from optuna.trial import TrialState

    if any(t.user_attrs.get("baseline") and t.state != TrialState.FAIL for t in study.get_trials(deepcopy=False)):
        return
    values = {p.path: settings_value(base_settings, p.path) for p in space}
    outside = [k for k, p in zip(values, space, strict=True) if not p.contains(values[k])]
    if outside:
        log(f"the base config's {outside[0]} = {values[outside[0]]!r} is outside the space: no baseline trial")
        return
    study.enqueue_trial(values, user_attrs={"baseline": True})


def _trial_json(t: Any) -> dict[str, Any]:
    return {
        "number": t.number,
        "state": t.state.name.lower(),
        "value": t.value,
        "params": dict(t.params),
        "baseline": bool(t.user_attrs.get("baseline", False)),
        "methods": t.user_attrs.get("methods"),
        "failed_runs": t.user_attrs.get("failed_runs"),
        "failures": t.user_attrs.get("failures", []),
        "wall_s": t.user_attrs.get("wall_s"),
        "per_sequence": t.user_attrs.get("per_sequence"),
    }


def _fingerprint(files: list[Path]) -> str:
    """SHA-1 over the files' contents (which data, checkpoint a study was made for)."""
    import hashlib

    h = hashlib.sha1()
    for f in files:
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def _optimise(study: Any, space: list[Parameter], run_trial: Any, trials: int, progress: bool) -> bool:
    """Ask, run and tell trials until the study holds ``trials`` complete ones (counted afresh after each:
    a shared study grows from other machines too). Returns whether it was interrupted (Ctrl-C: the running
    trial is marked failed, the completed ones stay)."""
    from optuna.trial import TrialState
    from tqdm import tqdm

    def complete() -> int:
        return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))

    done = complete()
    with tqdm(total=trials, initial=min(done, trials), desc="tune", unit="trial", disable=not progress) as bar:
        while done < trials:
            trial = study.ask()
            try:
                value, attrs = run_trial({p.path: p.suggest(trial) for p in space})
            except KeyboardInterrupt:
                study.tell(trial, state=TrialState.FAIL)
                return True
            except BaseException:
                study.tell(trial, state=TrialState.FAIL)
                raise
            for k, v in attrs.items():
                trial.set_user_attr(k, v)
            study.tell(trial, value)
            done = complete()
            bar.n = min(done, trials)
            bar.set_postfix(best=f"{study.best_value:.4g}")
    return False


def _trial_runner(
    pool: Any, jobs: list[dict[str, Any]], base: dict[str, Any], tmp: Path, methods: list[str], objective: str
) -> Any:
    """``params -> (objective, user attributes)``: the base config with ``params`` on every job's sequence."""

    def run_trial(params: dict[str, Any]) -> tuple[float, dict[str, Any]]:
        t0 = time.perf_counter()
        doc = base
        for path, v in params.items():
            doc = set_path(doc, path, v)
        cfg = write_config(tmp / "trial.yaml", doc)
        rows = sorted(pool.map(_score_sequence, [{**j, "config": str(cfg)} for j in jobs]), key=lambda r: r["sequence"])
        value, per_method = trial_scores(rows, methods, objective)
        failures = [f"{r['sequence']} {m}: {why}" for r in rows for m, why in r["failed"].items()]
        return value, {
            "methods": per_method,
            "per_sequence": sequence_errors(rows, methods, objective),
            "failed_runs": len(failures),
            "failures": failures[:20],
            "wall_s": round(time.perf_counter() - t0, 3),
        }

    return run_trial


def _check_folder(out: Path, identity: dict[str, Any], study_name: str, *, shared: bool) -> bool:
    """Whether ``out`` holds an earlier run of this study (to continue); :class:`LioError` for a folder
    of another study or one that is not ``lio tune``'s."""
    import json

    from lio.outputs import check_new_output_dir

    summary = out / "tuning.json"
    if not summary.is_file() or (not shared and not (out / STUDY_FILE).is_file()):
        check_new_output_dir(out)
        return False
    old = json.loads(summary.read_text())
    known = old.get("identity") or {}
    if old.get("study_name") != study_name or known != identity:
        key = next((k for k in sorted(set(known) | set(identity)) if known.get(k) != identity.get(k)), "study_name")
        raise LioError(
            f"holds a tuning with a different {key}; choose a new --out (or rerun the command that made it)", path=out
        )
    return True


def _summary(study: Any, identity: dict[str, Any], meta: dict[str, Any], select: str) -> dict[str, Any]:
    """``tuning.json``: the problem, every trial of the study, the best, the baseline and the selected trial
    (:func:`select_trial`)."""
    trials = [_trial_json(t) for t in study.get_trials(deepcopy=False)]
    done = [t for t in trials if t["state"] == "complete"]
    if not done:
        raise LioError("the study has no complete trial", field="--trials")
    best = min(done, key=lambda t: (t["value"], t["number"]))
    baseline = next((t for t in done if t["baseline"]), None)
    selected, selection = select_trial(done, select)
    timing = {**meta["timing"], "wall_s": round(time.time() - meta["timing"]["started_unix_s"], 3)}
    return {
        **meta,
        "timing": {**timing, "trials_wall_s": round(sum(t["wall_s"] or 0.0 for t in done), 3)},
        "identity": identity,
        "penalty_ratio": PENALTY_RATIO,
        "complete_trials": len(done),
        "failed_runs": int(sum(t["failed_runs"] or 0 for t in done)),
        "best": best,
        "baseline": baseline,
        "selected": selected,
        "selection": selection,
        "trials": trials,
    }


def _write_outputs(work: Path, summary: dict[str, Any], base: dict[str, Any], space: list[Parameter]) -> dict:
    """``tuned.yaml``, ``tuning.json`` and ``tuning.png`` into ``work``; returns the tuned document."""
    from lio.outputs import atomic_write_json
    from lio.plots import tuning_plot

    chosen = summary["selected"]
    tuned = base
    for path, v in chosen["params"].items():
        tuned = set_path(tuned, path, v)
    header = (
        f"# lio tune: trial {chosen['number']} of {summary['complete_trials']}, objective {summary['objective']} = "
        f"{chosen['value']:.6g} on split {summary['split']} of {summary['data_dir']}"
        f" (selected: {summary['selection']['why']})\n"
        "# use with: lio filter / evaluate --config tuned.yaml, or as filter_config: of lio ablate\n"
    )
    write_config(work / "tuned.yaml", tuned, header)
    atomic_write_json(work / "tuning.json", summary)
    done = [t for t in summary["trials"] if t["state"] == "complete"]
    tuning_plot(
        work / "tuning.png",
        [t["number"] for t in done],
        [t["value"] for t in done],
        {p.path: [t["params"].get(p.path) for t in done] for p in space},
        log_scale={p.path for p in space if p.kind == "log_float"},
        title=f"lio tune: {', '.join(summary['methods'])} on {summary['split']} ({summary['objective']})",
    )
    return tuned


def _check_select(select: str) -> None:
    if select not in SELECTIONS:
        raise LioError(f"must be one of {', '.join(SELECTIONS)}, got {select!r}", field="--select")


#: The split name of a study scored on cross-validation folds (``--folds``).
OUT_OF_FOLD = "out-of-fold"


@dataclass(frozen=True)
class TuneRequest:
    """One ``lio tune`` study, asked for: the split of ``data_dir`` it is scored on, the ``methods`` tuned
    together, the measurement ``source`` (:class:`lio.pipeline.SourceSpec`, checked by its constructor) and
    the study's settings (see :func:`tune`). The arguments that need no file are checked here, so a bad
    request fails before any work."""

    data_dir: Path
    methods: tuple[str, ...]
    source: SourceSpec
    split: str = "val"
    trials: int = 30
    objective: str = "ate"
    space: str | Path | None = None
    config: str | Path | None = None
    workers: int = 2
    init: str = "gt"
    seed: int = 0
    storage: str | None = None
    study_name: str = DEFAULT_STUDY_NAME
    allow_test: bool = False
    select: str = "best"
    folds: Path | None = None  # lio crossval's crossval.json: every non-test sequence with its fold's network

    def __post_init__(self) -> None:
        from lio.pipeline import check_run_args

        object.__setattr__(self, "data_dir", Path(self.data_dir))
        object.__setattr__(self, "methods", tuple(self.methods))
        _check_select(self.select)
        if self.folds is not None:
            if self.source.is_oracle:
                raise LioError("the folds bring their own networks; give --folds without --oracle", field="--folds")
            object.__setattr__(self, "split", OUT_OF_FOLD)
        if self.split == "test" and not self.allow_test:
            raise LioError(
                "tuning on the test split makes its score meaningless (the settings are fitted to it); tune on val "
                "and evaluate on test, or give --allow-test",
                field="--split",
            )
        if self.trials < 1:
            raise LioError(f"must be >= 1, got {self.trials}", field="--trials")
        if self.objective not in OBJECTIVES:
            raise LioError(f"must be one of {', '.join(OBJECTIVES)}, got {self.objective!r}", field="--objective")
        check_run_args(list(self.methods), oracle=self.source.is_oracle, init=self.init)


def _split_rate(files: list[Path], net: Any) -> float:
    """The one IMU rate of the split's sequences (each with ground truth, at the network's rate)."""
    from lio.data.sequence import read_header
    from lio.inference import check_imu_rate

    rates = set()
    for f in files:
        head = read_header(f)
        if not head["has_gt"]:
            raise LioError("has no ground truth to score the trials against", path=f, field="gt")
        if net is not None:
            check_imu_rate(net, head["imu_rate_hz"], f)
        rates.add(head["imu_rate_hz"])
    if len(rates) > 1:
        raise LioError(f"the split mixes IMU rates {sorted(rates)} Hz; tune one rate at a time", field="imu_rate_hz")
    return rates.pop()


@dataclass
class _Problem:
    """One ``lio tune`` command, checked: the split's jobs, the space, the study's identity."""

    out: Path
    methods: list[str]
    objective: str
    base: dict[str, Any]
    params: list[Parameter]
    jobs: list[dict[str, Any]]
    identity: dict[str, Any]
    meta: dict[str, Any]
    workers: int
    base_settings: Any = None  # the base config loaded (check_space)


def _scored_files(req: TuneRequest) -> tuple[list[Path], list[Path | None]]:
    """The sequences a trial is scored on and each one's checkpoint (:func:`lio.crossval.scored_files`)."""
    from lio.crossval import scored_files

    checkpoint = None if req.source.is_oracle else req.source.checkpoint
    pairs = scored_files(req.data_dir, req.split, checkpoint, req.folds)
    return [f for f, _ in pairs], [c for _, c in pairs]


def _problem(req: TuneRequest, out: Path) -> _Problem:
    """Everything :func:`run_study` checks before any trial runs, except the space's paths (:func:`check_space`)."""
    import json

    from lio.settings import load_filter_settings

    source, config, seed, methods = req.source, req.config, req.seed, list(req.methods)
    files, checkpoints = _scored_files(req)
    base = load_yaml(config) if config is not None else {}
    load_filter_settings(None if config is None else Path(config), oracle=source.is_oracle)
    net = source.load_net()
    params = resolve_divisors(load_space(req.space, methods), _split_rate(files, net))
    problem = {"split": req.split, "methods": methods, "objective": req.objective, "init": req.init, "seed": seed}
    identity = {
        "data": _fingerprint(files),
        "sequences": [f.stem for f in files],
        **problem,
        "checkpoint": None if source.is_oracle else _fingerprint(sorted({c for c in checkpoints if c is not None})),
        "oracle_sigma_m_s": source.oracle_sigma_m_s,
        "base_config": base,
        "space": [to_dict(p) for p in params],
    }
    meta = {
        "data_dir": str(req.data_dir),
        **problem,
        "checkpoint": None if source.is_oracle else str(source.checkpoint),
        "folds": None if req.folds is None else str(req.folds),
        "oracle_sigma_m_s": source.oracle_sigma_m_s,
        "config": None if config is None else str(config),
        "study_name": req.study_name,
        "storage": STUDY_FILE if req.storage is None else "external (--storage)",
        "space": identity["space"],
        "sequences": identity["sequences"],
    }
    job = {"checkpoint": meta["checkpoint"], "oracle": source.oracle_sigma_m_s, "methods": methods, "init": req.init}
    threads = 1 if req.workers > 1 else None
    jobs = [
        {**job, "seq_file": str(f), "seed": seed + i, "threads": threads, "checkpoint": None if c is None else str(c)}
        for i, (f, c) in enumerate(zip(files, checkpoints, strict=True))
    ]
    identity = json.loads(json.dumps(identity))  # as the study stores it (lists for tuples)
    return _Problem(out, methods, req.objective, base, params, jobs, identity, meta, min(req.workers, len(jobs)))


def _continue_study(pb: _Problem, req: TuneRequest, work: Path, progress: bool, log: Any) -> tuple:
    """The study in ``work`` (or ``req.storage``) continued to ``req.trials``; writes the outputs into ``work``.
    Returns ``(tuning.json, tuned.yaml's document, interrupted)``."""
    from lio.evaluation import WorkerPool

    url = req.storage or f"sqlite:///{(work / STUDY_FILE).resolve()}"
    study = _open_study(url, req.study_name, pb.identity, req.seed, shared=req.storage is not None)
    _enqueue_baseline(study, pb.params, pb.base_settings, log)
    with tempfile.TemporaryDirectory() as tmp:
        with WorkerPool(pb.workers) as pool:
            runner = _trial_runner(pool, pb.jobs, pb.base, Path(tmp), pb.methods, pb.objective)
            interrupted = _optimise(study, pb.params, runner, req.trials, progress)
    if interrupted and not study.get_trials(deepcopy=False, states=(_complete(),)):
        raise KeyboardInterrupt
    summary = _summary(study, pb.identity, pb.meta, req.select)
    return summary, _write_outputs(work, summary, pb.base, pb.params), interrupted


def run_study(request: TuneRequest, out: str | Path, *, progress: bool = True, log: Any = print) -> TuningReport:
    """Tune the settings of ``request.methods`` on ``request.split`` (see the module docstring) into the folder
    ``out``, continuing the study there (or in ``request.storage``) up to ``request.trials`` complete trials.
    Everything is checked before any trial runs; ``out`` appears (or is updated) only when all succeeded, or
    after an interrupt with the trials completed so far (rerun to continue)."""
    from lio.outputs import atomic_output_dir

    out = Path(out)
    pb = _problem(request, out)
    with tempfile.TemporaryDirectory() as tmp:
        pb.base_settings = check_space(pb.params, pb.base, oracle=request.source.is_oracle, tmp=Path(tmp))
    resuming = _check_folder(out, pb.identity, request.study_name, shared=request.storage is not None)
    pb.meta["timing"] = {"started_unix_s": time.time(), "workers": pb.workers}
    with atomic_output_dir(out, replace_existing=resuming) as work:
        if resuming:
            shutil.copytree(out, work, dirs_exist_ok=True)
        summary, tuned, interrupted = _continue_study(pb, request, work, progress, log)
    if interrupted:
        log(f"interrupted: {summary['complete_trials']} trials kept in {out}; rerun the command to continue")
        raise KeyboardInterrupt
    return TuningReport(out, summary, tuned)


def tune(
    data_dir: str | Path,
    out: str | Path,
    *,
    methods: list[str] | tuple[str, ...],
    checkpoint: str | Path | None = None,
    oracle_sigma_m_s: float | None = None,
    study_name: str | None = None,
    progress: bool = True,
    log: Any = print,
    **options: Any,
) -> TuningReport:
    """:func:`run_study` of the :class:`TuneRequest` these arguments make (``options``: its other fields,
    e.g. ``split``, ``trials``, ``config``, ``select``); the source is ``checkpoint`` or the oracle of
    ``oracle_sigma_m_s``, the study ``study_name`` (default :data:`DEFAULT_STUDY_NAME`)."""
    from lio.pipeline import SourceSpec

    _check_select(options.get("select", "best"))  # before the source, as ever
    source = SourceSpec(checkpoint, oracle_sigma_m_s)
    request = TuneRequest(
        Path(data_dir), tuple(methods), source, study_name=study_name or DEFAULT_STUDY_NAME, **options
    )
    return run_study(request, out, progress=progress, log=log)


def _complete() -> Any:
    from optuna.trial import TrialState

    return TrialState.COMPLETE
