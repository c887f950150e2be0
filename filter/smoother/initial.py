"""Initial values of the batch smoother: the single-pass guess, or solved chunk by chunk
(docs/filters_smoother.md, section Initial values)."""

from __future__ import annotations

import dataclasses

import numpy as np

from filter.smoother.config import SmootherConfig
from filter.smoother.graph import _GraphBuilder, _segment_graph
from filter.smoother.lm import _levenberg_marquardt
from filter.smoother.measurements import _Measurements
from filter.smoother.prepare import _attitudes, _Prepared
from lio.geometry import rot_z, yaw_rad

#: The single-pass guess is trusted (no chunked initial values) when its attitude drift, the gyro-bias
#: prior sigma x the sequence duration, is below this [rad] (a rest-calibrated gyro); 0: always chunked.
INIT_MAX_DRIFT_RAD = 0.1
#: Levenberg-Marquardt iterations per initialisation chunk: a start for the batch solve, not its optimum.
INIT_CHUNK_ITERATIONS = 4


def _initial_values(
    gb: _GraphBuilder,
    prep: _Prepared,
    cfg: SmootherConfig,
    meas: _Measurements,
    R_samples: np.ndarray,
    counters: dict[str, int],
    warnings: list[str],
):
    """Batch initial values: chunked unless the single-pass guess is trusted (or the chunks fail)."""
    counters["init_chunked"] = int(_init_needs_chunks(cfg, prep.bias_g0_sigma, float(prep.imu.t_s[-1] - prep.st.t_s)))
    if counters["init_chunked"]:
        try:
            vals = _chunked_initial_values(gb, prep, cfg, meas)
            if not all(np.all(np.isfinite(x)) for x in vals):
                raise RuntimeError("non-finite chunk solution")
            return vals
        except Exception as exc:  # noqa: BLE001 - fall back to the integrated guess
            warnings.append(
                f"chunked initialisation failed ({exc.__class__.__name__}); initial values from gyro integration"
            )
    return _initial_states(prep, meas, R_samples)


def _init_needs_chunks(cfg: SmootherConfig, bias_g_sigma: float, duration_s: float) -> bool:
    """Chunked initial values unless the single-pass guess is trusted: its attitude drift, the
    gyro-bias sigma x the duration, is below :data:`INIT_MAX_DRIFT_RAD`."""
    return cfg.init_chunk_s > 0 and bias_g_sigma * duration_s >= INIT_MAX_DRIFT_RAD


def _initial_states(prep: _Prepared, meas: _Measurements, R_samples: np.ndarray):
    """Single-pass keyframe initial values ``(R, v, p, b_g, b_a)``: gyro-integrated attitudes, measured
    velocities, integrated positions, biases at the prior mean."""
    t_kf, st = prep.t_kf, prep.st
    K = t_kf.shape[0]
    R_kf = R_samples[prep.kf]
    if meas.z.shape[0] > 0:
        v_kf = _measured_velocities(t_kf, R_kf, meas, np.ones(meas.z.shape[0], dtype=bool), t_kf)
    else:
        v_kf = np.tile(st.v_w_m_s, (K, 1))
    return (
        R_kf,
        v_kf,
        _trapezoid_positions(st.p_w_m, t_kf, v_kf),
        np.tile(st.b_g_rad_s, (K, 1)),
        np.tile(st.b_a_m_s2, (K, 1)),
    )


def _measured_velocities(
    t_kf: np.ndarray, R_kf: np.ndarray, meas: _Measurements, sel: np.ndarray, t_query: np.ndarray
) -> np.ndarray:
    """World velocities ``Rz(psi_i) z`` of the selected measurements, placed at the window centres and
    interpolated (clamped) to ``t_query``."""
    psi = yaw_rad(R_kf[meas.i[sel]])
    v_c = np.einsum("bij,bj->bi", rot_z(psi), meas.z[sel])
    t_c = 0.5 * (t_kf[meas.i[sel]] + t_kf[meas.j[sel]])
    order = np.argsort(t_c, kind="stable")
    t_c, v_c = t_c[order], v_c[order]
    keep = np.concatenate([[True], np.diff(t_c) > 0])
    return np.stack([np.interp(t_query, t_c[keep], v_c[keep, d]) for d in range(3)], axis=1)


