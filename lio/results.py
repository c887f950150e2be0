"""Typed estimator results: one estimator's output on a sequence, and one method's errors over a split.

A run's outcome is a :class:`lio.status.RunStatus`, built by the estimator; its text appears only in JSON.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lio.status import RunStatus
from lio.trajectory import Trajectory


@dataclass
class EstimatorResult:
    """One estimator's output on a sequence.

    ``diagnostics`` is the estimator's own result (``EkfResult``, ``SmootherResult``,
    ``NetworkOnlyResult``, ``VelocityRtsResult``); ``counters`` its event counts (measurements used,
    skipped as non-finite or with a bad covariance, ...); ``status`` the estimator's own.
    """

    name: str
    trajectory: Trajectory
    status: RunStatus
    wall_s: float
    diagnostics: Any = None
    counters: dict[str, int] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """Name, status text, usability, run time, pose count and counters (no arrays)."""
        return {
            "name": self.name,
            "status": str(self.status),
            "usable": self.status.usable,
            "wall_s": round(self.wall_s, 3),
            "poses": len(self.trajectory),
            "counters": {k: int(v) for k, v in self.counters.items()},
        }


@dataclass(frozen=True)
class NormalisedErrors:
    """One method's errors over a split, length-normalised (``m_bar = sum_i m_i / sum_j L_j``, plain ratios)
    over the sequences where it ran to a usable end; ``failed`` names the others (excluded: one diverged
    run must not dominate, or hide in, an average). NaN when every run failed."""

    ate_norm: float
    rte_norm: float
    ale_norm: float
    failed: tuple[str, ...] = ()

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NormalisedErrors:
        return cls(float(d["ate_norm"]), float(d["rte_norm"]), float(d["ale_norm"]), tuple(d.get("failed", ())))

    def to_json(self) -> dict[str, Any]:
        """The three ratios, and ``failed`` when a run failed."""
        out: dict[str, Any] = {"ate_norm": self.ate_norm, "rte_norm": self.rte_norm, "ale_norm": self.ale_norm}
        if self.failed:
            out["failed"] = list(self.failed)
        return out
