"""Marginals of a solved graph: position and yaw sigmas of keyframes, and the Gaussian marginal on a
set of keys that joins the chunks of a long batch (docs/filters_smoother.md, sections Marginals and
Chunked batch)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from filter.smoother.graph import _GraphBuilder
from lio.geometry import yaw_gradient_body


def _sigmas_from_cov(R: np.ndarray, cov6: np.ndarray) -> tuple[np.ndarray, float]:
    """World-axis position sigmas (m) and yaw sigma (rad) from a Pose3 marginal ``cov6`` over the body
    tangent ``[rot, trans]`` at attitude ``R``: ``diag(R C_pp R^T)`` and ``J C_rr J^T`` with ``J`` the
    yaw gradient of :func:`filter.smoother.factors.network_error_and_jacobians` (NaN where yaw is
    undefined)."""
    P = R @ cov6[3:, 3:] @ R.T
    J = yaw_gradient_body(R)
    yaw_var = float("nan") if J is None else float(J @ cov6[:3, :3] @ J)
    return np.sqrt(np.maximum(np.diag(P), 0.0)), math.sqrt(max(yaw_var, 0.0))


def _batch_marginals(gb: _GraphBuilder, graph, result, ks, p_sig: np.ndarray, yaw_sig: np.ndarray) -> str | None:
    """Position and yaw sigmas of keyframes ``ks`` into ``p_sig`` / ``yaw_sig`` (:func:`_pose_covariances`);
    on failure a note for the status detail (``marginals_failed: <exception class>``), else ``None``."""
    try:
        cov = _pose_covariances(gb, graph, result)
        for k in ks:
            R = result.atPose3(gb.X(k)).rotation().matrix()
            p_sig[k], yaw_sig[k] = _sigmas_from_cov(R, cov(gb.X(k)))
    except Exception as exc:  # noqa: BLE001
        return f"marginals_failed: {exc.__class__.__name__}"
    return None


def _pose_covariances(gb: _GraphBuilder, graph, result):
    """``key -> marginal covariance`` of ``graph`` linearised at ``result``: ``gtsam.Marginals`` (Cholesky),
    or where Cholesky finds the system indeterminate (with the network's Gauss-Markov error a position
    that grows meters uncertain next to the stiff IMU chains) the marginals of a QR-eliminated Bayes
    tree, the inverse of each key's marginal information."""
    gtsam = gb.gtsam
    try:
        return gtsam.Marginals(graph, result).marginalCovariance
    except RuntimeError:
        lin = graph.linearize(result)
        tree = lin.eliminateMultifrontal(gtsam.Ordering.ColamdGaussianFactorGraph(lin), gtsam.EliminateQR)
        return lambda key: np.linalg.inv(tree.marginalFactor(key, gtsam.EliminateQR).information())


def _key_kind(key: int) -> str:
    """``"x"``, ``"v"``, ``"b"`` or ``"n"``: the symbol of a key."""
    import gtsam

    return chr(gtsam.Symbol(key).chr())


def _tangent(lin, values, key: int) -> np.ndarray:
    """The tangent of ``values`` at ``key`` about ``lin`` (gtsam's ``localCoordinates``)."""
    kind = _key_kind(key)
    if kind == "x":
        return lin.atPose3(key).localCoordinates(values.atPose3(key))
    if kind in "vn":
        return values.atVector(key) - lin.atVector(key)
    return values.atConstantBias(key).vector() - lin.atConstantBias(key).vector()


