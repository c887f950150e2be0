"""The run's logs: per-clone states and per-update rows, and their conversion to an :class:`EkfResult`
in ordinary additive errors (docs/filters_ekf.md, section Reported covariances)."""

from __future__ import annotations

import numpy as np

from filter.ekf.config import EkfConfig
from filter.ekf.result import EkfResult, Outcome, UpdateLog
from filter.ekf.state import ErrorStateEkf
from lio.geometry import Rotation, normalize_quat_xyzw, skew, yaw_gradient_world
from lio.status import RunStatus


class _Log:
    """Per-clone states and per-update rows, turned into an :class:`EkfResult` at the end."""

    def __init__(self, n_rows: int, n_updates: int, full_cov: bool, ne: int = 15) -> None:
        self.t, self.R = np.empty(n_rows), np.empty((n_rows, 3, 3))
        self.p, self.v = np.empty((n_rows, 3)), np.empty((n_rows, 3))
        self.c = np.empty((n_rows, ne - 9))
        self.d, self.nav = np.empty((n_rows, ne)), np.empty((n_rows, 9, 9))
        self.full = np.empty((n_rows, 15, 15)) if full_cov else None
        self.rows = 0
        self.u_t, self.u_ti = np.empty(n_updates), np.empty(n_updates)
        self.u_z, self.u_h = np.full((n_updates, 3), np.nan), np.full((n_updates, 3), np.nan)
        self.u_S, self.u_R = np.full((n_updates, 3, 3), np.nan), np.full((n_updates, 3, 3), np.nan)
        self.u_nis = np.full(n_updates, np.nan)
        self.u_out = np.zeros(n_updates, dtype=np.int8)
        self.updates = 0

    def state(self, t_s: float, ekf: ErrorStateEkf) -> None:
        k = self.rows
        self.t[k], self.R[k], self.p[k], self.v[k] = t_s, ekf.R, ekf.p, ekf.v
        self.c[k] = ekf.c
        self.d[k] = np.diagonal(ekf.P)[: ekf.ne]
        self.nav[k] = ekf.P[0:9, 0:9]
        if self.full is not None:
            self.full[k] = ekf.P[:15, :15]
        self.rows += 1

    def new_update(self, t_j_s: float, t_i_s: float) -> int:
        u = self.updates
        self.u_t[u], self.u_ti[u] = t_j_s, t_i_s
        self.updates += 1
        return u

    def update_log(self) -> UpdateLog:
        u = self.updates
        out = self.u_out[:u].copy()
        return UpdateLog(
            t_s=self.u_t[:u].copy(),
            t_i_s=self.u_ti[:u].copy(),
            z=self.u_z[:u].copy(),
            h=self.u_h[:u].copy(),
            innovation=self.u_z[:u] - self.u_h[:u],
            S=self.u_S[:u].copy(),
            R=self.u_R[:u].copy(),
            nis=self.u_nis[:u].copy(),
            accepted=out == Outcome.ACCEPTED,
            outcome=out,
        )

    def covariances(self) -> dict[str, np.ndarray]:
        """Additive (physical) covariances of the logged rows: ``dv = xi_v - [v]x dtheta``,
        ``dp = xi_p - [p]x dtheta``; the yaw variance ``h_psi^T C_theta h_psi`` (TLIO's ``H_psi``)."""
        K = self.rows
        Tinv = np.zeros((K, 9, 9))
        Tinv[:, range(9), range(9)] = 1.0
        Tinv[:, 3:6, 0:3] = -skew(self.v[:K])
        Tinv[:, 6:9, 0:3] = -skew(self.p[:K])
        Cnav = Tinv @ self.nav[:K] @ np.swapaxes(Tinv, 1, 2)
        Ct = Cnav[:, 0:3, 0:3]
        hpsi = yaw_gradient_world(self.R[:K])
        full = None
        if self.full is not None:
            T15 = np.broadcast_to(np.eye(15), (K, 15, 15)).copy()
            T15[:, 0:9, 0:9] = Tinv
            full = T15 @ self.full[:K] @ np.swapaxes(T15, 1, 2)
        d = self.d[:K].copy()
        d[:, 0:9] = np.einsum("kii->ki", Cnav)
        return {"nav": Cnav, "var_yaw": np.einsum("ki,kij,kj->k", hpsi, Ct, hpsi), "full": full, "diag": d}

    def result(
        self, status: RunStatus, counters: dict[str, int], init_info: dict, cfg: EkfConfig, wall_s: float
    ) -> EkfResult:
        K = self.rows
        c = self.covariances()
        sq = np.sqrt(np.maximum(c["diag"], 0.0))
        Cnav = c["nav"]
        cal = self.c[:K]
        scaled = cal.shape[1] == 12
        return EkfResult(
            t_s=self.t[:K].copy(),
            p_w_m=self.p[:K].copy(),
            v_w_m_s=self.v[:K].copy(),
            q_wb_xyzw=normalize_quat_xyzw(Rotation.from_matrix(self.R[:K]).as_quat()),
            b_g_rad_s=cal[:, 0:3].copy(),
            b_a_m_s2=cal[:, 3:6].copy(),
            sigma_p_m=sq[:, 6:9],
            sigma_yaw_rad=np.sqrt(np.maximum(c["var_yaw"], 0.0)),
            sigma_v_m_s=sq[:, 3:6],
            sigma_theta_rad=sq[:, 0:3],
            sigma_b_g_rad_s=sq[:, 9:12],
            sigma_b_a_m_s2=sq[:, 12:15],
            cov_p_m2=Cnav[:, 6:9, 6:9].copy(),
            cov_theta_rad2=Cnav[:, 0:3, 0:3].copy(),
            cov_v_m2_s2=Cnav[:, 3:6, 3:6].copy(),
            cov15=c["full"],
            updates=self.update_log(),
            status=status,
            counters=counters,
            init=init_info,
            config=cfg,
            wall_s=wall_s,
            scale_g=cal[:, 6:9].copy() if scaled else None,
            scale_a=cal[:, 9:12].copy() if scaled else None,
            sigma_scale_g=sq[:, 15:18] if scaled else None,
            sigma_scale_a=sq[:, 18:21] if scaled else None,
        )