def _trapezoid_positions(p0: np.ndarray, t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``p(t)`` from ``p0`` by the trapezoid in ``v``, (len(t), 3)."""
    return p0 + np.concatenate([np.zeros((1, 3)), np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t)[:, None], axis=0)])


def _guess_segment(prep: _Prepared, meas: _Measurements, s: dict[str, np.ndarray], k0: int, k1: int) -> None:
    """Fill keyframes ``k0 + 1 .. k1`` of ``s`` (R, v, p, bg, ba) in place from the solved state at ``k0``:
    attitudes by gyro integration with ``bg[k0]``, velocities from the measurements, positions by the
    trapezoid, biases held."""
    kf, t_kf = prep.kf, prep.t_kf
    R_s = _attitudes(prep.imu, int(kf[k0]), int(kf[k1]), s["R"][k0], s["bg"][k0])
    s["R"][k0 + 1 : k1 + 1] = R_s[kf[k0 + 1 : k1 + 1] - kf[k0]]
    sel = (meas.i <= k1) & (meas.j >= k0)
    if np.any(sel):
        s["v"][k0 + 1 : k1 + 1] = _measured_velocities(t_kf, s["R"], meas, sel, t_kf[k0 + 1 : k1 + 1])
    else:
        s["v"][k0 + 1 : k1 + 1] = s["v"][k0]
    s["p"][k0 : k1 + 1] = _trapezoid_positions(s["p"][k0], t_kf[k0 : k1 + 1], s["v"][k0 : k1 + 1])
    s["bg"][k0 + 1 : k1 + 1] = s["bg"][k0]
    s["ba"][k0 + 1 : k1 + 1] = s["ba"][k0]


def _chunked_initial_values(
    gb: _GraphBuilder,
    prep: _Prepared,
    cfg: SmootherConfig,
    meas: _Measurements,
    s: dict[str, np.ndarray] | None = None,
    k_start: int = 0,
    k_end: int | None = None,
    anchor: list | None = None,
):
    """Batch initial values solved chunk by chunk, ``(R, v, p, b_g, b_a)`` per keyframe.

    Chunk ``[k0, k1]`` (``init_chunk_s``; no short last chunk) starts from the solved state at ``k0``
    (:func:`_guess_segment`), then :data:`INIT_CHUNK_ITERATIONS` Levenberg-Marquardt iterations on the chunk's
    graph (:func:`_segment_graph`); the solution goes into ``s``, its marginal on ``X, V, B(k1)`` anchors the
    next chunk (a sliding-window filter; measurements straddling a boundary are left out here only).
    Over the whole sequence from the initial state and its priors, or (``s``, a batch chunk) over
    ``[k_start, k_end]`` from ``s`` at ``k_start`` anchored by ``anchor``.
    """
    s = _start_state(prep) if s is None else s
    k_end = prep.kf.shape[0] - 1 if k_end is None else k_end
    L = max(1, int(round(cfg.init_chunk_s / cfg.keyframe_dt_s)))
    sub = dataclasses.replace(cfg, max_iterations=int(INIT_CHUNK_ITERATIONS))
    for k0, k1 in _chunk_ends(k_start, k_end, L):
        _guess_segment(prep, meas, s, k0, k1)
        graph, ks = _segment_graph(gb, meas, s, k0, k1, anchor), range(k0, k1 + 1)
        values = gb.values(ks, s["R"], s["p"], s["v"], s["bg"], s["ba"])
        result = _levenberg_marquardt(graph, values, gb.key_dims(ks), sub)[0]
        gb.read(result, ks, s)
        if k1 < k_end:
            anchor = _chunk_marginal(gb, graph, result, k0, k1)
    return s["R"], s["v"], s["p"], s["bg"], s["ba"]


def _chunk_ends(k_start: int, k_end: int, L: int):
    """Consecutive chunks ``(k0, k1)`` of ``L`` keyframe intervals over ``[k_start, k_end]``; a last
    chunk shorter than ``L / 2`` is merged into the one before."""
    k0 = k_start
    while k0 < k_end:
        k1 = min(k_end, k0 + L)
        if k_end - k1 < L // 2:
            k1 = k_end
        yield k0, k1
        k0 = k1


def _start_state(prep: _Prepared) -> dict[str, np.ndarray]:
    """Per-keyframe arrays ``R, v, p, bg, ba`` holding the initial state at keyframe 0 (NaN elsewhere)."""
    K = prep.kf.shape[0]
    st = prep.st
    s = {"R": np.full((K, 3, 3), np.nan), "v": np.full((K, 3), np.nan), "p": np.full((K, 3), np.nan)}
    s.update(bg=np.full((K, 3), np.nan), ba=np.full((K, 3), np.nan))
    s["R"][0], s["v"][0], s["p"][0], s["bg"][0], s["ba"][0] = (st.R_wb, st.v_w_m_s, st.p_w_m, st.b_g_rad_s, st.b_a_m_s2)
    return s


def _chunk_marginal(gb: _GraphBuilder, graph, result, k0: int, k1: int) -> list:
    """The chunk's joint Gaussian marginal on X, V, B(k1) as linear-container factors (QR elimination:
    Cholesky fails on these stiff chains)."""
    gtsam = gb.gtsam
    elim = gtsam.Ordering()
    for k in range(k0, k1):
        for key in (gb.X(k), gb.V(k), gb.B(k)):
            elim.push_back(key)
    _, marginal = graph.linearize(result).eliminatePartialSequential(elim, gtsam.EliminateQR)
    lin = gtsam.Values()
    lin.insert(gb.X(k1), result.atPose3(gb.X(k1)))
    lin.insert(gb.V(k1), result.atVector(gb.V(k1)))
    lin.insert(gb.B(k1), result.atConstantBias(gb.B(k1)))
    return [
        gtsam.LinearContainerFactor(marginal.at(n), lin) for n in range(marginal.size()) if marginal.at(n) is not None
    ]
