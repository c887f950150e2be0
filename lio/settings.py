"""The estimators' settings of ``--config`` (top floor: they name the filter's config types).

* :data:`SETTINGS_KEYS`: the top-level keys of the YAML;
* :class:`FilterSettings`: the typed settings, one field per section;
* :func:`load_filter_settings`: defaults or a YAML file -> :class:`FilterSettings`, the oracle's defaults applied.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from lio.calibration import NetworkCalibration
from lio.data.windows import OrientationSource
from lio.errors import LioError

#: The top-level keys of the ``--config`` YAML.
SETTINGS_KEYS = ("ekf", "smoother", "velocity_rts", "network_orientation_source", "network_calibration")


@dataclass(frozen=True)
class FilterSettings:
    """``lio filter --config``: the estimators' settings (YAML sections ``ekf``, ``smoother``, ``velocity_rts``,
    ``network_calibration``; the key ``network_orientation_source``)."""

    ekf: Any = None  # filter.ekf.EkfConfig
    smoother: Any = None  # filter.smoother.SmootherConfig
    network_orientation_source: OrientationSource = "gt"  # windows of the network-only estimators: "gt" or "device"
    velocity_rts: Any = None  # filter.velocity_rts.VelocityRtsConfig (network_rts)
    network_calibration: NetworkCalibration = field(default_factory=NetworkCalibration)  # every network estimator


def load_filter_settings(path: Path | None, *, oracle: bool) -> FilterSettings:
    """Defaults, or a YAML file with optional ``ekf:``/``smoother:``/``velocity_rts:`` mappings of config fields,
    ``network_calibration:`` (:class:`lio.calibration.NetworkCalibration`, as ``lio calibrate`` writes it) and
    ``network_orientation_source``.

    With the oracle (independent white noise per measurement) the measurement covariance is used
    as reported (``meas_cov_scale = 1``) and the EKF runs open loop (all oracle calls batched; the
    oracle ignores the windows) unless the file says otherwise; with a network the EKF keeps TLIO's
    x10 for overlapping, correlated windows and builds each window from its own state (closed loop).
    """
    from dataclasses import replace as dc_replace

    from filter.ekf import EkfConfig
    from filter.smoother import SmootherConfig
    from filter.velocity_rts import VelocityRtsConfig
    from lio.config import from_dict, load_yaml

    doc = load_yaml(path) if path is not None else {}
    unknown = set(doc) - set(SETTINGS_KEYS)
    if unknown:
        raise LioError(f"unknown key (known: {', '.join(SETTINGS_KEYS)})", path=path, field=sorted(unknown)[0])
    ekf = from_dict(EkfConfig, doc.get("ekf") or {}, where="ekf", path=path)
    smoother = from_dict(SmootherConfig, doc.get("smoother") or {}, where="smoother", path=path)
    velocity_rts = from_dict(VelocityRtsConfig, doc.get("velocity_rts") or {}, where="velocity_rts", path=path)
    calibration = from_dict(
        NetworkCalibration, doc.get("network_calibration") or {}, where="network_calibration", path=path
    )
    if oracle and "meas_cov_scale" not in (doc.get("ekf") or {}):
        ekf = dc_replace(ekf, meas_cov_scale=1.0)
    if oracle and "loop" not in (doc.get("ekf") or {}):
        # the oracle ignores the windows: batching its calls up front gives the same estimate, faster
        ekf = dc_replace(ekf, loop="open")
    src = doc.get("network_orientation_source", "gt")
    if src not in ("gt", "device"):
        raise LioError(f"must be 'gt' or 'device', got {src!r}", path=path, field="network_orientation_source")
    return FilterSettings(ekf, smoother, cast(OrientationSource, src), velocity_rts, calibration)
