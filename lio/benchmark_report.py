"""A benchmark's pages and shipped model: ``benchmark.md``, the results index, the model card, the slim
checkpoint, and :func:`publish` (a finished benchmark copied to a results folder and a pretrained folder)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from lio.benchmark_config import BenchmarkConfig
from lio.errors import LioError
from lio.outputs import atomic_write_json, atomic_write_text

#: A pretrained model file that ships in the repository is at most this large.
MAX_MODEL_BYTES = 5_000_000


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
        f"| model | parameters | epochs | method | orientation | {ERROR_HEADER} |",
        "|---|---:|---:|---|---|" + "---:|" * ERROR_COLUMNS,
    ]
    for name, r in result["models"].items():
        for meth, e in r["methods"].items():
            lines.append(
                f"| {name} | {r['parameters']:,} | {r['epochs']} | {meth} | {e['orientation']} | {_error_cells(e)} |"
            )
    lines += [
        "",
        "x100: length-normalised (m per 100 m of ground-truth path, sum of errors over sum of lengths); "
        "m: mean over the test sequences. RTE over the paper's 60 s, RTE 5 s over 5 s (- in results made before "
        "it was reported). Orientation: where the network's windows take their orientation "
        "(gt: ground truth, the IONext paper's protocol; filter: the estimator's own); the sanity baselines "
        "motionless (the first ground-truth pose held: gt) and imu_only (the IMU alone from the ground-truth "
        "start: imu) cut no windows.",
    ]
    lines += interval_rows(result)
    lines += published_rows(result)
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


def interval_rows(result: dict[str, Any]) -> list[str]:
    """Per model the ATE x100 95 % bootstrap interval over the test sequences of each method and every test
    sequence's ATE of each estimate but the network and the sanity baselines over the network's
    (:func:`lio.estimators.compared_with_network`; ``[]`` for results made before they were kept)."""
    from lio.estimators import compared_with_network

    lines: list[str] = []
    for name, r in result["models"].items():
        fused = compared_with_network(list(r["methods"]))
        ci = {m: e["ate_x100_ci95"] for m, e in r["methods"].items() if "ate_x100_ci95" in e}
        if ci:
            cells = ", ".join(f"{m} [{lo:.2f}, {hi:.2f}]" for m, (lo, hi) in ci.items())
            lines += ["", f"{name}: ATE x100, 95 % bootstrap interval over the test sequences: {cells}"]
        per = r.get("ate_m_per_sequence") or {}
        ratios = {
            q: {m: v[m] / v["network"] for m in fused if m in v and v.get("network", 0) > 0} for q, v in per.items()
        }
        if any(ratios.values()):
            parts = [f"{q}: " + ", ".join(f"{m} {x:.2f}" for m, x in rs.items()) for q, rs in ratios.items() if rs]
            lines += ["", f"{name}: ATE over the network's per test sequence: " + "; ".join(parts)]
    return lines


def published_rows(result: dict[str, Any]) -> list[str]:
    """The published figures of ``result["published"]`` beside each model's ATE [m] per test sequence (``[]``
    without published figures, or for results made before per-sequence errors were kept)."""
    pub = result.get("published")
    if not pub:
        return []
    seqs = list(result["data"]["split"]["test"])
    lines = ["", f"ATE [m] per test sequence beside the published figures of {pub['source']}:", ""]
    lines += ["| estimate | " + " | ".join(seqs) + " | mean |", "|---|" + "---:|" * (len(seqs) + 1)]

    def row(label: str, per: dict[str, float]) -> str:
        vals = [per.get(q) for q in seqs]
        cells = ["-" if v is None else f"{v:.3f}" for v in vals]
        mean = f"{sum(vals) / len(vals):.3f}" if all(v is not None for v in vals) else "-"  # type: ignore[arg-type]
        return f"| {label} | " + " | ".join(cells) + f" | {mean} |"

    lines += [row(f"{label} (published)", per) for label, per in pub["ate_m"].items()]
    for name, r in result["models"].items():
        per_seq = r.get("ate_m_per_sequence") or {}
        for meth in r["methods"]:
            lines.append(row(f"lio {name} {meth}", {q: v[meth] for q, v in per_seq.items() if meth in v}))
    if pub.get("note"):
        lines += ["", pub["note"]]
    return lines


#: The error columns of a results table (:func:`_error_cells`).
ERROR_HEADER = "ATE x100 | RTE x100 | RTE 5 s x100 | ALE x100 | ATE m | RTE m | RTE 5 s m | ALE m"
ERROR_COLUMNS = ERROR_HEADER.count("|") + 1


def _error_cells(e: dict[str, Any]) -> str:
    """One method's eight error cells of a results table: ATE / RTE / RTE 5 s / ALE x100 (two decimals), then
    in metres (three); ``-`` for a 5 s RTE a result made before it was reported lacks."""

    def cell(key: str, digits: int) -> str:
        return f"{e[key]:.{digits}f}" if e.get(key) is not None else "-"

    x100 = " | ".join(cell(k, 2) for k in ("ate_x100", "rte_x100", "rte_5s_x100", "ale_x100"))
    return x100 + " | " + " | ".join(cell(k, 3) for k in ("ate_m", "rte_m", "rte_5s_m", "ale_m"))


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
    from lio.zoo import MODELS_DIR, PRETRAINED_CHECKPOINT, PRETRAINED_FILTER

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


def write_pretrained_candidate(cfg: BenchmarkConfig, result: dict[str, Any], out: Path, budget: str, log: Any) -> None:
    """``OUT/pretrained/<name>/``: the benchmark's model as it would ship (``tools/publish_benchmark.py``)."""
    r = result["models"][cfg.pretrained]
    ckpt = out / r["checkpoint"]
    facts = card_facts(cfg, result, r, budget, ckpt)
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


