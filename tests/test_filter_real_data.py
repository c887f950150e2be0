"""The EKF and the smoother on REAL recordings with the oracle: EuRoC MAV and PyShoe foot-mounted trials.

The data lives outside the repository, in ``../shared/data`` relative to the repo root (see its
README); every test skips when it is absent. Nothing is copied: sources are linked into
``tmp_path`` folders and the converted sequences go there too.

Source: the oracle, ground-truth 1 s mean velocity + N(0, 0.1^2) m/s per axis. ``PairedOracle``
ties each noise draw to the request (its start time on a 0.05 s grid), so the EKF and the smoother
see the SAME noisy measurement for the same window: "smoother <= EKF" is then a paired
comparison, not two noise draws (ATE moves by up to 2x between oracle seeds on these sequences).
The EKF runs with ``update_rate_hz = 10`` so that both estimators get the same measurements (the
smoother's default: keyframes and measurements every 0.1 s; the EKF's default 20 Hz would give it
twice as many independent oracle draws).

IMU noise: EuRoC ``euroc_adis16448`` (Kalibr densities of its ADIS16448). PyShoe ``consumer``:
the rest of these trials measures a white gyro density of 5.0-6.0e-4 rad/s/sqrtHz and an
accelerometer density of 1.2-1.8e-3 m/s^2/sqrtHz (200 Hz, first 1.8 s); ``consumer`` (4e-4, 5e-3)
is the nearest gyro value, with accelerometer margin for 3 g heel strikes and ~10 rad/s swings
(scale and misalignment errors); it also gave the lowest batch ATE of the three presets on both
trials (2 oracle seeds: 0.16/0.45 and 0.27/0.56 m, vs phone 0.24/0.48, 0.45/0.69 and
euroc_adis16448 0.24/0.47, 0.49/0.72).

Measured (seed 0, this machine; bounds below are ~1.5x these):

==================  ======  =====  ===========  =============
sequence            length  EKF    batch        fixed-lag
==================  ======  =====  ===========  =============
MH_03_medium        125 m   0.885  0.756        1.180 (causal)
V2_01_easy           34 m   2.243  1.031        1.785 (causal)
2017-11-22-11-22-03  27 m   0.175  0.145        0.141
2017-11-22-11-35-59  41 m   0.308  0.240        0.155
==================  ======  =====  ===========  =============

What is NOT asserted, because it is not true: on EuRoC the fixed-lag smoother's causal output is
not always better than the EKF (MH_03: 1.33x); it is tested against 1.6x the EKF. On V1_01_easy
(not tested here; its ground-truth orientation is suspected to be off by ~1 deg) the batch
smoother is worse than the EKF (1.5-1.9 m vs 1.0-1.3 m over 3 seeds).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import EUROC_DIR, PYSHOE_DIR, convert_linked

gtsam = pytest.importorskip("gtsam")

from filter.ekf import EkfConfig, run_ekf  # noqa: E402
from filter.frontend import ImuConfig  # noqa: E402
from filter.smoother import SmootherConfig, run_smoother  # noqa: E402
from filter.sources import OracleSource  # noqa: E402
from filter.zupt import ZuptConfig  # noqa: E402
from lio.data.sequence import read_sequence  # noqa: E402
from lio.metrics import score_trajectory  # noqa: E402
from lio.status import OK, Status  # noqa: E402

EUROC = EUROC_DIR
PYSHOE = PYSHOE_DIR
SIGMA = 0.1  # oracle noise, m/s per axis
SEED = 0

EUROC_SEQS = ("MH_03_medium", "V2_01_easy")
PYSHOE_TRIALS = ("2017-11-22-11-22-03", "2017-11-22-11-35-59")
PRESET = {"euroc": "euroc_adis16448", "pyshoe": "consumer"}

#: ATE bounds [m] per sequence: (EKF, batch, fixed-lag); measured values in the module docstring
BOUNDS = {
    "MH_03_medium": (1.35, 1.15, 1.8),
    "V2_01_easy": (3.4, 1.6, 2.7),
    "2017-11-22-11-22-03": (0.27, 0.22, 0.22),
    "2017-11-22-11-35-59": (0.47, 0.36, 0.24),
}
CASES = [("euroc", n) for n in EUROC_SEQS] + [("pyshoe", n) for n in PYSHOE_TRIALS]
#: The oracle-fusion bounds above are for the oracle alone (the PyShoe trials would get ZUPTs by ``auto``).
NO_ZUPT = ZuptConfig(mode="off")


class PairedOracle(OracleSource):
    """The oracle with one N(0, sigma^2 I) draw per slot of a 0.05 s grid of request start times."""

    GRID_HZ = 20.0

    def __init__(self, seq, sigma_m_s: float = SIGMA, seed: int = SEED) -> None:
        super().__init__(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, sigma_m_s, seed=seed)
        self.t0 = float(seq.imu.t_s[0])
        n = int(np.ceil((seq.imu.t_s[-1] - self.t0) * self.GRID_HZ)) + 2
        self.table = np.random.default_rng(seed).normal(0.0, sigma_m_s, size=(n, 3))

    def __call__(self, t_i_s, t_j_s, imu_n=None):
        v = self.mean_velocity(t_i_s, t_j_s)
        slot = np.round((np.atleast_1d(t_i_s) - self.t0) * self.GRID_HZ).astype(int)
        cov = np.broadcast_to(self.sigma_m_s**2 * np.eye(3), (v.shape[0], 3, 3)).copy()
        return v + self.table[slot], cov


@pytest.fixture(scope="module")
def euroc_out(tmp_path_factory):
    return convert_linked("euroc", [EUROC / n for n in EUROC_SEQS], tmp_path_factory.mktemp("euroc_filter"))


@pytest.fixture(scope="module")
def pyshoe_out(tmp_path_factory):
    return convert_linked(
        "pyshoe", [PYSHOE / f"{n}.mat" for n in PYSHOE_TRIALS], tmp_path_factory.mktemp("pyshoe_filter")
    )


@pytest.fixture(scope="module")
def sequences(request):
    """Lazily converted sequences by name (each data set converted once, only if a test needs it)."""
    cache: dict[str, object] = {}

    def get(dataset: str, name: str):
        if name not in cache:
            out = request.getfixturevalue("euroc_out" if dataset == "euroc" else "pyshoe_out")
            cache[name] = read_sequence(out / f"{name}.h5")
        return cache[name]

    return get


def _ate(t, p, seq) -> float:
    return float(score_trajectory(t, p, seq.gt.t_s, seq.gt.p_w_m)["ate_m"])


def _ekf(seq, dataset):
    r = run_ekf(
        seq,
        PairedOracle(seq),
        EkfConfig(imu=ImuConfig(noise=PRESET[dataset]), meas_cov_scale=1.0, update_rate_hz=10.0, zupt=NO_ZUPT),
    )
    return r, _ate(r.t_s, r.p_w_m, seq)


def _smoother(seq, dataset, mode):
    r = run_smoother(
        seq, PairedOracle(seq), SmootherConfig(imu=ImuConfig(noise=PRESET[dataset]), zupt=NO_ZUPT), mode=mode
    )
    return r, _ate(r.t_s, r.p_w_m, seq)


@pytest.mark.parametrize("dataset,name", CASES)
def test_ekf_and_batch_smoother_within_bounds_and_smoother_not_worse(sequences, dataset, name):
    """Both converge ("ok"), stay within the ATE bounds, and the batch smoother <= the EKF (paired noise).

    Before the chunked initialisation the batch smoother stopped at max_iterations on EuRoC
    (MH_03_medium 12.2 m, V2_01_easy 3.2 m, V1_01_easy 5.2 m): see test_euroc_regression_*.
    """
    seq = sequences(dataset, name)
    ekf, ate_ekf = _ekf(seq, dataset)
    sm, ate_sm = _smoother(seq, dataset, "batch")
    b_ekf, b_sm, _ = BOUNDS[name]
    assert ekf.status == OK, ekf.status
    assert sm.status == OK, (sm.status, sm.iterations)
    assert np.all(np.isfinite(sm.p_w_m))
    assert ate_ekf < b_ekf, ate_ekf
    assert ate_sm < b_sm, ate_sm
    assert ate_sm <= ate_ekf, (ate_sm, ate_ekf)
    if dataset == "euroc":  # in flight from the first sample: no rest, so the chunked start was used
        assert sm.counters["initial_rest_detected"] == 0 and sm.counters["init_chunked"] == 1
        # ADIS16448 gyro bias, from ground-truth angular rate vs gyro: MH_03 (-0.0026, 0.0213, 0.0768),
        # V2_01 (-0.0023, 0.0249, 0.0816) rad/s; the horizontal-ish body axes y, z (body x is ~20 deg
        # from vertical) are well observed, x (~ yaw rate) only weakly
        true_bg = {"MH_03_medium": [-0.0026, 0.0213, 0.0768], "V2_01_easy": [-0.0023, 0.0249, 0.0816]}[name]
        assert np.all(np.abs(sm.b_g[-1, 1:] - true_bg[1:]) < 3e-3), sm.b_g[-1]  # measured <= 2.3e-3


@pytest.mark.parametrize("name", PYSHOE_TRIALS)
def test_pyshoe_fixed_lag_within_bound_and_not_worse_than_ekf(sequences, name):
    seq = sequences("pyshoe", name)
    _, ate_ekf = _ekf(seq, "pyshoe")
    fl, ate_fl = _smoother(seq, "pyshoe", "fixed_lag")
    assert fl.status == OK, fl.status
    assert ate_fl < BOUNDS[name][2], ate_fl
    assert ate_fl <= ate_ekf, (ate_fl, ate_ekf)


# ----------------------------------------------------------------------------- slow


@pytest.mark.slow
@pytest.mark.parametrize("name", EUROC_SEQS)
def test_euroc_fixed_lag_within_bound_and_1_6x_ekf(sequences, name):
    """Fixed-lag (causal output) on EuRoC: within its bound and <= 1.6x the EKF (measured 1.33x on
    MH_03, 0.80x on V2_01): NOT always better than the EKF, so that is not asserted."""
    seq = sequences("euroc", name)
    _, ate_ekf = _ekf(seq, "euroc")
    fl, ate_fl = _smoother(seq, "euroc", "fixed_lag")
    assert fl.status == OK, fl.status
    assert ate_fl < BOUNDS[name][2], ate_fl
    assert ate_fl <= 1.6 * ate_ekf, (ate_fl, ate_ekf)


@pytest.mark.slow
def test_euroc_regression_reported_command_and_its_root_cause(sequences, euroc_out):
    """The reported reproduction (lio.pipeline, plain oracle seed 0, 0.1 m/s, MH_03_medium): the batch
    smoother was "max_iterations" at 12.2 m. Now "ok" near the EKF (measured 0.98 m vs 0.83 m: the
    EKF's default 20 Hz updates get twice the smoother's 10 Hz oracle draws). With the former
    single-pass initial guess (``init_chunk_s=0``) the failure comes back: that guess integrated the
    gyro over the whole flight with a zero bias (no rest to calibrate it), radians off in attitude:
    its result, once "max_iterations" at > 5 m, is now reported as diverged by the plausibility checks
    (filter/health.py: 32-37 deg of tilt against the accelerometer at rest-like samples)."""
    from lio.pipeline import run_methods, score_runs
    from lio.settings import load_filter_settings

    name = "MH_03_medium"
    f = euroc_out / f"{name}.h5"
    seq = sequences("euroc", name)
    st = load_filter_settings(None, oracle=True)
    st = replace(
        st,
        ekf=replace(st.ekf, imu=replace(st.ekf.imu, noise="euroc_adis16448")),
        smoother=replace(st.smoother, imu=replace(st.smoother.imu, noise="euroc_adis16448")),
    )
    scores = score_runs(
        seq, run_methods(f, seq, ["ekf", "smoother"], oracle_sigma_m_s=SIGMA, settings=st, log=lambda *a: None)
    )["methods"]
    assert scores["smoother"]["status"] == "ok", scores
    assert scores["smoother"]["ate_m"] < 1.5, scores
    assert scores["ekf"]["ate_m"] < 1.3, scores

    old = run_smoother(
        seq,
        OracleSource(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, SIGMA, seed=SEED),
        replace(st.smoother, init_chunk_s=0.0, max_iterations=20),
    )
    assert old.status.status is Status.DIVERGED and "attitude" in old.status.detail, old.status
    assert _ate(old.t_s, old.p_w_m, seq) > 5.0


#: PyShoe test trials (seeded 8:1:1 split) that are walks; the other two test trials are faster
#: (PyShoe's per-trial tuned SHOE thresholds 20-100x higher) and a single threshold misses their stances.
ZUPT_TRIALS = {"2017-11-22-11-50-42": 0.11, "2017-12-15-17-59-19": 0.085}


@pytest.mark.slow
def test_pure_zupt_ins_on_pyshoe_walks(tmp_path):
    """The EKF without any velocity source, with zero-velocity updates only (a ZUPT-INS): PyShoe's
    ARMSE (``lio.metrics.armse_2d_yaw_aligned``) on two test walks. Measured 0.072 / 0.055 m (SHOE
    threshold 5e4 tuned on the validation trials, IMU noise ``consumer`` x10, the smoother 0.088 /
    0.040 m) against the files' best published ZUPT-INS 0.034 / 0.033 m (each threshold tuned on the
    trial's own ground truth). Bounds ~1.5x measured."""
    from lio.metrics import armse_2d_yaw_aligned

    out = convert_linked("pyshoe", [PYSHOE / f"{n}.mat" for n in ZUPT_TRIALS], tmp_path)
    cfg = EkfConfig(imu=ImuConfig(noise="consumer", noise_scale=10.0), zupt=ZuptConfig(mode="auto"))
    for name, bound in ZUPT_TRIALS.items():
        seq = read_sequence(out / f"{name}.h5")
        res = run_ekf(seq, None, cfg, init="gt")
        assert res.ok and res.counters["zupt_accepted"] > 200, (name, res.status, res.counters)
        armse = armse_2d_yaw_aligned(res.t_s, res.p_w_m, seq.gt.t_s, seq.gt.p_w_m)
        assert armse < bound, (name, armse)


