"""Run statuses (lio.status), typed results (lio.results) and the estimator registry (lio.estimators)."""

from __future__ import annotations

import numpy as np
import pytest

from lio.data.simulator import simulate_sequence
from lio.results import EstimatorResult
from lio.status import OK, RunStatus, Status
from lio.trajectory import Trajectory


@pytest.mark.parametrize(
    "text, status, detail, usable",
    [
        ("ok", Status.OK, "", True),
        ("max_iterations", Status.MAX_ITERATIONS, "", False),
        ("ok; marginals_failed: RuntimeError", Status.OK, "marginals_failed: RuntimeError", True),
        (
            "diverged at t=12.30 s: NIS above 50 for 5 updates in a row",
            Status.DIVERGED,
            "at t=12.30 s: NIS above 50 for 5 updates in a row",
            False,
        ),
        (
            "optimizer_failed: IndeterminantLinearSystemException: near x42",
            Status.OPTIMIZER_FAILED,
            "IndeterminantLinearSystemException: near x42",
            False,
        ),
        ("source_error: ValueError: bad shape", Status.SOURCE_ERROR, "ValueError: bad shape", False),
        ("something new", Status.FAILED, "something new", False),
    ],
)
def test_status_text_round_trips(text, status, detail, usable):
    s = RunStatus.from_text(text)
    assert (s.status, s.detail, s.usable) == (status, detail, usable)
    assert str(s) == text


def test_status_notes_append_to_the_detail():
    assert str(OK.with_note("marginals_failed: A").with_note("marginals_failed: B")) == (
        "ok; marginals_failed: A; marginals_failed: B"
    )
    stopped = RunStatus(Status.MAX_ITERATIONS).with_note("marginals_failed: A")
    assert str(stopped) == "max_iterations; marginals_failed: A" and not stopped.usable


def test_estimator_result_serialises_its_status_as_text():
    traj = Trajectory(np.arange(3.0), np.zeros((3, 3)))
    status = RunStatus(Status.DIVERGED, "at t=1.00 s: |v| too large")
    r = EstimatorResult("ekf", traj, status, 0.12345, counters={"meas_used": 4})
    assert not r.status.usable
    assert r.to_json() == {
        "name": "ekf",
        "status": "diverged at t=1.00 s: |v| too large",
        "usable": False,
        "wall_s": 0.123,
        "poses": 3,
        "counters": {"meas_used": 4},
    }


def test_methods_are_the_registry():
    from lio.estimators import ESTIMATORS
    from lio.pipeline import METHODS, NETWORK_METHODS

    assert (
        METHODS
        == (
            "network",
            "network_rts",
            "ekf",
            "network_ekf_att",
            "smoother",
            "smoother_fixed_lag",
            "motionless",
            "imu_only",
        )
        == tuple(ESTIMATORS)
    )
    assert NETWORK_METHODS == ("network", "network_rts", "network_ekf_att")
    assert all(ESTIMATORS[m].name == m for m in METHODS)


def test_run_methods_dispatches_through_the_registry(tmp_path, monkeypatch):
    """An estimator added to the registry runs through run_methods with no other change."""
    from dataclasses import dataclass

    from lio import estimators
    from lio.data.sequence import write_sequence
    from lio.data.simulator import simulate_sequence
    from lio.pipeline import run_methods, score_runs

    @dataclass(frozen=True)
    class Truth:
        name: str = "truth"
        needs_network = False
        settings_section = None

        def run(self, ctx):
            gt = ctx.seq.gt
            return EstimatorResult(self.name, Trajectory(gt.t_s, gt.p_w_m, gt.q_wb_xyzw), OK, 0.0)

    monkeypatch.setitem(estimators.ESTIMATORS, "truth", Truth())
    monkeypatch.setattr("lio.pipeline.METHODS", tuple(estimators.ESTIMATORS))
    seq = simulate_sequence("s", 10.0, seed=3)
    f = write_sequence(seq, tmp_path / "s.h5")
    runs = run_methods(f, seq, ["truth"], oracle_sigma_m_s=0.1, log=lambda m: None)
    assert score_runs(seq, runs)["methods"]["truth"]["ate_m"] == pytest.approx(0.0, abs=1e-9)


def test_the_length_normaliser_is_the_ground_truths_alone():
    """A method's scores and the sequence's length do not depend on which other methods are scored beside it:
    the length is the ground truth's whole path (a half-span estimate beside does not shorten it)."""
    from lio.metrics import path_length_m
    from lio.pipeline import score_runs

    seq = simulate_sequence("s", 20.0, seed=4)
    gt = seq.gt
    full = EstimatorResult("full", Trajectory(gt.t_s, gt.p_w_m + 0.1, gt.q_wb_xyzw), OK, 0.0)
    k = len(gt.t_s) * 3 // 4
    part = EstimatorResult("part", Trajectory(gt.t_s[:k], gt.p_w_m[:k], gt.q_wb_xyzw[:k]), OK, 0.0)
    alone = score_runs(seq, {"part": part})
    both = score_runs(seq, {"full": full, "part": part})
    assert alone["methods"]["part"] == both["methods"]["part"]
    assert alone["length_m"] == both["length_m"] == pytest.approx(path_length_m(gt.t_s, gt.p_w_m), rel=1e-12)
    assert alone["duration_s"] == pytest.approx(gt.t_s[-1] - gt.t_s[0])
