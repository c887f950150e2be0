"""The library's front door: a recording and a model in, estimates and their scores out.

    from lio.api import estimate, read_sequence, score

    seq = read_sequence("trial.h5")
    runs = estimate(seq, model="pyshoe", methods=("network", "ekf", "smoother"))
    score(seq, runs)["methods"]["ekf"]["ate_m"]

Each estimate is a :class:`lio.results.EstimatorResult` (``trajectory``: timed world-frame positions
``p_w_m`` and attitudes ``q_wb_xyzw``; ``status``; ``counters``; the estimator's own ``diagnostics``). The
same functions serve ``lio filter`` and ``lio evaluate``; the building blocks are in ``filter`` (the EKF and
the smoother), ``network`` (the models) and ``lio.data`` (the canonical sequence and the converters).
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence as Names
from pathlib import Path
from typing import Any

from lio.data.sequence import Sequence, read_sequence, write_sequence
from lio.pipeline import SourceSpec, run_methods, score_runs
from lio.results import EstimatorResult
from lio.settings import load_filter_settings

__all__ = ["estimate", "read_sequence", "score"]


def estimate(
    seq: Sequence | str | Path,
    *,
    model: str | Path | None = None,
    oracle_sigma_m_s: float | None = None,
    methods: Names[str] = ("network", "ekf", "smoother"),
    config: str | Path | None = None,
    init: str = "gt",
    runtime: str = "torch",
    seed: int = 0,
) -> dict[str, EstimatorResult]:
    """Run ``methods`` (:data:`lio.pipeline.METHODS`) on one sequence (a :class:`Sequence` or its ``.h5``).

    The measurements come from ``model`` (a pretrained model's name, a ``.ckpt`` / ``.pt2`` / ``.onnx``) or
    from the oracle (ground-truth mean velocity plus white noise of ``oracle_sigma_m_s``): exactly one.
    ``config`` is a filter configuration (a YAML file or a shipped name); a pretrained model brings its own
    tuned one. ``init``: the filters' start (``gt``, ``static`` levelling at a rest, ``device`` orientation).
    Bad input raises :class:`lio.errors.LioError`."""
    source, config_path = SourceSpec(model, oracle_sigma_m_s, runtime).resolved(config)
    settings = load_filter_settings(config_path, oracle=source.is_oracle)
    net = source.load_net()

    def run(seq_file: Path, sequence: Sequence) -> dict[str, EstimatorResult]:
        return run_methods(
            seq_file,
            sequence,
            list(methods),
            net=net,
            oracle_sigma_m_s=oracle_sigma_m_s,
            settings=settings,
            init=init,
            seed=seed,
            log=lambda message: None,
        )

    if isinstance(seq, str | Path):
        return run(Path(seq), read_sequence(seq))
    with tempfile.TemporaryDirectory(prefix="lio_api_") as tmp:  # the network's windows are cut from a file
        return run(write_sequence(seq, Path(tmp) / f"{seq.name}.h5"), seq)


def score(seq: Sequence, runs: dict[str, EstimatorResult]) -> dict[str, Any]:
    """ATE / RTE / ALE [m] of every run against the sequence's ground truth, the ground truth's path length
    and duration, each run's status: ``{"sequence", "length_m", "duration_s", "methods": {name: {...}}}``."""
    return score_runs(seq, runs)
