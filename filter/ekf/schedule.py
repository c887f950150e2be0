"""When the updates happen and where their measurements come from: the clone grid (:class:`_Grid`,
:func:`_clone_grid`) and the source calls of an open-loop run (all before the filter runs) or a closed-loop
run (batched as it runs; docs/filters_ekf.md, section Closed-loop network windows). Each answers update ``j``
with ``(z, cov, finite)``: the source's measurement and whether all of it is finite
(:func:`filter.sources.finite_measurements`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from filter.ekf.config import EkfConfig
from filter.ekf.measurement import build_closed_loop_windows
from filter.ekf.state import ErrorStateEkf
from filter.frontend import ImuStream
from filter.sources import MeasurementSource, check_source_output, finite_measurements, window_frame
from lio.data.sequence import Sequence
from lio.data.windows import WindowSamples, orientations_at
from lio.errors import LioError

#: Open loop: windows per source call (one network batch; bounds the memory of the windows in flight).
SOURCE_BATCH = 1024
#: Closed loop: subtract the current bias estimates from the window samples, so that the network sees
#: the IMU as the filter corrects it (TLIO does not: False reproduces TLIO's windows).
WINDOW_SUBTRACT_BIAS = True


@dataclass
class _Grid:
    """Clone ``j`` of a run sits at IMU sample ``k_int[j]``; a measurement spans ``W`` samples = ``nw``
    clone intervals; the ring has ``nw + 1`` slots."""

    k_int: np.ndarray
    W: int
    nw: int

    @property
    def n_slots(self) -> int:
        return self.nw + 1


def _clone_grid(imu: ImuStream, k0: int, cfg: EkfConfig) -> tuple[int, _Grid]:
    """Samples per clone interval and the clone grid from ``k0``; the rates must divide."""
    s_f = imu.imu_rate_hz / cfg.update_rate_hz
    s = int(round(s_f))
    if s < 1 or abs(s_f - s) > 1e-6:
        raise LioError(
            f"update rate {cfg.update_rate_hz:g} Hz must divide the IMU rate {imu.imu_rate_hz:g} Hz",
            field="update_rate_hz",
        )
    W_f = cfg.window_s * imu.imu_rate_hz
    W = int(round(W_f))
    if abs(W_f - W) > 1e-6 or W % s:
        raise LioError(f"window {cfg.window_s:g} s must be a whole number of clone intervals", field="window_s")
    n_int = (len(imu) - 1 - k0) // s
    if n_int < 1:
        raise LioError("sequence shorter than one clone interval after initialisation")
    return s, _Grid(k0 + s * np.arange(n_int + 1), W, W // s)


class _OpenLoopMeasurements:
    """All measurements requested before the filter runs, :data:`SOURCE_BATCH` per call; windows cut as in
    training from a given orientation (``open_loop_orientation``: ground truth or the device's)."""

    def __init__(self, seq: Sequence, imu: ImuStream, grid: _Grid, source: MeasurementSource, cfg: EkfConfig) -> None:
        n_int = grid.k_int.shape[0] - 1
        js = np.arange(grid.nw, n_int + 1)
        ki = grid.k_int[js - grid.nw]
        jv = js[imu.gap_samples(ki, ki + grid.W) == 0]
        self.z = np.full((n_int + 1, 3), np.nan)
        self.cov = np.full((n_int + 1, 3, 3), np.nan)
        self.calls = 0
        needs_imu = source.needs_imu
        if needs_imu and jv.size:
            rot = orientations_at(seq, imu.t_s, cfg.open_loop_orientation)
            samples = WindowSamples.of(rot, imu.gyro_rad_s, imu.acc_m_s2, window_frame(source))
        for b0 in range(0, jv.shape[0], SOURCE_BATCH):
            jb = jv[b0 : b0 + SOURCE_BATCH]
            kb = grid.k_int[jb - grid.nw]
            wins = samples.windows(kb, grid.W) if needs_imu else None
            z, cov = check_source_output(source(imu.t_s[kb], imu.t_s[kb + grid.W], wins), jb.shape[0])
            self.calls += 1
            self.z[jb], self.cov[jb] = z, cov
        self.finite = finite_measurements(self.z, self.cov)

    def __call__(self, j: int, ekf: ErrorStateEkf) -> tuple[np.ndarray, np.ndarray, bool]:
        return self.z[j], self.cov[j], bool(self.finite[j])


class _ClosedLoopMeasurements:
    """Measurements requested as the filter runs; windows from the filter's own clones and biases,
    ``batch`` consecutive updates per source call. The window of update ``j`` needs only clone
    ``i = j - nw``, so the windows of updates ``j .. j + batch - 1`` can be built when ``j`` is due (each
    from its clone as estimated now and the current biases): still causal."""

    def __init__(self, imu: ImuStream, grid: _Grid, source: MeasurementSource, cfg: EkfConfig) -> None:
        self.imu, self.grid, self.source = imu, grid, source
        self.needs_imu = source.needs_imu
        self.batch = min(cfg.closed_loop_batch, grid.n_slots) if self.needs_imu else 1
        self.subtract_bias = WINDOW_SUBTRACT_BIAS
        self.j0, self.z, self.cov = -1, np.zeros((0, 3)), np.zeros((0, 3, 3))
        self.finite = np.zeros(0, dtype=bool)
        self.calls = 0

    def __call__(self, j: int, ekf: ErrorStateEkf) -> tuple[np.ndarray, np.ndarray, bool]:
        if not self.j0 <= j < self.j0 + self.z.shape[0]:
            self._request(j, ekf)
        b = j - self.j0
        return self.z[b], self.cov[b], bool(self.finite[b])

    def _request(self, j: int, ekf: ErrorStateEkf) -> None:
        g, imu = self.grid, self.imu
        jj = np.arange(j, min(j + self.batch, g.k_int.shape[0]))
        ka = g.k_int[jj] - g.W
        wins = None
        if self.needs_imu:  # each window from its clone i (all exist now) and the current biases
            wins = build_closed_loop_windows(
                imu.gyro_rad_s,
                imu.acc_m_s2,
                imu.omega_int,
                imu.dt_s,
                ka,
                g.W,
                ekf.clone_R[(jj - g.nw) % g.n_slots],
                ekf.b_g,
                ekf.b_a,
                self.subtract_bias,
                ekf.scale,
                window_frame(self.source),
            )
            wins[imu.gap_samples(ka, ka + g.W) > 0] = 0.0  # windows touching a gap are never used
        self.z, self.cov = check_source_output(self.source(imu.t_s[ka], imu.t_s[ka + g.W], wins), jj.shape[0])
        self.finite = finite_measurements(self.z, self.cov)
        self.calls += 1
        self.j0 = j
