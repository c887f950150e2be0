"""Typed estimator results: a status with its detail, and one estimator's output on a sequence.

Estimators report their outcome as text (``"ok"``, ``"max_iterations"``, ``"diverged at t=12.30 s:
reason"``, ``"optimizer_failed: ..."``, ``"source_error: ..."``); :class:`RunStatus` parses that text
into a :class:`Status` and a detail and prints it back unchanged, so ``metrics.json`` keeps the text.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

from lio.trajectory import Trajectory


class Status(enum.Enum):
    """How an estimator run ended (the value is the status text's leading word)."""

    OK = "ok"
    MAX_ITERATIONS = "max_iterations"  # the optimizer stopped before converging: not an estimate to average
    DIVERGED = "diverged"  # the filter stopped; what was estimated before is returned
    OPTIMIZER_FAILED = "optimizer_failed"
    SOURCE_ERROR = "source_error"  # the measurement source raised; no measurements were used
    FAILED = "failed"  # any other failure (the whole text is the detail)

    @property
    def usable(self) -> bool:
        """Whether the trajectory is an estimate of the whole sequence to score and average: a
        non-converged optimisation is not (EuRoC V1_01's smoother once stopped at 50 LM steps, 102 m
        off a 58 m flight, with the network factors fitted to windows cut on a drifted attitude)."""
        return self is Status.OK


#: What separates the leading word from the detail in the status text.
_SEP = {
    Status.OK: "; ",
    Status.MAX_ITERATIONS: "; ",
    Status.DIVERGED: " ",
    Status.OPTIMIZER_FAILED: ": ",
    Status.SOURCE_ERROR: ": ",
}


@dataclass(frozen=True)
class RunStatus:
    """A :class:`Status` and its detail (``"at t=12.30 s: NIS above ..."``, ``"marginals_failed: ..."``)."""

    status: Status
    detail: str = ""

    @classmethod
    def from_text(cls, text: str) -> RunStatus:
        """Parse an estimator's status text; ``str()`` of the result gives ``text`` back."""
        for status, sep in _SEP.items():
            if text == status.value:
                return cls(status)
            if text.startswith(status.value + sep):
                return cls(status, text[len(status.value) + len(sep) :])
        return cls(Status.FAILED, text)

    @property
    def usable(self) -> bool:
        return self.status.usable

    def __str__(self) -> str:
        if self.status is Status.FAILED:
            return self.detail or Status.FAILED.value
        return self.status.value + (_SEP[self.status] + self.detail if self.detail else "")


OK = RunStatus(Status.OK)


@dataclass
class EstimatorResult:
    """One estimator's output on a sequence.

    ``diagnostics`` is the estimator's own result (``EkfResult``, ``SmootherResult``,
    ``NetworkOnlyResult``, ``VelocityRtsResult``); ``counters`` its event counts (measurements used,
    skipped as non-finite or with a bad covariance, ...). A ``status`` given as text or a bare
    :class:`Status` is converted to a :class:`RunStatus`.
    """

    name: str
    trajectory: Trajectory
    status: RunStatus
    wall_s: float
    diagnostics: Any = None
    counters: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.status, str):
            self.status = RunStatus.from_text(self.status)
        elif isinstance(self.status, Status):
            self.status = RunStatus(self.status)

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
