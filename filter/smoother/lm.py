"""Levenberg-Marquardt over a gtsam graph, driven from Python (docs/filters_smoother.md, section
Levenberg-Marquardt), and its outcome as a :class:`~lio.status.RunStatus`."""

from __future__ import annotations

import math

import numpy as np

from filter.smoother.config import SmootherConfig
from lio.status import OK, RunStatus, Status

#: The first damping (gtsam's ``lambdaInitial``, whose default it is): small, close to a Gauss-Newton step.
LAMBDA_INITIAL = 1e-5
#: Lower bound of the damping (gtsam's ``lambdaLowerBound``): a success divides lambda by 10 down to this,
#: no further. Lower, a long chunk's steps overshoot (each try costs a solve); higher, the weakly
#: constrained directions converge slowly.
LAMBDA_MIN = 1e-6
#: Converged when an accepted step lowers the error by less than this fraction of it (gtsam's
#: ``relativeErrorTol``) ...
RELATIVE_ERROR_TOL = 1e-5
#: ... or by less than this (gtsam's ``absoluteErrorTol``; the error is ``0.5 sum |whitened residual|^2``).
ABSOLUTE_ERROR_TOL = 1e-5
#: The statuses of an LM run that hold a solution: converged, or stopped at ``max_iterations``.
SOLVED = frozenset({Status.OK, Status.MAX_ITERATIONS})


def _levenberg_marquardt(
    graph,
    values,
    key_dims,
    cfg: SmootherConfig,
    keep_damping: bool = False,
    *,
    relative_error_tol: float | None = None,
    absolute_error_tol: float | None = None,
    lambda_initial: float | None = None,
    lambda_min: float | None = None,
):
    """Levenberg-Marquardt on ``graph`` from ``values``: ``(values, error, iterations, converged, used_qr)``.

    Minimises gtsam's error ``0.5 sum |whitened residual|^2``; each step solves the linearised graph plus
    the damping ``lambda I`` on every variable of ``key_dims`` (Cholesky, QR where it is indeterminate).
    Driven from Python because gtsam's own optimiser copies its Values into every Python CustomFactor
    call. At most ``cfg.max_iterations``; lambda from :data:`LAMBDA_INITIAL`, x10 on a rejected step, /10
    on an accepted one down to :data:`LAMBDA_MIN` (``keep_damping``: not after an iteration that had to
    raise it); converged as gtsam's, on a relative or absolute error decrease below the tolerances
    (:data:`RELATIVE_ERROR_TOL`, :data:`ABSOLUTE_ERROR_TOL`; docs/filters_smoother.md, section
    Levenberg-Marquardt). The keywords replace the module's constants (``None``: the constant).
    """
    import gtsam

    rel_tol = RELATIVE_ERROR_TOL if relative_error_tol is None else relative_error_tol
    abs_tol = ABSOLUTE_ERROR_TOL if absolute_error_tol is None else absolute_error_tol
    lam_min = LAMBDA_MIN if lambda_min is None else lambda_min
    lam0 = LAMBDA_INITIAL if lambda_initial is None else lambda_initial

    ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    unit = {d: gtsam.noiseModel.Unit.Create(d) for d in {d for _, d in key_dims}}
    eye = {d: np.eye(d) for d in unit}
    zeros = {d: np.zeros(d) for d in unit}
    err = float(graph.error(values))
    if not np.isfinite(err):
        raise RuntimeError(f"initial error is {err}")
    lam, used_qr, converged, iterations = max(lam0, lam_min), False, False, 0
    while iterations < cfg.max_iterations and not converged:
        lin = graph.linearize(values)
        accepted = raised = False
        while lam <= 1e10:
            damped = gtsam.GaussianFactorGraph()
            damped.push_back(lin)
            sq = math.sqrt(lam)
            for key, d in key_dims:
                damped.add(gtsam.JacobianFactor(key, sq * eye[d], zeros[d], unit[d]))
            try:
                delta = damped.optimize(ordering)
            except RuntimeError:
                try:
                    delta = damped.optimize(ordering, gtsam.EliminateQR)
                    used_qr = True
                except RuntimeError:
                    lam, raised = lam * 10.0, True
                    continue
            new_values = values.retract(delta)
            new_err = float(graph.error(new_values))
            if np.isfinite(new_err) and new_err <= err:
                decrease = err - new_err
                values, accepted = new_values, True
                converged = decrease <= rel_tol * err or decrease <= abs_tol
                err = new_err
                lam = lam if keep_damping and raised else max(lam / 10.0, lam_min)
                break
            lam, raised = lam * 10.0, True
        iterations += 1
        if not accepted:  # no damping gives a decrease: at a minimum (to numerical precision)
            converged = True
    return values, err, iterations, converged, used_qr


def _optimize(
    graph,
    values,
    key_dims,
    cfg: SmootherConfig,
    counters: dict[str, int],
    keep_damping: bool = False,
    relative_error_tol: float | None = None,
):
    """LM (:func:`_levenberg_marquardt`, ``relative_error_tol`` passed on) with failures as a status:
    ``(result, final_error, initial_error, iterations, status)``, ``status`` ``OK``, ``MAX_ITERATIONS`` or
    ``OPTIMIZER_FAILED`` (then ``result`` is ``values``)."""
    try:
        initial_error = float(graph.error(values))
    except Exception:  # noqa: BLE001
        initial_error = float("nan")
    try:
        result, final_error, iterations, converged, used_qr = _levenberg_marquardt(
            graph, values, key_dims, cfg, keep_damping, relative_error_tol=relative_error_tol
        )
        counters["lm_qr_fallback"] = max(counters.get("lm_qr_fallback", 0), int(used_qr))
        return result, final_error, initial_error, iterations, OK if converged else RunStatus(Status.MAX_ITERATIONS)
    except Exception as exc:  # noqa: BLE001 - IndeterminantLinearSystemException etc.
        counters["lm_qr_fallback"] = 1
        status = RunStatus(Status.OPTIMIZER_FAILED, f"{exc.__class__.__name__}: {_first_line(exc)}")
        return values, initial_error, initial_error, 0, status


def _first_line(exc: Exception) -> str:
    """The first line of the message of ``exc`` (gtsam's messages run over several lines)."""
    s = str(exc).strip()
    return s.splitlines()[0] if s else ""
