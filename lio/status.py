"""How an estimator run ended: a :class:`Status` and its detail (:class:`RunStatus`).

The estimators build a :class:`RunStatus` where the outcome is decided (the EKF's divergence checks,
the smoother's optimiser, a source that raised). Text exists only at the JSON boundary: ``str()`` gives
the ``status`` field of ``metrics.json`` / ``summary.json`` (``"ok"``, ``"max_iterations"``,
``"diverged at t=12.30 s: reason"``, ``"optimizer_failed: ..."``, ``"source_error: ..."``,
``"implausible: ..."``), and
:meth:`RunStatus.from_text` reads such a record back.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Status(enum.Enum):
    """How an estimator run ended (the value is the status text's leading word)."""

    OK = "ok"
    MAX_ITERATIONS = "max_iterations"  # the optimiser stopped before converging: not an estimate to average
    DIVERGED = "diverged"  # the filter stopped, or a plausibility check failed; what was estimated is returned
    OPTIMIZER_FAILED = "optimizer_failed"
    SOURCE_ERROR = "source_error"  # the measurement source raised; no measurements were used
    IMPLAUSIBLE = "implausible"  # input or estimate outside the network's motion envelope (lio.envelope)
    FAILED = "failed"  # any other failure (the whole text is the detail)

    @property
    def usable(self) -> bool:
        """Whether the trajectory is an estimate of the whole sequence to score and average (only ``OK``)."""
        return self is Status.OK


#: What separates the leading word from the detail in the status text.
_SEP = {
    Status.OK: "; ",
    Status.MAX_ITERATIONS: "; ",
    Status.DIVERGED: " ",
    Status.OPTIMIZER_FAILED: ": ",
    Status.SOURCE_ERROR: ": ",
    Status.IMPLAUSIBLE: ": ",
}


@dataclass(frozen=True)
class RunStatus:
    """A :class:`Status` and its detail (``"at t=12.30 s: NIS above ..."``, ``"marginals_failed: ..."``)."""

    status: Status
    detail: str = ""

    @classmethod
    def from_text(cls, text: str) -> RunStatus:
        """Parse a status text read from JSON; ``str()`` of the result gives ``text`` back."""
        for status, sep in _SEP.items():
            if text == status.value:
                return cls(status)
            if text.startswith(status.value + sep):
                return cls(status, text[len(status.value) + len(sep) :])
        return cls(Status.FAILED, text)

    @property
    def usable(self) -> bool:
        return self.status.usable

    def with_note(self, note: str) -> RunStatus:
        """The same status with ``note`` appended to the detail (``"; "`` between notes)."""
        return RunStatus(self.status, f"{self.detail}; {note}" if self.detail else note)

    def __str__(self) -> str:
        if self.status is Status.FAILED:
            return self.detail or Status.FAILED.value
        return self.status.value + (_SEP[self.status] + self.detail if self.detail else "")


OK = RunStatus(Status.OK)
