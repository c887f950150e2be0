"""``lio demo``: the embedded default, end to end, with no downloads.

1. simulate a small pedestrian data set with exact truth (``data/``, seeded 8:1:1 split);
2. train a small IONext on its training split with Lightning (``model/``; recipe: the shipped
   configuration ``demo``, ``lio configs demo``: MSE warm-up, then Gaussian NLL for the covariance);
3. evaluate the test split with every estimator — the raw network (the paper's protocol), the
   IMU-free KF + RTS smoother on its velocities, the EKF with the network in the loop, the batch
   gtsam smoother and its fixed-lag variant — in parallel workers, with the filter settings of
   ``demo_filter`` (``evaluate/``: ``summary.json``, ``summary.md``, CDF plots, per-sequence TUM files);
4. the first test sequence once more for the pictures: ``trajectory.png``, ``metrics.json`` and
   the rerun timeline ``recording.rrd``;
5. ``summary.md`` / ``demo.json`` at the top: the table (x100, length-normalised), whether the
   fused estimate beats the network alone on ATE, and the time of every stage.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from lio.errors import LioError
from lio.estimators import ESTIMATORS
from lio.outputs import atomic_output_dir, atomic_write_json, atomic_write_text
from lio.resources import configs_dir
from lio.results import NormalisedErrors

if TYPE_CHECKING:
    from lio.evaluation import EvaluationReport
    from lio.settings import FilterSettings

MARKER = ".lio-demo"
#: The window cache lio.data.windows keeps in a data folder (regenerable: not a user's file).
CACHE_DIR = ".lio_cache"
#: The demo's training recipe (configuration is data).
DEMO_TRAIN_CONFIG = configs_dir() / "demo.yaml"
#: The demo's filter settings (tuned with ``lio tune`` on simulated walks the demo never tests on).
DEMO_FILTER_CONFIG = configs_dir() / "demo_filter.yaml"
METHODS = list(ESTIMATORS)
#: The estimators that fuse the network with the IMU (``network_rts`` smooths the network alone).
FUSED = ("ekf", "smoother", "smoother_fixed_lag")


@dataclass
class DemoReport:
    """What the demo measured; ``to_json()`` is ``demo.json``, :meth:`summary_md` its ``summary.md``."""

    sequences: dict[str, int]  # train / val / test walks
    duration_s: float
    seed: int
    model: dict[str, Any]  # name, options, checkpoint (relative), epochs, global_step, val metrics
    test: dict[str, NormalisedErrors]  # lio evaluate's scores on the test split
    total_length_m: float
    fused_beats_network_ate: bool
    best_fused: str
    timings_s: dict[str, float]
    orientation: dict[str, str]  # method -> orientation source of its network windows (gt / filter)

    def to_json(self) -> dict[str, Any]:
        return {
            "sequences": self.sequences,
            "duration_s": self.duration_s,
            "seed": self.seed,
            "model": self.model,
            "test": {m: e.to_json() for m, e in self.test.items()},
            "total_length_m": self.total_length_m,
            "fused_beats_network_ate": self.fused_beats_network_ate,
            "best_fused": self.best_fused,
            "timings_s": self.timings_s,
            "orientation": self.orientation,
        }

    def summary_md(self) -> str:
        from lio.evaluation import method_table

        lines = [
            f"lio demo: {self.sequences['test']} simulated test walks, {self.total_length_m:.0f} m; small IONext "
            f"trained {self.model['epochs']} epochs on {self.sequences['train']} walks. Length-normalised errors "
            "(m per 100 m):",
            "",
            *method_table(self.to_json()["test"], self.orientation, " x100"),
            "",
        ]
        return "\n".join(lines)


def _check_out(out: Path) -> None:
    """The demo replaces its own earlier output, never a folder it did not write nor a file a user
    added to one: ``MARKER`` lists the files the demo wrote, and any other file refuses the run."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return
    if not out.is_dir() or not (out / MARKER).is_file():
        raise LioError("exists and is not an earlier demo output; choose another --out", path=out)
    lines = (out / MARKER).read_text(errors="replace").splitlines()
    written = set(lines[1:])
    if not written:
        raise LioError(
            "was written by an older lio demo that kept no file list; delete it or choose another --out", path=out
        )
    files = (f.relative_to(out) for f in out.rglob("*") if not f.is_dir())
    added = sorted(str(f) for f in files if f.name != MARKER and CACHE_DIR not in f.parts)
    added = [f for f in added if f not in written]
    if added:
        more = f" and {len(added) - 1} more" if len(added) > 1 else ""
        raise LioError(
            f"holds {added[0]!r}{more}, which the demo did not write; move it away or choose another --out", path=out
        )