@dataclass
class _Gaussian:
    """A Gaussian factor ``|A d - r|^2`` on the tangents ``d`` of ``keys`` (Pose3 ``[rot, pos]``,
    velocities, biases ``[b_a, b_g]``, the network's Gauss-Markov errors) about the linearisation point
    ``lin`` (gtsam Values)."""

    keys: list[int]
    A: np.ndarray
    r: np.ndarray
    lin: Any  # gtsam.Values

    @property
    def offsets(self) -> np.ndarray:
        return np.cumsum([0] + [3 if _key_kind(k) in "vn" else 6 for k in self.keys])

    def factor(self, gb: _GraphBuilder):
        """As a factor: ``A d - r`` with Jacobian ``A`` at ``d = lin.localCoordinates(values)``, as gtsam's
        ``LinearContainerFactor`` (whose linear factors the Python wrapper builds on at most 3 keys)."""
        A, r, lin, keys, o = self.A, self.r, self.lin, list(self.keys), self.offsets
        blocks = [A[:, o[n] : o[n + 1]] for n in range(len(keys))]

        def error_func(this, values, H):
            if H is not None:
                for n, block in enumerate(blocks):
                    H[n] = block
            return A @ np.concatenate([_tangent(lin, values, key) for key in keys]) - r

        return gb.gtsam.CustomFactor(gb.gtsam.noiseModel.Unit.Create(A.shape[0]), keys, error_func)

    def _project_out(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(I - P) A``, ``(I - P) r`` with ``P`` the projector on ``range(A T)``: the directions ``T``
        (columns in the tangent) marginalised out."""
        U, sv, _ = np.linalg.svd(self.A @ T, full_matrices=False)
        Q = U[:, sv > 1e-9 * np.linalg.norm(self.A, 2)]
        return self.A - Q @ (Q.T @ self.A), self.r - Q @ (Q.T @ self.r)

    def position_free(self) -> _Gaussian:
        """The common translation of the poses marginalised out (``R_k^T t`` in each pose's position rows)."""
        o = self.offsets
        T = np.zeros((self.A.shape[1], 3))
        for n, key in enumerate(self.keys):
            if _key_kind(key) == "x":
                T[o[n] + 3 : o[n] + 6] = self.lin.atPose3(key).rotation().matrix().T
        return _Gaussian(self.keys, *self._project_out(T), self.lin)

    def only(self, keys: list[int]) -> _Gaussian:
        """The marginal on ``keys`` (the others' tangents marginalised out)."""
        o = self.offsets
        drop = [n for n, key in enumerate(self.keys) if key not in keys]
        cols = np.concatenate([np.arange(o[n], o[n + 1]) for n in drop]) if drop else np.zeros(0, dtype=int)
        T = np.zeros((self.A.shape[1], cols.shape[0]))
        T[cols, np.arange(cols.shape[0])] = 1.0
        A, r = self._project_out(T)
        keep = np.setdiff1d(np.arange(self.A.shape[1]), cols)
        return _Gaussian([k for k in self.keys if k in keys], A[:, keep], r, self.lin)

    def tilt_bias_g_sigma(self, key: int, up_b: np.ndarray) -> float:
        """The largest sigma of bias ``key``'s gyro part across the body-frame up ``up_b``: the part that
        tilts a guess (pseudo-inverse of the marginal). Directions it leaves undetermined give inf where
        their tilting gyro part exceeds 0.1: the one of the gyro bias about up (with yaw) mixes a little
        tilt into its eigenvector."""
        A = self.only([key]).A
        lam, U = np.linalg.eigh(A.T @ A)
        ok = lam > 1e-12 * max(lam[-1], 1e-300)
        P = np.eye(3) - np.outer(up_b, up_b)
        if np.any(np.linalg.norm(P @ U[3:6, ~ok], axis=0) > 0.1):
            return math.inf
        cov_gg = ((U[:, ok] / lam[ok]) @ U[:, ok].T)[3:6, 3:6]
        return float(math.sqrt(max(np.linalg.eigvalsh(P @ cov_gg @ P)[-1], 0.0)))


def _marginal_on(gb: _GraphBuilder, graph, result, keys: list[int]) -> _Gaussian:
    """The Gaussian marginal of ``graph`` (linearised at ``result``) on ``keys``: multifrontal Cholesky
    in a COLAMD order with the kept keys last (QR where Cholesky fails), then one factor ``|R d - r|^2``
    with ``R^T R = G``, ``R^T r = g`` from the marginal's information ``(G, g)`` (its null space, e.g.
    a future's position and yaw, left out): the same Gaussian without its constant error, so that the
    summed errors of the chunks stay those of their own factors (docs/filters_smoother.md, section
    Chunked batch)."""
    gtsam = gb.gtsam
    lin_graph = graph.linearize(result)
    last, order = gtsam.KeyVector(), gtsam.Ordering()
    for key in keys:
        last.append(key)
        order.push_back(key)
    full = gtsam.Ordering.ColamdConstrainedLastGaussianFactorGraph(lin_graph, last)
    elim = gtsam.Ordering()
    for n in range(full.size() - len(keys)):
        elim.push_back(full.at(n))
    try:
        marginal = lin_graph.eliminatePartialMultifrontal(elim)[1]
    except RuntimeError:
        marginal = lin_graph.eliminatePartialMultifrontal(elim, gtsam.EliminateQR)[1]
    G, g = marginal.hessian(order)
    lam, U = np.linalg.eigh(0.5 * (G + G.T))
    keep = lam > 1e-12 * max(lam[-1], 1e-300)
    lin = gtsam.Values()
    for key in keys:
        kind = _key_kind(key)
        if kind == "x":
            lin.insert(key, result.atPose3(key))
        elif kind in "vn":
            lin.insert(key, result.atVector(key))
        else:
            lin.insert(key, result.atConstantBias(key))
    A = np.sqrt(lam[keep])[:, None] * U[:, keep].T
    return _Gaussian(list(keys), A, (U[:, keep].T @ g) / np.sqrt(lam[keep]), lin)
