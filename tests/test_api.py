"""lio.api: estimate and score one recording, as the README shows, against the simulator's exact truth."""

from __future__ import annotations

import numpy as np
import pytest

from lio.api import estimate, read_sequence, score
from lio.data.simulator import simulate_dataset
from lio.errors import LioError


@pytest.fixture(scope="module")
def sim_file(tmp_path_factory):
    data = simulate_dataset(tmp_path_factory.mktemp("api") / "sim", n_sequences=3, duration_s=20.0, seed=11)
    return sorted(data.glob("*.h5"))[0]


def test_oracle_estimates_follow_the_truth_and_score_it(sim_file):
    seq = read_sequence(sim_file)
    runs = estimate(seq, oracle_sigma_m_s=0.05, methods=("ekf", "smoother"))
    assert set(runs) == {"ekf", "smoother"}
    metrics = score(seq, runs)
    length = metrics["length_m"]
    for name, run in runs.items():
        assert run.status.usable, (name, run.status)
        assert metrics["methods"][name]["ate_m"] < 0.05 * length, (name, metrics["methods"][name])
        t, p = run.trajectory.t_s, run.trajectory.p_w_m
        gt = np.column_stack([np.interp(t, seq.gt.t_s, seq.gt.p_w_m[:, k]) for k in range(3)])
        rmse = float(np.sqrt(np.mean(np.sum((p - gt) ** 2, axis=1))))
        assert rmse == pytest.approx(metrics["methods"][name]["ate_m"], rel=0.05)  # score is the ATE of the run


def test_a_pretrained_model_by_name_with_its_own_filter_settings(sim_file):
    runs = estimate(sim_file, model="sim", methods=("network", "ekf"))  # a path works as well as a Sequence
    assert all(r.status.usable for r in runs.values())
    assert len(runs["ekf"].trajectory) > 10


def test_exactly_one_source():
    with pytest.raises(LioError, match="exactly one"):
        estimate("missing.h5", model="sim", oracle_sigma_m_s=0.1)
    with pytest.raises(LioError, match="exactly one"):
        estimate("missing.h5")