#: The PyShoe trials whose gyro saturates (about 9.1 rad/s on the pitch axis during fast swings):
#: every trial that ``gyro_saturation(..., "auto")`` flags.
SATURATED = (
    "2017-11-22-11-22-03",
    "2017-11-22-11-35-59",
    "2017-11-22-11-44-47",
    "2017-11-27-11-13-41",
    "2017-11-27-11-18-11",
    "2017-12-15-17-59-19",
    "2017-12-15-18-00-40",
    "2017-12-15-18-02-28",
)


@pytest.mark.slow
def test_pyshoe_saturated_gyro_widened_noise_lowers_the_oracle_ate(tmp_path):
    """EKF, oracle 0.1 m/s, zero-velocity updates on, the trials' own noise model: the attitude noise
    widened at saturated samples (``gyro_range_rad_s: auto``) against ignoring the clipping. Measured
    mean ATE 0.322 m against 0.421 m (6 of 8 trials better; 11-35-59 and 18-00-40 worse)."""
    out = convert_linked("pyshoe", [PYSHOE / f"{n}.mat" for n in SATURATED], tmp_path)
    ate = {"auto": [], "none": []}
    for name in SATURATED:
        seq = read_sequence(out / f"{name}.h5")
        for mode in ate:
            src = OracleSource(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, SIGMA, seed=0)
            r = run_ekf(seq, src, EkfConfig(imu=ImuConfig(gyro_range_rad_s=mode), meas_cov_scale=1.0))
            assert r.counters["imu_gyro_saturated"] > 0 if mode == "auto" else r.counters["imu_gyro_saturated"] == 0
            ate[mode].append(_ate(r.t_s, r.p_w_m, seq))
    assert np.mean(ate["auto"]) < 0.9 * np.mean(ate["none"]), ate
