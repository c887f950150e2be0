"""The batch smoother: one graph over the whole sequence, solved by Levenberg-Marquardt."""

from __future__ import annotations

import time

import numpy as np

from filter.smoother.chunked import _run_chunked
from filter.smoother.config import MARGINALS_EVERY
from filter.smoother.graph import _GraphBuilder, _segment_graph
from filter.smoother.initial import _initial_values
from filter.smoother.lm import SOLVED, _optimize
from filter.smoother.marginals import _batch_marginals
from filter.smoother.result import SmootherResult, _empty_arrays, _Solve


def _run_batch(run: _Solve, R_samples: np.ndarray) -> SmootherResult:
    """One graph over the whole sequence, or chunks (:func:`_run_chunked`) past ``batch_chunk_after_s``."""
    prep, cfg, meas = run.prep, run.cfg, run.meas
    if 0 < cfg.batch_chunk_after_s < float(prep.t_kf[-1] - prep.t_kf[0]):
        return _run_chunked(run)
    t0 = time.perf_counter()
    gb = _GraphBuilder(prep, cfg)
    K = prep.kf.shape[0]
    warnings: list[str] = []
    timings, counters = dict(run.timings), dict(run.counters)
    # without the N keys: they start at zero
    R_kf, v_kf, p_kf, bg_kf, ba_kf = _initial_values(gb.without_bias(), prep, cfg, meas, R_samples, counters, warnings)
    timings["init_s"] = time.perf_counter() - t0
    s0 = {"R": R_kf, "v": v_kf, "p": p_kf, "bg": bg_kf, "ba": ba_kf}
    graph = _segment_graph(gb, meas, s0, 0, K - 1, None, run.progress)
    values = gb.values(range(K), R_kf, p_kf, v_kf, bg_kf, ba_kf)
    counters.update(run.factor_counts(int(graph.size()), int(values.size())))
    counters["batch_chunks"] = 1
    timings["build_s"] = time.perf_counter() - t0 - timings["init_s"]
    t1 = time.perf_counter()
    result, final_error, initial_error, iterations, status = _optimize(
        graph, values, gb.key_dims(range(K)), cfg, counters
    )
    timings["optimize_s"] = time.perf_counter() - t1
    out = _empty_arrays(K)
    gb.read(result, range(K), out)
    p_sig = yaw_sig = None
    if cfg.marginals and status.status in SOLVED:
        t2 = time.perf_counter()
        p_sig, yaw_sig = np.full((K, 3), np.nan), np.full(K, np.nan)
        note = _batch_marginals(gb, graph, result, range(0, K, MARGINALS_EVERY), p_sig, yaw_sig)
        status = status.with_note(note) if note else status
        timings["marginals_s"] = time.perf_counter() - t2
    fit = {"status": status, "counters": counters, "final_error": final_error, "initial_error": initial_error}
    fit.update(iterations=iterations, timings=timings)
    return run.result("batch", out, fit, p_sig, yaw_sig, warnings)