def _record_final_paths(work: Path, out: Path) -> None:
    """``model/config.yaml`` names the data set by the path it will have after the partial folder
    ``work`` is renamed to ``out`` (not the partial folder, which is gone by then)."""
    import yaml

    path = work / "model" / "config.yaml"
    final, root = str(out.resolve()), work.resolve()

    def moved(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: moved(x) for k, x in v.items()}
        if isinstance(v, list):
            return [moved(x) for x in v]
        if isinstance(v, str) and v and Path(v).resolve().is_relative_to(root):
            return str(Path(final) / Path(v).resolve().relative_to(root))
        return v

    atomic_write_text(path, yaml.safe_dump(moved(yaml.safe_load(path.read_text())), sort_keys=False))


def _write_marker(work: Path) -> None:
    """``MARKER``: a title line, then every file the demo wrote (relative to the output folder)."""
    files = sorted(str(f.relative_to(work)) for f in work.rglob("*") if not f.is_dir())
    atomic_write_text(work / MARKER, "\n".join(["lio demo output; files it wrote:", *files]) + "\n")


def run_demo(
    out: str | Path,
    *,
    seed: int = 0,
    n_sequences: int = 60,
    duration_s: float = 30.0,
    max_epochs: int | None = None,
    workers: int = 2,
    log=print,
) -> DemoReport:
    """Run the demo into ``out`` (atomically: a partial folder is renamed at the end); ``demo.json`` is the
    report's ``to_json()``.

    ``max_epochs`` shortens the training (tests); the default is the ``demo`` configuration's.
    """
    from lio.settings import load_filter_settings

    out = Path(out)
    _check_out(out)
    if n_sequences < 3:
        raise LioError(f"needs at least 3 sequences (train, val, test), got {n_sequences}", field="--sequences")
    for f in (DEMO_TRAIN_CONFIG, DEMO_FILTER_CONFIG):
        if not f.is_file():
            raise LioError("the demo's configuration is missing (a broken installation?)", path=f)
    settings = load_filter_settings(DEMO_FILTER_CONFIG, oracle=False)
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    with atomic_output_dir(out, replace_existing=True) as work:
        with _stage(timings, "simulate_s"):
            data, splits = _simulate(work / "data", n_sequences, duration_s, seed, log)
        with _stage(timings, "train_s"):
            ckpt, model = _train(work, data, splits, max_epochs, log)
        with _stage(timings, "evaluate_s"):
            ev = _evaluate(data, work / "evaluate", splits["test"], ckpt, workers, log)
        name = splits["test"][0]
        with _stage(timings, "showcase_s"):
            _showcase(work, data, name, ckpt, settings, log)
        timings["total_s"] = time.perf_counter() - t_start
        report = _report(splits, duration_s, seed, model, ev, timings)
        atomic_write_json(work / "demo.json", report.to_json())
        atomic_write_text(work / "summary.md", report.summary_md())
        _record_final_paths(work, out)
        _write_marker(work)
    _log_outcome(report, out, name, timings, log)
    return report


@contextmanager
def _stage(timings: dict[str, float], key: str) -> Iterator[None]:
    """Time the block into ``timings[key]`` [s]."""
    t0 = time.perf_counter()
    yield
    timings[key] = time.perf_counter() - t0


def _simulate(data_dir: Path, n_sequences: int, duration_s: float, seed: int, log) -> tuple[Path, dict[str, list[str]]]:
    """Stage 1: the simulated data set and its splits."""
    from lio.data.simulator import simulate_dataset
    from lio.data.splits import read_splits

    log(f"[1/5] simulating {n_sequences} pedestrian walks of {duration_s:g} s (phone-grade IMU, seed {seed})")
    data = simulate_dataset(data_dir, n_sequences=n_sequences, duration_s=duration_s, seed=seed)
    return data, read_splits(data)