def card_facts(
    cfg: BenchmarkConfig, result: dict[str, Any], r: dict[str, Any], budget: str, ckpt: Path
) -> dict[str, Any]:
    from lio.inference import load_velocity_net

    net = load_velocity_net(ckpt)
    d = result["data"]
    src = f"lio simulate ({d.get('sequences')} x {d.get('duration_s')} s, seed {d.get('seed')}, imu {d.get('imu')})"
    if d["kind"] == "convert":
        src = f"lio convert {d['format']} {d['source']}"
    tuning, sel = r["tuning"], r.get("selection")
    filt = "the benchmark's fixed filter configuration"
    if tuning is not None:
        studies = tuning.get("per_method") or {", ".join(cfg.filter.tune_methods): tuning}
        on = "val" if sel is None else "out-of-fold"
        filt = f"lio tune {'on val' if sel is None else 'out-of-fold'}" + (
            ", one study per method in order" if "per_method" in tuning else ""
        )
        if sel is not None:
            filt += (
                f" (every one of the {sel['sequences']} non-test sequences predicted by the network of the one of "
                f"{sel['folds']} cross-validation folds that never trained on it; calibration fitted there too)"
            )
        filt += ": " + "; ".join(
            f"{t['trials']} trials of {m}, {on} ATE {t['val_objective']:.4g} (base config {t['val_objective_base']})"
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
        "the test sequences. RTE over 60 s, RTE 5 s over 5 s (-: not in that result).",
        "",
        f"| benchmark | budget | model | method | orientation | {ERROR_HEADER} | command |",
        "|---|---|---|---|---|" + "---:|" * ERROR_COLUMNS + "---|",
    ]
    published = _benchmark_results(results_dir)
    for f, res in published:
        for name, r in res["models"].items():
            for meth, e in r["methods"].items():
                lines.append(
                    f"| [{f.stem}]({f.stem}.md) | {res['budget']} | {name} | {meth} | {e['orientation']} | "
                    f"{_error_cells(e)} | `{res['command']}` |"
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