def _train(
    work: Path, data: Path, splits: dict[str, list[str]], max_epochs: int | None, log
) -> tuple[Path, dict[str, Any]]:
    """Stage 2: train the small IONext into ``work/model``; its checkpoint and the report's ``model``."""
    from network.train import load_train_config, train

    cfg = load_train_config(DEMO_TRAIN_CONFIG, data=data, max_epochs=max_epochs)
    log(
        f"[2/5] training a small IONext ({cfg.model.options.get('widths')}) on {len(splits['train'])} "
        f"sequences for {cfg.optim.max_epochs} epochs (MSE, then NLL from epoch {cfg.optim.nll_start_epoch})"
    )
    trained = train(cfg, work / "model", progress=True)
    ckpt = Path(trained["best_checkpoint"] or trained["last_checkpoint"])
    model = {
        "name": cfg.model.name,
        "options": dict(cfg.model.options),
        "checkpoint": str(ckpt.relative_to(work)),
        "epochs": trained["epochs"],
        "global_step": trained["global_step"],
        "val": {k: v for k, v in trained["metrics"].items() if k.startswith("val_")},
    }
    return ckpt, model


def _evaluate(data: Path, out: Path, test: list[str], ckpt: Path, workers: int, log) -> EvaluationReport:
    """Stage 3: every estimator on the test split, as ``lio evaluate`` runs them."""
    from lio.evaluation import evaluate

    log(f"[3/5] evaluating the test split ({len(test)} sequences): {', '.join(METHODS)}")
    return evaluate(
        data, out, split="test", methods=METHODS, checkpoint=ckpt, workers=workers, config=DEMO_FILTER_CONFIG
    )


def _showcase(work: Path, data: Path, name: str, ckpt: Path, settings: FilterSettings, log) -> None:
    """Stage 4: the test sequence ``name`` once more for the pictures (trajectory.png, metrics.json, recording.rrd)."""
    from lio.data.sequence import read_sequence
    from lio.inference import load_velocity_net
    from lio.pipeline import run_methods, write_sequence_outputs

    log(f"[4/5] {name}: trajectory plot and rerun recording")
    seq_file = data / f"{name}.h5"
    seq = read_sequence(seq_file)
    net = load_velocity_net(ckpt)
    runs = run_methods(seq_file, seq, METHODS, net=net, settings=settings, log=lambda m: None)
    write_sequence_outputs(work, seq, runs, tum=False, rerun=True, app_id="lio_demo")


def _report(
    splits: dict[str, list[str]],
    duration_s: float,
    seed: int,
    model: dict[str, Any],
    ev: EvaluationReport,
    timings: dict[str, float],
) -> DemoReport:
    """Stage 5: what the demo measured, with the best fused estimator against the network alone."""
    best_fused = min(FUSED, key=lambda m: ev.methods[m].ate_norm)
    return DemoReport(
        sequences={"train": len(splits["train"]), "val": len(splits["val"]), "test": len(splits["test"])},
        duration_s=duration_s,
        seed=seed,
        model=model,
        test=ev.methods,
        total_length_m=ev.total_length_m,
        fused_beats_network_ate=bool(ev.methods[best_fused].ate_norm < ev.methods["network"].ate_norm),
        best_fused=best_fused,
        timings_s={k: round(v, 1) for k, v in timings.items()},
        orientation=ev.orientation,
    )


def _log_outcome(report: DemoReport, out: Path, name: str, timings: dict[str, float], log) -> None:
    """The closing lines: the table, the verdict, the time taken and where the outputs are."""
    best, net = report.test[report.best_fused].ate_norm, report.test["network"].ate_norm
    verdict = "beats" if report.fused_beats_network_ate else "does NOT beat"
    log("")
    log(report.summary_md())
    log(
        f"fused ({report.best_fused}) {verdict} the network alone on ATE: {100 * best:.2f} vs {100 * net:.2f} per 100 m"
    )
    log(f"done in {timings['total_s']:.0f} s (train {timings['train_s']:.0f} s). Outputs in {out}/:")
    log("  summary.md, demo.json          the table above, timings")
    log(f"  trajectory.png, metrics.json   {name}: ground truth and every estimator")
    log(f"  recording.rrd                  timeline of {name}: open with  rerun {out / 'recording.rrd'}")
    log("  evaluate/                      summary.json, summary.md, cdf_ate.png, cdf_rte.png, sequences/*/*.tum")
    log(
        "  model/                         the trained run "
        f"(lio filter SEQ.h5 --checkpoint {out / report.model['checkpoint']})"
    )
    log("  data/                          the simulated data set (canonical .h5 + splits.json)")
